"""``kf-router``: the shipped router file runs, stops cleanly and refuses what it must.

Real ``kf-router`` processes on loopback; ``--listen`` always names a free
``127.0.0.1`` port, so the shipped file's own ``tls/0.0.0.0:7447`` is never opened.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
from pathlib import Path

import pytest

from ..conftest import REPO, free_port
from .conftest import command, wait_until

pytestmark = pytest.mark.integration

ROUTER_FILE = REPO / "deploy" / "zenoh" / "router.json5"


def run_router(cwd: Path, *args: str, timeout_s: float = 20.0) -> subprocess.CompletedProcess[str]:
    """Run kf-router to completion (for the cases that must exit by themselves)."""
    return subprocess.run([*command("kf-router"), *args], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout_s)  # fmt: skip


def start_router(cwd: Path, *args: str) -> subprocess.Popen[str]:
    """Start kf-router and wait (bounded) for its ``ready`` line."""
    proc = subprocess.Popen([*command("kf-router"), *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    assert proc.stdout is not None
    line = proc.stdout.readline()  # the first line, or "" if it exits first
    if line.strip() != "ready":
        proc.kill()
        _, err = proc.communicate(timeout=10)
        raise AssertionError(f"kf-router did not become ready: {line!r} {err}")
    return proc


def sigterm(proc: subprocess.Popen[str]) -> int:
    """Stop ``proc`` by PID with SIGTERM (SIGKILL after 10 s); its exit code."""
    proc.send_signal(signal.SIGTERM)
    try:
        proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=10)
    return int(proc.returncode)


def accepts(port: int) -> bool:
    """Whether something accepts TCP connections on 127.0.0.1:``port``."""
    with socket.socket() as sock:
        sock.settimeout(1.0)
        return sock.connect_ex(("127.0.0.1", port)) == 0


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with ``certs/`` for the router, made by ``deploy/certs.sh``."""
    folder = tmp_path_factory.mktemp("router-site")
    subprocess.run(["bash", str(REPO / "deploy" / "certs.sh"), str(folder / "certs"), "router"],
                   check=True, capture_output=True, timeout=60)  # fmt: skip
    return folder


def test_the_shipped_file_runs_and_stops_on_sigterm(site: Path) -> None:
    port = free_port()
    proc = start_router(site, "--config", str(ROUTER_FILE), "--listen", f"tls/127.0.0.1:{port}")
    try:
        assert wait_until(lambda: accepts(port), timeout_s=5.0)
    finally:
        assert sigterm(proc) == 0


def test_listen_replaces_the_files_endpoints(tmp_path: Path) -> None:
    # zenohd's --listen semantics: the file's endpoint is not opened at all.
    in_file, on_command_line = free_port(), free_port()
    config = tmp_path / "plain.json5"
    config.write_text(json.dumps({
        "mode": "router",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{in_file}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }))  # fmt: skip
    proc = start_router(tmp_path, "--config", str(config),
                        "--listen", f"tcp/127.0.0.1:{on_command_line}")  # fmt: skip
    try:
        assert wait_until(lambda: accepts(on_command_line), timeout_s=5.0)
        assert not accepts(in_file)
    finally:
        assert sigterm(proc) == 0
    # and without --listen, the file's endpoint is the one
    proc = start_router(tmp_path, "--config", str(config))
    try:
        assert wait_until(lambda: accepts(in_file), timeout_s=5.0)
    finally:
        assert sigterm(proc) == 0


def test_a_bad_file_exits_2_naming_it(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "router", acces_control: {} }')
    result = run_router(tmp_path, "--config", str(bad))
    assert result.returncode == 2
    assert str(bad) in result.stderr and "acces_control" in result.stderr


def test_a_missing_file_exits_2(tmp_path: Path) -> None:
    result = run_router(tmp_path, "--config", str(tmp_path / "nothing.json5"))
    assert result.returncode == 2
    assert "no such file" in result.stderr


def test_a_bad_listen_endpoint_exits_2(site: Path) -> None:
    result = run_router(site, "--config", str(ROUTER_FILE), "--listen", "7447")
    assert result.returncode == 2
    assert "--listen" in result.stderr


def test_the_shipped_file_refuses_a_plain_tcp_listener(site: Path) -> None:
    # transport.link.protocols: ["tls"]: no edit of the endpoints opens plain TCP.
    result = run_router(site, "--config", str(ROUTER_FILE),
                        "--listen", f"tcp/127.0.0.1:{free_port()}")  # fmt: skip
    assert result.returncode == 1
    assert "Unsupported protocol: tcp" in result.stderr


def test_missing_certificates_exit_1(tmp_path: Path) -> None:
    # Run from a folder without certs/: the router cannot listen.
    result = run_router(tmp_path, "--config", str(ROUTER_FILE),
                        "--listen", f"tls/127.0.0.1:{free_port()}")  # fmt: skip
    assert result.returncode == 1
    assert "TLS" in result.stderr


def test_sigusr1_prints_the_stacks_and_the_router_goes_on(site: Path) -> None:
    port = free_port()
    proc = start_router(site, "--config", str(ROUTER_FILE), "--listen", f"tls/127.0.0.1:{port}")
    try:
        proc.send_signal(signal.SIGUSR1)
        assert wait_until(lambda: accepts(port), timeout_s=5.0)
        assert proc.poll() is None
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=15)
    assert proc.returncode == 0
    assert "Current thread" in err or "Thread 0x" in err, err
