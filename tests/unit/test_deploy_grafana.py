"""deploy/grafana: the provisioned datasource is the one every panel names, the layout
is sound, and every query reads documented series of the selected instances.

That every query returns data from a real Prometheus is tests/integration/test_dashboard.py.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[2]
GRAFANA = ROOT / "deploy" / "grafana"


def dashboard() -> dict[str, Any]:
    result: dict[str, Any] = json.loads((GRAFANA / "dashboards" / "kf-service.json").read_text())
    return result


def documented_metrics() -> set[str]:
    text = (ROOT / "docs" / "protocol.md").read_text()
    section = text.split("## Metrics", 1)[1].split("\n## ", 1)[0]
    return set(re.findall(r"^\| `(kf_[a-z_]+)", section, flags=re.M))


def test_every_panel_uses_the_provisioned_datasource() -> None:
    provisioned = yaml.safe_load((GRAFANA / "provisioning" / "datasources" / "prometheus.yml")
                                 .read_text())["datasources"]  # fmt: skip
    assert [d["type"] for d in provisioned] == ["prometheus"]
    uid = provisioned[0]["uid"]
    board = dashboard()
    for panel in board["panels"]:
        assert panel["datasource"] == {"type": "prometheus", "uid": uid}, panel["title"]
        for target in panel["targets"]:
            assert target["datasource"]["uid"] == uid, panel["title"]
    for variable in board["templating"]["list"]:
        assert variable["datasource"]["uid"] == uid


def test_panels_have_unique_ids_and_do_not_overlap() -> None:
    panels = dashboard()["panels"]
    assert len({p["id"] for p in panels}) == len(panels)
    cells: set[tuple[int, int]] = set()
    for panel in panels:
        g = panel["gridPos"]
        assert g["x"] >= 0 and g["x"] + g["w"] <= 24, panel["title"]
        mine = {(x, y) for x in range(g["x"], g["x"] + g["w"])
                for y in range(g["y"], g["y"] + g["h"])}  # fmt: skip
        assert not cells & mine, f"{panel['title']} overlaps another panel"
        cells |= mine


def test_every_query_reads_documented_series_of_the_selected_instances() -> None:
    documented = documented_metrics() | {"up"}
    for panel in dashboard()["panels"]:
        assert panel["description"], panel["title"]
        refs = [t["refId"] for t in panel["targets"]]
        assert len(refs) == len(set(refs)) and refs, panel["title"]
        for target in panel["targets"]:
            expr = target["expr"]
            names = {re.sub(r"_bucket$", "", n) for n in re.findall(r"\b(kf_[a-z_]+|up)\{", expr)}
            assert names and names <= documented, f"{panel['title']}: {names - documented}"
            # every selector of the expression is limited to the chosen instances
            selectors = re.findall(r"\{([^}]*)\}", expr)
            assert selectors, expr
            for selector in selectors:
                assert 'job="kf-service"' in selector and 'instance=~"$instance"' in selector, expr


def test_the_instance_variable_lists_the_scraped_instances() -> None:
    (variable,) = dashboard()["templating"]["list"]
    assert variable["name"] == "instance"
    assert variable["query"]["query"] == 'label_values(up{job="kf-service"}, instance)'
    assert variable["includeAll"] and variable["allValue"] == ".*"


def test_the_dashboard_provider_reads_the_dashboards_folder() -> None:
    provider = yaml.safe_load((GRAFANA / "provisioning" / "dashboards" / "kf-service.yml")
                              .read_text())["providers"]  # fmt: skip
    assert [p["type"] for p in provider] == ["file"]
    assert provider[0]["options"]["path"] == "/var/lib/grafana/dashboards"
    assert dashboard()["uid"] == "kf-service"
