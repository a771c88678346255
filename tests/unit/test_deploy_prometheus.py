"""deploy/prometheus: promtool accepts the config and the rules, the rule tests pass, and
every series a rule reads is one of docs/protocol.md's metrics.

promtool comes with Debian's ``prometheus`` package; ``.ci/run`` installs it when it is
missing, so the promtool tests skip only on a developer machine without it.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
PROMETHEUS = ROOT / "deploy" / "prometheus"
PROMTOOL = shutil.which("promtool")
needs_promtool = pytest.mark.skipif(
    PROMTOOL is None, reason="promtool not installed (apt-get install prometheus; .ci/run does)"
)


def documented_metrics() -> set[str]:
    """The metric names of docs/protocol.md's Metrics table."""
    text = (ROOT / "docs" / "protocol.md").read_text()
    section = text.split("## Metrics", 1)[1].split("\n## ", 1)[0]
    return set(re.findall(r"^\| `(kf_[a-z_]+)", section, flags=re.M))


def series_in(expr: str) -> set[str]:
    """The kf_ metric names an expression reads (a histogram's _bucket is its family)."""
    return {re.sub(r"_(bucket|sum|count)$", "", name) for name in re.findall(r"kf_[a-z_]+", expr)}


def rules() -> list[dict[str, object]]:
    document = yaml.safe_load((PROMETHEUS / "kf-rules.yml").read_text())
    return [rule for group in document["groups"] for rule in group["rules"]]


def promtool(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    assert PROMTOOL is not None
    return subprocess.run([PROMTOOL, *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120)  # fmt: skip


@pytest.fixture
def prometheus_dir(tmp_path: Path) -> Path:
    """deploy/prometheus as mounted in compose: with certs/ (promtool checks the
    certificate files a config names exist)."""
    folder = tmp_path / "prometheus"
    shutil.copytree(PROMETHEUS, folder)
    subprocess.run(["bash", str(ROOT / "deploy" / "certs.sh"), str(folder / "certs"), "prometheus"],
                   check=True, capture_output=True, timeout=60)  # fmt: skip
    return folder


@needs_promtool
def test_promtool_checks_the_config(prometheus_dir: Path) -> None:
    result = promtool("check", "config", "prometheus.yml", cwd=prometheus_dir)
    assert result.returncode == 0, result.stdout + result.stderr


@needs_promtool
def test_promtool_checks_the_rules(prometheus_dir: Path) -> None:
    result = promtool("check", "rules", "kf-rules.yml", cwd=prometheus_dir)
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"SUCCESS: {len(rules())} rules found" in result.stdout


@needs_promtool
def test_promtool_runs_the_rule_tests(prometheus_dir: Path) -> None:
    result = promtool("test", "rules", "kf-rules.test.yml", cwd=prometheus_dir)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "SUCCESS" in result.stdout


def test_every_rule_reads_documented_series_only() -> None:
    documented = documented_metrics()
    assert documented, "docs/protocol.md's metric table was not found"
    for rule in rules():
        expr = str(rule["expr"])
        used = series_in(expr)
        assert used or expr.startswith("up{"), rule["alert"]  # `up`: Prometheus's own
        assert used <= documented, f"{rule['alert']} reads {used - documented}"


def test_every_rule_has_a_firing_and_a_quiet_case() -> None:
    tests = yaml.safe_load((PROMETHEUS / "kf-rules.test.yml").read_text())
    firing: set[str] = set()
    quiet: set[str] = set()
    for case in tests["tests"]:
        for check in case["alert_rule_test"]:
            (firing if check["exp_alerts"] else quiet).add(check["alertname"])
    names = {str(rule["alert"]) for rule in rules()}
    assert firing == names
    assert quiet == names


def test_every_rule_says_how_bad_and_what_to_do() -> None:
    for rule in rules():
        labels, annotations = rule["labels"], rule["annotations"]
        assert isinstance(labels, dict) and isinstance(annotations, dict)
        assert labels["severity"] in ("critical", "warning"), rule["alert"]
        assert annotations["summary"] and annotations["description"], rule["alert"]


def test_the_rules_cover_the_issues_list() -> None:
    # service down, a silent stream, latency p99, rejections by reason, shed or dropped
    # frames, any lost / occluded / overload active
    exprs = {str(rule["alert"]): str(rule["expr"]) for rule in rules()}
    assert 'up{job="kf-service"} == 0' in exprs["KfServiceDown"]
    assert "kf_stream_frames_received_total" in exprs["KfStreamSilent"]
    assert "histogram_quantile(0.99" in exprs["KfLatencyHigh"] and "0.010" in exprs["KfLatencyHigh"]
    assert "reason" in exprs["KfFramesRejected"]
    assert "shed" in exprs["KfFramesShed"] and "dropped" in exprs["KfFramesDropped"]
    for kind, alert in (("lost", "KfFiducialLost"), ("occluded", "KfFiducialOccluded"),
                        ("overload", "KfOverload")):  # fmt: skip
        assert f'kind="{kind}"' in exprs[alert]


def test_the_scrape_job_is_the_rules_job() -> None:
    config = yaml.safe_load((PROMETHEUS / "prometheus.yml").read_text())
    jobs = [job["job_name"] for job in config["scrape_configs"]]
    assert jobs == ["kf-service"]
    assert config["rule_files"] == ["kf-rules.yml"]
    assert yaml.safe_load((PROMETHEUS / "kf-rules.test.yml").read_text())["rule_files"] == [
        "kf-rules.yml"
    ]
