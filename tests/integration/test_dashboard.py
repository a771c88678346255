"""The monitoring, end to end: a real kf-service serving its metrics over mutual TLS, fed
frames by a real kf-sim, scraped by a real Prometheus (Debian's ``prometheus`` package)
with the shipped ``prometheus.yml`` and ``kf-rules.yml``; every query of every panel of
the shipped Grafana dashboard must return data. A panel that shows nothing is a bug.

The Prometheus configuration is the shipped one with three test-only changes: the
target is the service's loopback port, and scrapes and rule evaluations run every
second instead of every 5 s (so the test waits seconds, not minutes). Its TLS settings
(the CA, Prometheus's own certificate, ``server_name: kf-service``) are used as shipped,
with certificates made by ``deploy/certs.sh``.

Skips with a reason when the ``prometheus`` binary is absent; ``.ci/run`` installs it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import ssl
import subprocess
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from kf_service.transport import Bus, BusSettings

from ..conftest import REPO, free_port
from .conftest import command, wait_until

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(
        shutil.which("prometheus") is None,
        reason="prometheus not installed (apt-get install prometheus; .ci/run does)",
    ),
]

DASHBOARD = REPO / "deploy" / "grafana" / "dashboards" / "kf-service.json"
PROMETHEUS = REPO / "deploy" / "prometheus"
#: Grafana's $__rate_interval for a 1 s scrape is 4 scrapes; 10 s is safely above it.
RATE_INTERVAL = "10s"
#: How long the panels have to show data once frames flow, s.
PANELS_TIMEOUT_S = 90.0


def make_certs(outdir: Path, *names: str) -> None:
    subprocess.run(["bash", str(REPO / "deploy" / "certs.sh"), str(outdir), *names],
                   check=True, capture_output=True, timeout=60)  # fmt: skip


def stop(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int:
    """SIGTERM by PID, SIGKILL after ``timeout_s``; the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout_s)
    return int(proc.returncode)


def scrape_tls(port: int, ca: Path, client: tuple[Path, Path] | None) -> str:
    """GET /metrics over TLS from 127.0.0.1:``port``, checking the server's certificate
    against ``ca`` and the name ``kf-service``, presenting ``client`` (certificate, key)
    if given. Returns the response; raises OSError (ssl.SSLError) when refused."""
    context = ssl.create_default_context(cafile=str(ca))
    if client is not None:
        context.load_cert_chain(str(client[0]), str(client[1]))
    with socket.create_connection(("127.0.0.1", port), timeout=5) as raw, \
            context.wrap_socket(raw, server_hostname="kf-service") as tls:  # fmt: skip
        tls.sendall(b"GET /metrics HTTP/1.0\r\nHost: kf-service\r\n\r\n")
        chunks = []
        while chunk := tls.recv(65536):
            chunks.append(chunk)
    return b"".join(chunks).decode()


@dataclass
class Monitoring:
    folder: Path
    metrics_port: int
    prometheus_url: str
    target: str

    def query(self, expr: str) -> list[dict[str, object]]:
        """An instant query's result vector (the API's ``data.result``)."""
        url = f"{self.prometheus_url}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
        try:
            with urllib.request.urlopen(url, timeout=10) as response:
                body = json.load(response)
        except urllib.error.HTTPError as exc:  # 400: Prometheus says what is wrong
            raise AssertionError(f"{expr}: {exc.read().decode()}") from exc
        assert body["status"] == "success", body
        result: list[dict[str, object]] = body["data"]["result"]
        return result

    def api(self, path: str) -> dict[str, object]:
        with urllib.request.urlopen(f"{self.prometheus_url}{path}", timeout=10) as response:
            body: dict[str, object] = json.load(response)
        return body


@pytest.fixture(scope="module")
def monitoring(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Monitoring]:
    """kf-service (metrics over mTLS), kf-sim feeding it, Prometheus scraping it."""
    folder = tmp_path_factory.mktemp("monitoring")
    make_certs(folder / "certs", "kf-service", "prometheus", "stranger")
    make_certs(folder / "other-ca", "prometheus")
    zenoh_port, metrics_port, web_port = free_port(), free_port(), free_port()
    (folder / "kf.yaml").write_text(
        "metrics:\n"
        "  bind: 127.0.0.1\n"
        "  tls:\n"
        "    certfile: certs/kf-service.pem\n"
        "    keyfile: certs/kf-service.key\n"
        "    client_cafile: certs/ca.pem\n"
        "    client_auth_required: true\n"
    )
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs: list[subprocess.Popen[bytes]] = []

    def start(args: list[str], log: str) -> subprocess.Popen[bytes]:
        with (folder / log).open("wb") as out:
            proc = subprocess.Popen(args, cwd=folder, stdout=out, stderr=subprocess.STDOUT,
                                    env=env)  # fmt: skip
        procs.append(proc)
        return proc

    try:
        service = start(
            [*command("kf-service"), "--config", str(folder / "kf.yaml"),
             "--listen", f"tcp/127.0.0.1:{zenoh_port}", "--metrics-port", str(metrics_port),
             "--instance", "dashboard-test"],
            "service.log",
        )  # fmt: skip
        assert wait_until(lambda: "ready:" in (folder / "service.log").read_text()
                          or service.poll() is not None, timeout_s=20.0)  # fmt: skip
        assert service.poll() is None, (folder / "service.log").read_text()

        # Prometheus: the shipped files, the loopback target, 1 s scrapes and evaluations.
        prom = folder / "prometheus"
        prom.mkdir()
        shutil.copy(PROMETHEUS / "kf-rules.yml", prom / "kf-rules.yml")
        (prom / "certs").mkdir()
        for name in ("ca.pem", "prometheus.pem", "prometheus.key"):
            shutil.copy(folder / "certs" / name, prom / "certs" / name)
        config = yaml.safe_load((PROMETHEUS / "prometheus.yml").read_text())
        config["global"]["scrape_interval"] = "1s"
        config["global"]["evaluation_interval"] = "1s"
        (job,) = config["scrape_configs"]
        target = f"127.0.0.1:{metrics_port}"
        job["static_configs"] = [{"targets": [target]}]
        (prom / "prometheus.yml").write_text(yaml.safe_dump(config))
        start(
            [shutil.which("prometheus") or "prometheus",
             f"--config.file={prom / 'prometheus.yml'}", f"--storage.tsdb.path={prom / 'data'}",
             f"--web.listen-address=127.0.0.1:{web_port}", "--log.level=warn"],
            "prometheus.log",
        )  # fmt: skip
        url = f"http://127.0.0.1:{web_port}"

        def ready() -> bool:
            try:
                with urllib.request.urlopen(f"{url}/-/ready", timeout=2) as response:
                    return int(response.status) == 200
            except OSError:
                return False

        assert wait_until(ready, timeout_s=30.0, period_s=0.2), (
            folder / "prometheus.log"
        ).read_text()

        monitoring = Monitoring(folder, metrics_port, url, target)
        # Frames: the dropout scenario (seq gaps, missing and lost fiducials), longer
        # than the tests take (stopped at the end), and then a few malformed payloads,
        # once Prometheus has scraped the counter at 0 (a rise it never saw would not
        # show in increase()), so that the rejection rule has something to fire on.
        start(
            [*command("kf-sim"), "--connect", f"tcp/127.0.0.1:{zenoh_port}",
             "--scenario", "dropout", "--duration", "180", "--tracker", "cam0"],
            "sim.log",
        )  # fmt: skip
        scraped = f'kf_frames_received_total{{job="kf-service", instance="{target}"}} > 0'
        assert wait_until(lambda: has_data(monitoring.query(scraped)), timeout_s=30.0,
                          period_s=0.2), (folder / "prometheus.log").read_text()  # fmt: skip
        with Bus(BusSettings(connect=(f"tcp/127.0.0.1:{zenoh_port}",),
                             multicast_scouting=False)) as bus:  # fmt: skip
            time.sleep(0.3)
            for _ in range(5):
                bus.put("kf/raw/cam9/bad", b"not a frame")
        yield monitoring
    finally:
        for proc in reversed(procs):
            stop(proc)


# ---- metrics over TLS -------------------------------------------------------------------


def test_a_scrape_with_a_certificate_of_the_site_works(monitoring: Monitoring) -> None:
    certs = monitoring.folder / "certs"
    response = scrape_tls(monitoring.metrics_port, certs / "ca.pem",
                          (certs / "prometheus.pem", certs / "prometheus.key"))  # fmt: skip
    assert response.startswith("HTTP/1.0 200")
    assert "kf_frames_received_total" in response


@pytest.mark.parametrize("client", ["no-certificate", "another-ca"])
def test_a_scrape_without_a_site_certificate_is_refused(
    monitoring: Monitoring, client: str
) -> None:
    certs, other = monitoring.folder / "certs", monitoring.folder / "other-ca"
    # "another-ca": a certificate named prometheus, from another authority
    presented = None if client == "no-certificate" else (
        other / "prometheus.pem", other / "prometheus.key")  # fmt: skip
    got = ""
    with pytest.raises(OSError):  # ssl.SSLError, or the connection reset
        got = scrape_tls(monitoring.metrics_port, certs / "ca.pem", presented)
    assert "kf_frames_received_total" not in got


def test_plain_http_gets_no_metrics(monitoring: Monitoring) -> None:
    url = f"http://127.0.0.1:{monitoring.metrics_port}/metrics"
    body = ""
    with pytest.raises(OSError), urllib.request.urlopen(url, timeout=5) as response:
        body = response.read().decode()
    assert "kf_frames_received_total" not in body


# ---- the dashboard against Prometheus ---------------------------------------------------


def panel_queries() -> list[tuple[str, str, str]]:
    """(panel title, refId, expression with Grafana's variables replaced) of every
    target of every panel."""
    dashboard = json.loads(DASHBOARD.read_text())
    queries = []
    for panel in dashboard["panels"]:
        for target in panel["targets"]:
            queries.append((panel["title"], target["refId"], target["expr"]))
    return queries


def concrete(expr: str, instance: str) -> str:
    """``expr`` as Grafana sends it for one instance and a 1 s scrape."""
    # (a `.` of the address left unescaped matches itself too, as a regex)
    expr = expr.replace("$__rate_interval", RATE_INTERVAL).replace("$instance", instance)
    assert "$" not in expr, f"a variable the test does not know: {expr}"
    return expr


def has_data(result: list[dict[str, object]]) -> bool:
    """At least one series with a number (a NaN quantile of no traffic is no data)."""
    for series in result:
        value = series.get("value")
        if isinstance(value, list) and not math.isnan(float(value[1])):
            return True
    return False


def test_the_dashboard_has_panels_for_the_issues_list() -> None:
    titles = " | ".join(title for title, _, _ in panel_queries()).lower()
    exprs = " ".join(expr for _, _, expr in panel_queries())
    for needle in ("kf_stream_frames_received_total", "kf_latency_seconds_bucket",
                   "kf_processing_seconds_bucket", "kf_frames_rejected_total",
                   "kf_frames_dropped_total", "kf_frames_shed_total", "kf_active_alerts",
                   "kf_tracked_fiducials"):  # fmt: skip
        assert needle in exprs, needle
    assert "histogram_quantile(0.5," in exprs and "histogram_quantile(0.99," in exprs
    assert "per stream" in titles and "by reason" in titles and "by kind" in titles


def test_the_instance_variable_finds_the_service(monitoring: Monitoring) -> None:
    # label_values(up{job="kf-service"}, instance), as Grafana asks Prometheus for it
    path = "/api/v1/label/instance/values?" + urllib.parse.urlencode(
        {"match[]": 'up{job="kf-service"}'}
    )
    assert wait_until(
        lambda: monitoring.api(path)["data"] == [monitoring.target], timeout_s=30.0, period_s=0.5
    )


def test_every_panel_query_returns_data(monitoring: Monitoring) -> None:
    queries = [(title, ref, concrete(expr, monitoring.target))
               for title, ref, expr in panel_queries()]  # fmt: skip
    empty = {(title, ref): expr for title, ref, expr in queries}
    deadline = time.monotonic() + PANELS_TIMEOUT_S
    while empty and time.monotonic() < deadline:
        for (title, ref), expr in list(empty.items()):
            if has_data(monitoring.query(expr)):
                del empty[(title, ref)]
        time.sleep(0.5)
    assert not empty, f"panels showing nothing after {PANELS_TIMEOUT_S:.0f} s: {empty}"


def test_the_panels_show_what_happened(monitoring: Monitoring) -> None:
    # Not only series at zero: frames flow, malformed frames were rejected, the dropout
    # scenario's seq gaps were counted as dropped.
    sel = f'job="kf-service", instance="{monitoring.target}"'
    checks = {
        "frames/s received": f"sum(rate(kf_stream_frames_received_total{{{sel}}}[10s]))",
        "malformed rejected": f'kf_frames_rejected_total{{{sel}, reason="malformed"}}',
        "dropped": f"kf_frames_dropped_total{{{sel}}}",
        "tracked fiducials": f"kf_tracked_fiducials{{{sel}}}",
    }

    def positive(expr: str) -> bool:
        result = monitoring.query(expr)
        return has_data(result) and float(result[0]["value"][1]) > 0  # type: ignore[index]

    pending = dict(checks)
    deadline = time.monotonic() + PANELS_TIMEOUT_S
    while pending and time.monotonic() < deadline:
        pending = {name: expr for name, expr in pending.items() if not positive(expr)}
        time.sleep(0.5)
    assert not pending, pending
    rate = float(monitoring.query(checks["frames/s received"])[0]["value"][1])  # type: ignore[index]
    assert 100 < rate < 300  # kf-sim's 200 frames/s, minus the scenario's gaps


def test_the_shipped_rules_evaluate_on_the_real_series(monitoring: Monitoring) -> None:
    # Every rule evaluates without error, and the two whose cause the test made fire.
    def firing() -> set[str]:
        alerts = monitoring.api("/api/v1/alerts")["data"]["alerts"]  # type: ignore[index]
        return {a["labels"]["alertname"] for a in alerts if a["state"] == "firing"}

    assert wait_until(lambda: {"KfFramesRejected", "KfFramesDropped"} <= firing(),
                      timeout_s=PANELS_TIMEOUT_S, period_s=0.5), firing()  # fmt: skip
    groups = monitoring.api("/api/v1/rules")["data"]["groups"]  # type: ignore[index]
    rules = [rule for group in groups for rule in group["rules"]]
    assert len(rules) == 9
    assert {rule["name"]: rule["health"] for rule in rules} == {
        rule["name"]: "ok" for rule in rules
    }
    assert "KfServiceDown" not in firing()
