"""The shipped Zenoh files say what docs/deploy.md and the transport's defaults say.

Each file is read back through Zenoh's own parser (``transport.zenoh_config``), so a
value Zenoh would ignore or misread fails here; Zenoh accepts a typo inside
``connect.retry`` silently, which is why those values are read back one by one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from kf_service.bus_settings import (
    DEFAULT_KEEP_ALIVE,
    DEFAULT_LEASE_MS,
    DEFAULT_REAL_TIME_BATCHES,
    DEFAULT_RETRY,
    DEFAULT_WAIT_BEFORE_DROP_US,
)
from kf_service.transport import BusSettings, zenoh_config

ZENOH = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
#: client file → the certificate common name it presents
CLIENTS = {
    "service": "kf-service",
    "tracker": "tracker-cam0",
    "ui": "ui-nav",
    "recorder": "recorder",
}


def parsed(name: str) -> dict[str, Any]:
    """``deploy/zenoh/{name}.json5`` as Zenoh reads it (every key, defaults filled in)."""
    config = zenoh_config(BusSettings(config_file=ZENOH / f"{name}.json5"))
    result: dict[str, Any] = json.loads(str(config))
    return result


@pytest.mark.parametrize("name", sorted(CLIENTS))
def test_a_client_file_is_a_tls_client_of_the_router_only(name: str) -> None:
    c = parsed(name)
    assert c["mode"] == "client"
    assert c["connect"]["endpoints"] == ["tls/localhost:7447"]
    assert c["listen"]["endpoints"] == []
    assert c["scouting"]["multicast"]["enabled"] is False
    assert c["scouting"]["gossip"]["enabled"] is False
    assert c["transport"]["link"]["protocols"] == ["tls"]


@pytest.mark.parametrize("name", sorted(CLIENTS))
def test_a_client_file_presents_its_own_certificate(name: str) -> None:
    tls = parsed(name)["transport"]["link"]["tls"]
    cn = CLIENTS[name]
    assert tls["root_ca_certificate"] == "certs/ca.pem"
    assert tls["connect_certificate"] == f"certs/{cn}.pem"
    assert tls["connect_private_key"] == f"certs/{cn}.key"
    assert tls["enable_mtls"] is True  # without it the router refuses: CertificateRequired
    assert tls["verify_name_on_connect"] is True
    assert tls["close_link_on_expiration"] is True


@pytest.mark.parametrize("name", sorted(CLIENTS))
def test_a_client_file_states_the_transports_defaults(name: str) -> None:
    # A file speaks for itself (bus_settings.py): the values the service would use
    # without a file must be written in it.
    c = parsed(name)
    tx = c["transport"]["link"]["tx"]
    assert tx["lease"] == DEFAULT_LEASE_MS
    assert tx["keep_alive"] == DEFAULT_KEEP_ALIVE
    assert tx["queue"]["congestion_control"]["drop"]["wait_before_drop"] == (
        DEFAULT_WAIT_BEFORE_DROP_US
    )
    assert tx["queue"]["size"]["real_time"] == DEFAULT_REAL_TIME_BATCHES
    assert c["connect"]["retry"] == DEFAULT_RETRY
    # fail at once rather than wait on the first endpoint only (see the file)
    assert c["connect"]["timeout_ms"] == 0
    assert c["connect"]["exit_on_failure"] is True


def test_the_router_listens_on_tls_only_with_mutual_tls() -> None:
    r = parsed("router")
    assert r["mode"] == "router"
    assert r["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert r["connect"]["endpoints"] == []
    assert r["scouting"]["multicast"]["enabled"] is False
    assert r["scouting"]["gossip"]["enabled"] is False
    assert r["adminspace"]["enabled"] is False
    link = r["transport"]["link"]
    assert link["protocols"] == ["tls"]
    assert link["tls"]["enable_mtls"] is True
    assert link["tls"]["root_ca_certificate"] == "certs/ca.pem"
    assert link["tls"]["listen_certificate"] == "certs/router.pem"
    assert link["tls"]["listen_private_key"] == "certs/router.key"
    assert link["tx"]["lease"] == DEFAULT_LEASE_MS
    assert link["tx"]["keep_alive"] == DEFAULT_KEEP_ALIVE
    # it relays to every subscriber as the clients send
    assert link["tx"]["queue"]["size"]["real_time"] == DEFAULT_REAL_TIME_BATCHES
    assert link["tx"]["queue"]["congestion_control"]["drop"]["wait_before_drop"] == (
        DEFAULT_WAIT_BEFORE_DROP_US
    )


def test_the_access_control_denies_by_default_and_only_allows() -> None:
    acl = parsed("router")["access_control"]
    assert acl["enabled"] is True
    assert acl["default_permission"] == "deny"
    ids = [rule["id"] for rule in acl["rules"]]
    assert len(ids) == len(set(ids))
    for rule in acl["rules"]:
        assert rule["permission"] == "allow", rule["id"]
        assert rule["flows"], rule["id"]  # never left to Zenoh's "both" default
        assert "**" not in rule["key_exprs"], f"{rule['id']} grants every key"
        assert all(k.startswith("kf/") for k in rule["key_exprs"]), rule["id"]


def test_every_rule_belongs_to_one_identity_and_every_identity_is_a_client_file() -> None:
    acl = parsed("router")["access_control"]
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    used: list[str] = []
    names: set[str] = set()
    for policy in acl["policies"]:
        used += policy["rules"]
        for subject in policy["subjects"]:
            names.update(subjects[subject])
    assert sorted(used) == sorted(rule["id"] for rule in acl["rules"])  # each once
    assert all(subjects.values()), "a subject without a CN would match every session"
    assert names == set(CLIENTS.values())


def rights(cn: str) -> set[tuple[str, str, str]]:
    """Every (message, flow, key expression) the router allows ``cn``."""
    acl = parsed("router")["access_control"]
    subjects = {s["id"] for s in acl["subjects"] if cn in s["cert_common_names"]}
    rule_ids = {r for p in acl["policies"] if subjects & set(p["subjects"]) for r in p["rules"]}
    return {
        (message, flow, key)
        for rule in acl["rules"] if rule["id"] in rule_ids
        for message in rule["messages"] for flow in rule["flows"] for key in rule["key_exprs"]
    }  # fmt: skip


def test_only_the_service_may_publish_outputs_and_hold_service_tokens() -> None:
    for cn in CLIENTS.values():
        ingress = {(m, k) for m, f, k in rights(cn) if f == "ingress"}
        writes = {k for m, k in ingress if m in ("put", "delete", "liveliness_token", "reply")}
        outputs = {k for k in writes if k.startswith(("kf/filtered", "kf/alerts", "kf/service"))}
        if cn == "kf-service":
            assert outputs == {"kf/filtered/**", "kf/alerts/**", "kf/service/**",
                               "kf/service/*/state"}  # fmt: skip
        else:
            assert outputs == set(), cn
        assert not any(m == "delete" for m, _ in ingress), f"{cn} may delete"


def test_the_tracker_writes_only_its_own_cameras_keys() -> None:
    writes = {k for m, f, k in rights("tracker-cam0") if f == "ingress" and m in ("put", "reply")}
    assert writes == {"kf/raw/cam0/**", "kf/truth/cam0/**", "kf/geometry/cam0/**"}


@pytest.mark.parametrize("cn", ["ui-nav", "recorder"])
def test_readers_send_nothing(cn: str) -> None:
    sent = {m for m, f, _ in rights(cn) if f == "ingress"}
    assert sent <= {"declare_subscriber", "declare_liveliness_subscriber",
                    "liveliness_query", "query"}  # fmt: skip


def test_docs_deploy_lists_exactly_the_rights_of_router_json5() -> None:
    # docs/deploy.md's security table is what IT and a regulator read: it must be the file.
    text = (ZENOH.parents[1] / "docs" / "deploy.md").read_text()
    table = text.split("| rule | identity | messages | flows | key expressions | why |", 1)[1]
    documented = set()
    for line in table.split("\n\n", 1)[0].splitlines():
        if not line.startswith("| `"):
            continue  # the header's end, the separator
        rule, identity, messages, flows, keys, why = (c.strip() for c in line.strip("|").split("|"))
        assert why, f"{rule}: no reason given"
        documented.add((rule.strip("`"), identity, frozenset(messages.split(", ")),
                        frozenset(flows.split(", ")),
                        frozenset(k.strip("`") for k in keys.split(", "))))  # fmt: skip
    acl = parsed("router")["access_control"]
    names = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    owner = {rule: ", ".join(cn for s in p["subjects"] for cn in names[s])
             for p in acl["policies"] for rule in p["rules"]}  # fmt: skip
    granted = {
        (r["id"], owner[r["id"]], frozenset(r["messages"]), frozenset(r["flows"]),
         frozenset(r["key_exprs"]))
        for r in acl["rules"]
    }  # fmt: skip
    assert documented == granted


def test_the_router_serves_at_once() -> None:
    # no scouting, so no scouting delay before it serves (0.5 s by default)
    assert parsed("router")["scouting"]["delay"] == 0
