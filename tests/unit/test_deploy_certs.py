"""``deploy/certs.sh``: the site's CA and one certificate per identity, checked with
openssl itself (no network)."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

CERTS_SH = Path(__file__).resolve().parents[2] / "deploy" / "certs.sh"

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")


def certs(outdir: Path, *names: str, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(CERTS_SH), str(outdir), *names], capture_output=True,
                          text=True, timeout=60, env={**os.environ, **env})  # fmt: skip


def text_of(pem: Path) -> str:
    """``openssl x509 -text`` of a certificate."""
    return subprocess.run(["openssl", "x509", "-in", str(pem), "-noout", "-text"],
                          capture_output=True, text=True, check=True).stdout  # fmt: skip


def verifies(ca: Path, pem: Path) -> bool:
    result = subprocess.run(["openssl", "verify", "-CAfile", str(ca), str(pem)],
                            capture_output=True, text=True)  # fmt: skip
    return result.returncode == 0


def test_one_certificate_per_name_signed_by_a_new_ca(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    result = certs(out, "router", "tracker-cam0")
    assert result.returncode == 0, result.stderr
    assert {p.name for p in out.iterdir()} == {
        "ca.pem", "ca.key", "router.pem", "router.key", "tracker-cam0.pem", "tracker-cam0.key"
    }
    ca = text_of(out / "ca.pem")
    assert "CA:TRUE" in ca and "Certificate Sign" in ca
    tracker = text_of(out / "tracker-cam0.pem")
    assert "Subject: CN = tracker-cam0" in tracker
    assert "CA:FALSE" in tracker
    assert "DNS:tracker-cam0" in tracker and "localhost" not in tracker
    assert "TLS Web Client Authentication" in tracker
    assert verifies(out / "ca.pem", out / "tracker-cam0.pem")


def test_the_router_is_named_for_localhost_and_router_sans(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    result = certs(out, "router", ROUTER_SANS="or-router.example 10.20.0.2 fd00::2")
    assert result.returncode == 0, result.stderr
    router = text_of(out / "router.pem")
    assert "Subject: CN = router" in router
    for san in ("DNS:router", "DNS:localhost", "IP Address:127.0.0.1",
                "DNS:or-router.example", "IP Address:10.20.0.2", "IP Address:FD00:0:0:0:0:0:0:2"):
        assert san in router, san  # fmt: skip
    assert "TLS Web Server Authentication" in router


def test_keys_are_readable_by_their_owner_only(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    assert certs(out, "ui-nav").returncode == 0
    for key in ("ca.key", "ui-nav.key"):
        assert stat.S_IMODE((out / key).stat().st_mode) == 0o600, key
    assert stat.S_IMODE((out / "ui-nav.pem").stat().st_mode) == 0o644
    assert "BEGIN PRIVATE KEY" in (out / "ui-nav.key").read_text()  # PKCS#8


def test_adding_a_tracker_later_reuses_the_ca_and_keeps_the_others(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    assert certs(out, "router", "tracker-cam0").returncode == 0
    ca, tracker = (out / "ca.pem").read_bytes(), (out / "tracker-cam0.pem").read_bytes()
    again = certs(out, "tracker-cam0", "tracker-cam1")
    assert again.returncode == 0, again.stderr
    assert "reusing the CA" in again.stdout and "keeping" in again.stdout
    assert (out / "ca.pem").read_bytes() == ca
    assert (out / "tracker-cam0.pem").read_bytes() == tracker
    assert verifies(out / "ca.pem", out / "tracker-cam1.pem")


def test_another_run_elsewhere_is_another_authority(tmp_path: Path) -> None:
    assert certs(tmp_path / "a", "tracker-cam0").returncode == 0
    assert certs(tmp_path / "b", "tracker-cam0").returncode == 0
    assert not verifies(tmp_path / "a" / "ca.pem", tmp_path / "b" / "tracker-cam0.pem")


@pytest.mark.parametrize("args", [[], ["only-outdir"], ["x", "bad/name"], ["x", "ca"],
                                  ["x", "-rf"], ["x", "a b"]])  # fmt: skip
def test_bad_arguments_exit_2_and_make_nothing(tmp_path: Path, args: list[str]) -> None:
    argv = [str(tmp_path / a) if i == 0 else a for i, a in enumerate(args)]
    result = subprocess.run(["bash", str(CERTS_SH), *argv], capture_output=True, text=True,
                            timeout=30)  # fmt: skip
    assert result.returncode == 2
    assert result.stderr
    assert not (tmp_path / "x").exists()


def test_half_a_ca_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    out.mkdir()
    (out / "ca.pem").write_text("not a key's certificate")
    result = certs(out, "router")
    assert result.returncode == 1
    assert "only one of ca.pem and ca.key" in result.stderr
