"""The Dockerfile's HEALTHCHECK, run as Docker would run it (its exec form, its
environment variables) against a real kf-service: healthy while /metrics answers, plain
or over mutual TLS, unhealthy when the service is gone or the check cannot present the
certificate the metrics require."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from ..conftest import REPO, free_port
from .conftest import RunningService

pytestmark = pytest.mark.integration

TLS_YAML = """\
metrics:
  bind: 127.0.0.1
  tls:
    certfile: certs/kf-service.pem
    keyfile: certs/kf-service.key
    client_cafile: certs/ca.pem
    client_auth_required: true
"""


def healthcheck(cwd: Path, **env: str) -> int:
    """Run the HEALTHCHECK's command in ``cwd`` with ``env`` added; its exit status."""
    text = (REPO / "Dockerfile").read_text().replace("\\\n", " ")
    found = re.search(r"^HEALTHCHECK .*?CMD (\[.*\])$", text, re.M)
    assert found
    command = json.loads(found.group(1))
    assert command[0] == "python"
    command[0] = sys.executable  # the image's python is this one's version
    clean = {k: v for k, v in os.environ.items() if not k.startswith("KF_HEALTH_")}
    result = subprocess.run(command, cwd=cwd, env={**clean, **env}, capture_output=True,
                            timeout=30)  # fmt: skip
    return result.returncode


def test_healthy_while_plain_metrics_answer_and_not_once_stopped(
    tmp_path: Path, start_kf_service: Callable[..., RunningService]
) -> None:
    service = start_kf_service("metrics:\n  bind: 127.0.0.1\n")
    url = service.metrics_url
    assert healthcheck(tmp_path, KF_HEALTH_URL=url) == 0
    assert service.stop() == 0
    assert healthcheck(tmp_path, KF_HEALTH_URL=url) != 0


def test_nothing_on_the_default_port_is_unhealthy(tmp_path: Path) -> None:
    url = f"http://127.0.0.1:{free_port()}/metrics"
    assert healthcheck(tmp_path, KF_HEALTH_URL=url) != 0


def test_healthy_over_mutual_tls_with_the_services_own_certificate(
    tmp_path: Path, start_kf_service: Callable[..., RunningService]
) -> None:
    subprocess.run(["bash", str(REPO / "deploy" / "certs.sh"), str(tmp_path / "certs"),
                    "kf-service"], check=True, capture_output=True, timeout=60)  # fmt: skip
    service = start_kf_service(TLS_YAML)
    url = service.metrics_url.replace("http://", "https://")
    tls = {"KF_HEALTH_CA": "certs/ca.pem", "KF_HEALTH_CERT": "certs/kf-service.pem",
           "KF_HEALTH_KEY": "certs/kf-service.key"}  # fmt: skip
    assert healthcheck(tmp_path, KF_HEALTH_URL=url, **tls) == 0
    # without a certificate to present, the metrics refuse the check: unhealthy
    assert healthcheck(tmp_path, KF_HEALTH_URL=url) != 0
    assert service.stop() == 0
    assert healthcheck(tmp_path, KF_HEALTH_URL=url, **tls) != 0
