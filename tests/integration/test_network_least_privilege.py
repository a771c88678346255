"""Least privilege: every right that ``router.json5`` grants is needed by a flow.

For each single right (one message, one direction, one key expression of one rule) the
test runs a router with the shipped access control *minus that right* and shows that
the legitimate flow it is there for no longer delivers, while the same flow delivers
with the shipped file. A right without a flow here fails the completeness test, so a
new right comes with the flow that justifies it (docs/deploy.md, The security model).

The router runs in this process (the same Zenoh routing core as ``kf-router``, which
tests/integration/test_network_acl.py runs as a process), so that the 40-odd routers
cost a second each. The clients use the shipped client files and certificates made by
``deploy/certs.sh``; publishers are declared, as the real clients' are, so the
publisher's trap (egress ``declare_subscriber``) shows.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from kf_service.transport import Bus, BusSettings, zenoh_config

from ..conftest import REPO, free_port
from .conftest import wait_until

pytestmark = pytest.mark.integration

ZENOH = REPO / "deploy" / "zenoh"
Right = tuple[str, str, str, str]  # (rule id, message, flow, key expression)
FRAMES = 5
#: How long a flow that should deliver is given, and how long one that should not is
#: watched, s.
WAIT_S = 2.0
QUIET_S = 0.4


@contextlib.contextmanager
def inside(folder: Path) -> Iterator[None]:
    before = Path.cwd()
    os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(before)


def shipped() -> dict[str, object]:
    result: dict[str, object] = json.loads(
        str(zenoh_config(BusSettings(config_file=ZENOH / "router.json5")))
    )
    return result


def rights(config: dict[str, object]) -> list[Right]:
    acl = config["access_control"]
    assert isinstance(acl, dict)
    return [(r["id"], m, f, k) for r in acl["rules"] for m in r["messages"]
            for f in r["flows"] for k in r["key_exprs"]]  # fmt: skip


def without(config: dict[str, object], right: Right) -> dict[str, object]:
    """``config`` with one right taken out (its rule split into the rest)."""
    out = json.loads(json.dumps(config))
    acl = out["access_control"]
    rules, split = [], {}
    for rule in acl["rules"]:
        if rule["id"] != right[0]:
            rules.append(rule)
            continue
        parts = [dict(rule, id=f"{rule['id']}#{n}", messages=[m], flows=[f], key_exprs=[k])
                 for n, (m, f, k) in enumerate(
                     (m, f, k) for m in rule["messages"] for f in rule["flows"]
                     for k in rule["key_exprs"] if (rule["id"], m, f, k) != right)]  # fmt: skip
        rules += parts
        split[rule["id"]] = [p["id"] for p in parts]
    acl["rules"] = rules
    for policy in acl["policies"]:
        policy["rules"] = [r for rid in policy["rules"] for r in split.get(rid, [rid])]
    return out


class Count:
    def __init__(self) -> None:
        self.n = 0
        self._lock = threading.Lock()

    def __call__(self, *_: object) -> None:
        with self._lock:
            self.n += 1


class Net:
    """A router from ``config`` on a free port, and client sessions of it."""

    def __init__(self, folder: Path, config: dict[str, object]) -> None:
        self.folder = folder
        port = free_port()
        settings = json.loads(json.dumps(config))
        settings["listen"]["endpoints"] = [f"tls/127.0.0.1:{port}"]
        path = folder / f"router-{port}.json"
        path.write_text(json.dumps(settings))
        self.endpoint = f"tls/localhost:{port}"
        self.buses: list[Bus] = []
        with inside(folder):
            self.router = Bus(BusSettings(mode="router", config_file=path))

    def client(self, role: str) -> Bus:
        with inside(self.folder):
            bus = Bus(BusSettings(config_file=ZENOH / f"{role}.json5", connect=(self.endpoint,)))
        self.buses.append(bus)
        return bus

    def close(self) -> None:
        for bus in reversed(self.buses):
            bus.close()
        self.router.close()


# ---- the flows: each returns what arrived of FRAMES messages (or replies, tokens) ---------


Flow = Callable[[Net, float], int]


def data(publisher_role: str, key: str, subscriber_role: str, subscription: str) -> Flow:
    def flow(net: Net, wait_s: float) -> int:
        heard = Count()
        net.client(subscriber_role).subscribe(subscription, heard)
        time.sleep(0.2)  # the subscription reaches the router
        publish = net.client(publisher_role).publisher(key, drop_when_congested=False)
        # A new publisher sends its first puts before the router has told it who
        # listens (the notes measured 1 of 200 through without the right); a client
        # runs for hours, so the flow is judged once that answer is in.
        time.sleep(0.3)
        for _ in range(FRAMES):
            publish(b"{}")
        wait_until(lambda: heard.n >= FRAMES, timeout_s=wait_s)
        return heard.n

    return flow


def query(asker: str, selector: str, answerer: str, queryable: str) -> Flow:
    def flow(net: Net, wait_s: float) -> int:
        net.client(answerer).queryable(queryable, lambda: b"{}")
        time.sleep(0.2)
        return len(net.client(asker).query(selector, timeout_s=wait_s / 2))

    return flow


def token_seen(watcher: str, by_query: bool) -> Flow:
    def flow(net: Net, wait_s: float) -> int:
        if by_query:  # a fresh session asks: it has no subscriber to answer for it
            net.client("service").liveliness_token("kf/service/or-1")
            time.sleep(0.2)
            return len(net.client(watcher).alive("kf/service/**", timeout_s=wait_s / 2))
        seen = Count()
        net.client(watcher).watch_liveliness("kf/service/**", seen)
        time.sleep(0.2)
        net.client("service").liveliness_token("kf/service/or-1")
        wait_until(lambda: seen.n >= 1, timeout_s=wait_s)
        return seen.n

    return flow


FLOWS: dict[str, Flow] = {
    "raw to the service": data("tracker", "kf/raw/cam0/femur", "service", "kf/raw/**"),
    "geometry to the service": data(
        "tracker", "kf/geometry/cam0/femur", "service", "kf/geometry/**"
    ),
    "geometry query": query("service", "kf/geometry/**", "tracker", "kf/geometry/cam0/femur"),
    "filtered to the UI": data("service", "kf/filtered/cam0/femur", "ui", "kf/filtered/**"),
    "alerts to the UI": data("service", "kf/alerts/cam0/femur/1", "ui", "kf/alerts/**"),
    "raw to the recorder": data("tracker", "kf/raw/cam0/femur", "recorder", "kf/raw/**"),
    "truth to the recorder": data("tracker", "kf/truth/cam0/femur", "recorder", "kf/truth/**"),
    "filtered to the recorder": data(
        "service", "kf/filtered/cam0/femur", "recorder", "kf/filtered/**"
    ),
    "state query": query("ui", "kf/service/*/state", "service", "kf/service/or-1/state"),
    "token seen by the UI": token_seen("ui", by_query=False),
    "token asked by the UI": token_seen("ui", by_query=True),
    "token seen by a standby": token_seen("service", by_query=False),
    "token asked by a standby": token_seen("service", by_query=True),
}

#: Every right of router.json5, by rule: (message, flow, key) and the flow that stops
#: delivering without it.
NEEDED_BY_RULE: dict[str, dict[tuple[str, str, str], str]] = {
    "service-subscribe-inputs": {
        ("declare_subscriber", "ingress", "kf/raw/**"): "raw to the service",
        ("declare_subscriber", "ingress", "kf/geometry/**"): "geometry to the service",
    },
    "service-receive-inputs": {
        ("put", "egress", "kf/raw/**"): "raw to the service",
        ("put", "egress", "kf/geometry/**"): "geometry to the service",
    },
    "service-query-geometry": {
        ("query", "ingress", "kf/geometry/**"): "geometry query",
    },
    "service-receive-geometry-replies": {
        ("reply", "egress", "kf/geometry/**"): "geometry query",
    },
    "service-publish-outputs": {
        ("put", "ingress", "kf/filtered/**"): "filtered to the UI",
        ("put", "ingress", "kf/alerts/**"): "alerts to the UI",
    },
    "service-learn-output-subscribers": {
        ("declare_subscriber", "egress", "kf/filtered/**"): "filtered to the UI",
        ("declare_subscriber", "egress", "kf/alerts/**"): "alerts to the UI",
    },
    "service-liveliness-token": {
        ("liveliness_token", "ingress", "kf/service/**"): "token seen by the UI",
    },
    "service-watch-instances": {
        ("declare_liveliness_subscriber", "ingress", "kf/service/**"): "token seen by a standby",
        ("liveliness_query", "ingress", "kf/service/**"): "token asked by a standby",
    },
    "service-see-instances": {
        ("liveliness_token", "egress", "kf/service/**"): "token seen by a standby",
    },
    "service-answer-state": {
        ("declare_queryable", "ingress", "kf/service/*/state"): "state query",
        ("reply", "ingress", "kf/service/*/state"): "state query",
    },
    "service-receive-state-queries": {
        ("query", "egress", "kf/service/*/state"): "state query",
    },
    "tracker-cam0-publish": {
        ("put", "ingress", "kf/raw/cam0/**"): "raw to the service",
        ("put", "ingress", "kf/truth/cam0/**"): "truth to the recorder",
        ("put", "ingress", "kf/geometry/cam0/**"): "geometry to the service",
    },
    "tracker-cam0-learn-subscribers": {
        ("declare_subscriber", "egress", "kf/raw/**"): "raw to the service",
        ("declare_subscriber", "egress", "kf/truth/**"): "truth to the recorder",
        ("declare_subscriber", "egress", "kf/geometry/**"): "geometry to the service",
    },
    "tracker-cam0-answer-geometry": {
        ("declare_queryable", "ingress", "kf/geometry/cam0/**"): "geometry query",
        ("reply", "ingress", "kf/geometry/cam0/**"): "geometry query",
    },
    "tracker-cam0-receive-geometry-queries": {
        ("query", "egress", "kf/geometry/**"): "geometry query",
    },
    "ui-subscribe-outputs": {
        ("declare_subscriber", "ingress", "kf/filtered/**"): "filtered to the UI",
        ("declare_subscriber", "ingress", "kf/alerts/**"): "alerts to the UI",
    },
    "ui-receive-outputs": {
        ("put", "egress", "kf/filtered/**"): "filtered to the UI",
        ("put", "egress", "kf/alerts/**"): "alerts to the UI",
    },
    "ui-watch-instances": {
        ("declare_liveliness_subscriber", "ingress", "kf/service/**"): "token seen by the UI",
        ("liveliness_query", "ingress", "kf/service/**"): "token asked by the UI",
    },
    "ui-see-instances": {
        ("liveliness_token", "egress", "kf/service/**"): "token seen by the UI",
    },
    "ui-query-state": {
        ("query", "ingress", "kf/service/*/state"): "state query",
    },
    "ui-receive-state": {
        ("reply", "egress", "kf/service/*/state"): "state query",
    },
    "recorder-subscribe-all": {
        ("declare_subscriber", "ingress", "kf/**"): "raw to the recorder",
    },
    "recorder-receive-all": {
        ("put", "egress", "kf/**"): "filtered to the recorder",
    },
}
NEEDED: dict[Right, str] = {
    (rule, message, direction, key): flow
    for rule, needed in NEEDED_BY_RULE.items()
    for (message, direction, key), flow in needed.items()
}


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("least-privilege")
    subprocess.run(["bash", str(REPO / "deploy" / "certs.sh"), str(folder / "certs"),
                    "router", "kf-service", "tracker-cam0", "ui-nav", "recorder"],
                   check=True, capture_output=True, timeout=60)  # fmt: skip
    return folder


def run(site: Path, config: dict[str, object], flow: str, wait_s: float) -> int:
    net = Net(site, config)
    try:
        return FLOWS[flow](net, wait_s)
    finally:
        net.close()


def test_every_right_is_listed_with_its_flow() -> None:
    assert set(rights(shipped())) == set(NEEDED)
    assert set(NEEDED.values()) <= set(FLOWS)


@pytest.mark.parametrize("flow", sorted(FLOWS))
def test_the_flow_delivers_with_the_shipped_rights(site: Path, flow: str) -> None:
    expected = 1 if flow.startswith(("token", "geometry query", "state")) else FRAMES
    assert run(site, shipped(), flow, WAIT_S) == expected


@pytest.mark.parametrize("right", sorted(NEEDED), ids=[":".join(r) for r in sorted(NEEDED)])
def test_without_the_right_its_flow_delivers_nothing(site: Path, right: Right) -> None:
    assert run(site, without(shipped(), right), NEEDED[right], QUIET_S) == 0
