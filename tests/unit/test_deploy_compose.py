"""deploy/compose.yaml and the Dockerfile, checked without a Docker engine: every file
compose mounts exists (the site's certificates: every one is a file deploy/certs.sh
makes), every image is pinned, and every port and path agrees with the files it names.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml

from kf_service.config import ServiceConfig, load_config

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
CERTS_VARIABLE = "${KF_CERTS:-./certs}"


def compose() -> dict[str, Any]:
    document: dict[str, Any] = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    return document


def services() -> dict[str, Any]:
    result: dict[str, Any] = compose()["services"]
    return result


def binds(service: str) -> list[tuple[str, str]]:
    """(source, target) of the service's bind mounts (not its named volumes)."""
    mounts = []
    for volume in services()[service].get("volumes", []):
        # a source may start with ${KF_CERTS:-./certs}, whose ":" is not a separator
        variable = volume[: volume.index("}") + 1] if volume.startswith("${") else ""
        source, target = volume[len(variable):].split(":")[:2]
        source = variable + source
        if source.startswith((".", "$")):
            mounts.append((source, target))
    return mounts


def zenoh_version() -> str:
    pin = re.search(r'"eclipse-zenoh>=([0-9.]+),<([0-9.]+)"', (ROOT / "pyproject.toml").read_text())
    assert pin, "pyproject.toml pins eclipse-zenoh to one minor range"
    return pin.group(1)


def test_every_mounted_repository_file_exists() -> None:
    for name in services():
        for source, _ in binds(name):
            if source.startswith(CERTS_VARIABLE):
                continue  # the site's own, below
            assert (DEPLOY / source).exists(), f"{name} mounts {source}, which is missing"


def test_every_mounted_certificate_is_one_certs_sh_makes(tmp_path: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    wanted: dict[str, list[str]] = {}
    for name in services():
        for source, target in binds(name):
            if source.startswith(CERTS_VARIABLE):
                file = source.removeprefix(CERTS_VARIABLE + "/")
                wanted.setdefault(name, []).append(file)
                assert Path(target).name == file, f"{name}: {source} mounted as {target}"
    identities = sorted({f.rsplit(".", 1)[0] for files in wanted.values() for f in files} - {"ca"})
    # the command the compose file's header gives, in a scratch folder
    header = (DEPLOY / "compose.yaml").read_text().split("certs.sh deploy/certs", 1)[1]
    assert sorted(header.split("(")[0].split()) == identities
    subprocess.run(["bash", str(DEPLOY / "certs.sh"), str(tmp_path), *identities], check=True,
                   capture_output=True, timeout=60)  # fmt: skip
    for name, files in wanted.items():
        for file in files:
            assert (tmp_path / file).is_file(), f"{name} mounts {file}: certs.sh makes no such"
        keys = [f for f in files if f.endswith(".key")]
        assert len(keys) <= 1 and "ca.key" not in keys, f"{name} would hold {keys}"


def test_every_image_is_pinned() -> None:
    for name, service in services().items():
        image = service["image"]
        repository, _, tag = image.rpartition(":")
        assert repository and "@sha256:" not in image, image
        assert re.fullmatch(r"v?\d+\.\d+\.\d+", tag), f"{name}: {image} is not an exact version"


def test_the_router_is_the_zenoh_of_pyproject() -> None:
    assert services()["router"]["image"] == f"eclipse/zenoh:{zenoh_version()}"


def test_the_built_image_is_this_version_and_the_recorder_shares_it() -> None:
    version = re.search(r'^version = "([^"]+)"', (ROOT / "pyproject.toml").read_text(), re.M)
    assert version
    svc = services()["kf-service"]
    assert svc["image"] == f"kf-service:{version.group(1)}"
    assert (DEPLOY / svc["build"]["context"] / svc["build"]["dockerfile"]).resolve() == (
        ROOT / "Dockerfile"
    )
    assert services()["kf-record"]["image"] == svc["image"]
    assert services()["kf-record"]["profiles"] == ["record"]


def option(command: list[str], flag: str) -> str:
    return command[command.index(flag) + 1]


def test_the_router_runs_the_shipped_file_on_its_published_port() -> None:
    router = services()["router"]
    config = option(router["command"], "--config")
    mounted = dict((target, source) for source, target in binds("router"))
    assert mounted[config] == "./zenoh/router.json5"
    listen = re.search(r'endpoints: \["tls/0\.0\.0\.0:(\d+)"\]',
                       (DEPLOY / "zenoh" / "router.json5").read_text())  # fmt: skip
    assert listen
    assert router["ports"] == [f"{listen.group(1)}:{listen.group(1)}"]
    # router.json5's certs/... resolve in the working directory, where they are mounted
    for file in ("ca.pem", "router.pem", "router.key"):
        assert f"{router['working_dir']}/certs/{file}" in mounted


def test_clients_connect_to_the_router_by_its_service_name_and_port() -> None:
    port = services()["router"]["ports"][0].split(":")[-1]
    for name in ("kf-service", "kf-record"):
        assert option(services()[name]["command"], "--connect") == f"tls/router:{port}"
    # the router's certificate carries that name (certs.sh: DNS:<name> on every cert)
    assert "DNS:$name" in (DEPLOY / "certs.sh").read_text()


def dockerfile() -> str:
    return (ROOT / "Dockerfile").read_text()


def image_files() -> dict[str, str]:
    """Where the Dockerfile COPYs the deploy files: target path → source path."""
    files = {}
    for line in dockerfile().splitlines():
        parts = line.split()
        if parts[:1] == ["COPY"] and parts[1].startswith("deploy/"):
            *sources, target = parts[1:]
            for source in sources:
                files[target.rstrip("/") + "/" + Path(source).name if target.endswith("/")
                      else target] = source  # fmt: skip
    return files


def test_the_service_runs_a_shipped_zenoh_file_and_a_valid_yaml(tmp_path: Path) -> None:
    svc = services()["kf-service"]
    zenoh_file = option(svc["command"], "--zenoh-config")
    assert image_files()[zenoh_file] == "deploy/zenoh/service.json5"
    recorder = services()["kf-record"]
    assert image_files()[option(recorder["command"], "--zenoh-config")] == (
        "deploy/zenoh/recorder.json5"
    )
    # the inline YAML, loaded by the service's own loader beside the certificates it names
    (config,) = svc["configs"]
    assert option(svc["command"], "--config") == config["target"]
    content = compose()["configs"][config["source"]]["content"]
    folder = tmp_path / "etc-kf"
    (folder / "certs").mkdir(parents=True)
    for _, target in binds("kf-service"):
        assert target.startswith("/etc/kf/certs/")
        (folder / "certs" / Path(target).name).write_text("placeholder")
    (folder / "kf.yaml").write_text(content)
    loaded = load_config(folder / "kf.yaml").service
    assert loaded.metrics.tls is not None and loaded.metrics.tls.client_auth_required
    # its working directory (the image's) holds certs/ for service.json5's paths too
    workdir = re.findall(r"^WORKDIR (\S+)", dockerfile(), re.M)[-1]
    assert workdir == str(Path(config["target"]).parent)
    assert loaded.metrics.port == ServiceConfig().metrics.port


def test_prometheus_scrapes_the_service_and_grafana_reads_prometheus() -> None:
    metrics_port = ServiceConfig().metrics.port
    scrape = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())
    (job,) = scrape["scrape_configs"]
    assert job["static_configs"] == [{"targets": [f"kf-service:{metrics_port}"]}]
    assert job["scheme"] == "https"  # the inline YAML serves TLS only
    mounted = dict((target, source) for source, target in binds("prometheus"))
    assert mounted["/etc/prometheus/prometheus.yml"] == "./prometheus/prometheus.yml"
    for rules in scrape["rule_files"]:
        assert f"/etc/prometheus/{rules}" in mounted
    for key in ("ca_file", "cert_file", "key_file"):
        assert f"/etc/prometheus/{job['tls_config'][key]}" in mounted
    datasource = yaml.safe_load(
        (DEPLOY / "grafana" / "provisioning" / "datasources" / "prometheus.yml").read_text()
    )["datasources"][0]
    prometheus_port = services()["prometheus"]["ports"][0].split(":")[-1]
    assert datasource["url"] == f"http://prometheus:{prometheus_port}"
    grafana = dict((target, source) for source, target in binds("grafana"))
    assert grafana["/etc/grafana/provisioning"] == "./grafana/provisioning"
    provider = yaml.safe_load(
        (DEPLOY / "grafana" / "provisioning" / "dashboards" / "kf-service.yml").read_text()
    )["providers"][0]
    assert grafana[provider["options"]["path"]] == "./grafana/dashboards"
    home = services()["grafana"]["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert (DEPLOY / "grafana" / "dashboards" / Path(home).name).is_file()
    assert json.loads((DEPLOY / "grafana" / "dashboards" / "kf-service.json").read_text())


def test_the_healthcheck_asks_the_service_where_it_serves() -> None:
    env = services()["kf-service"]["environment"]
    assert env["KF_HEALTH_URL"] == f"https://127.0.0.1:{ServiceConfig().metrics.port}/metrics"
    mounted = {target for _, target in binds("kf-service")}
    for variable in ("KF_HEALTH_CA", "KF_HEALTH_CERT", "KF_HEALTH_KEY"):
        assert f"/etc/kf/{env[variable]}" in mounted


def test_grafana_has_no_default_password_and_prometheus_stays_local() -> None:
    grafana = services()["grafana"]["environment"]
    assert grafana["GF_SECURITY_ADMIN_PASSWORD"].startswith("${GRAFANA_ADMIN_PASSWORD:?")
    assert grafana["GF_AUTH_ANONYMOUS_ENABLED"] == "false"
    assert all(p.startswith("127.0.0.1:") for p in services()["prometheus"]["ports"])
    assert "ports" not in services()["kf-service"]


# ---- the Dockerfile ------------------------------------------------------------------


def test_the_base_image_is_pinned() -> None:
    (base,) = re.findall(r"^FROM (\S+)", dockerfile(), re.M)
    assert re.fullmatch(r"python:\d+\.\d+\.\d+-slim-[a-z]+", base) or "@sha256:" in base, base


def test_the_image_runs_as_a_numeric_non_root_user() -> None:
    users = re.findall(r"^USER (\S+)", dockerfile(), re.M)
    assert users and users[-1].isdigit() and users[-1] != "0"


def test_the_image_exposes_only_the_metrics_port() -> None:
    exposed = [p for line in re.findall(r"^EXPOSE (.+)$", dockerfile(), re.M) for p in line.split()]
    assert exposed == [str(ServiceConfig().metrics.port)]


def healthcheck_command() -> list[str]:
    """The HEALTHCHECK's exec form, as Docker would run it."""
    text = dockerfile().replace("\\\n", " ")
    found = re.search(r"^HEALTHCHECK .*?CMD (\[.*\])$", text, re.M)
    assert found, "no HEALTHCHECK in exec form"
    command: list[str] = json.loads(found.group(1))
    return command


def test_the_healthcheck_fetches_the_metrics() -> None:
    command = healthcheck_command()
    assert command[:2] == ["python", "-c"]
    assert "/metrics" in command[2] and "urlopen" in command[2]


def test_hadolint_passes() -> None:
    hadolint = shutil.which("hadolint") or str(ROOT / ".venv" / "bin" / "hadolint")
    if not Path(hadolint).exists():
        pytest.skip("hadolint not installed (the test extra has it)")
    result = subprocess.run([hadolint, str(ROOT / "Dockerfile")], capture_output=True, text=True,
                            timeout=60)  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
