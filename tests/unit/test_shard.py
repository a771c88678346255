"""Shards split the streams with no overlap and no gap; a standby serves only alone."""

from __future__ import annotations

import zlib

import pytest

from kf_service.shard import Shard, ShardRole, parse_token, token_key, tokens_of


def test_shards_cover_every_stream_once() -> None:
    streams = [(f"cam{t}", f"array{a}") for t in range(5) for a in range(40)]
    for count in (1, 2, 3, 7):
        shards = [Shard(k, count) for k in range(count)]
        owners = [[s for s in shards if s.owns(*stream)] for stream in streams]
        assert all(len(found) == 1 for found in owners)
        if count > 1:  # and no shard is empty for 200 streams
            assert {found[0].index for found in owners} == set(range(count))
    # The hash is documented: CRC-32 of "tracker/array", the same on every host.
    assert Shard(zlib.crc32(b"cam0/femur") % 3, 3).owns("cam0", "femur")


@pytest.mark.parametrize("text", ["2/2", "-1/2", "1", "a/b", "0/0", "1/2/3"])
def test_bad_shards_are_refused(text: str) -> None:
    with pytest.raises(ValueError):
        Shard.parse(text)


def test_tokens_name_the_instance_the_shard_and_since_when() -> None:
    shard = Shard.parse("1/4")
    key = token_key("site/or3", "svc-b", shard, 1_765_000_000_123)
    assert key == "site/or3/service/svc-b/shard/1-4/1765000000123"
    assert parse_token(key) == ("svc-b", 1_765_000_000_123)
    assert tokens_of("site/or3", shard) == "site/or3/service/*/shard/1-4/*"
    assert parse_token("kf/service/svc-b") is None
    assert parse_token("kf/service/svc-b/shard/1-4/soon") is None


def test_a_standby_serves_only_once_the_active_token_goes() -> None:
    role = ShardRole("b", standby=True)
    role.heard(token_key("kf", "a", Shard(), 100), True)
    assert role.decide(now_ns=200) is None and role.since_ns is None
    role.heard(token_key("kf", "b", Shard(), 50), True)  # its own: ignored
    assert role.decide(now_ns=250) is None
    role.heard(token_key("kf", "a", Shard(), 100), False)
    assert role.decide(now_ns=300) == "serve" and role.since_ns == 300
    assert role.decide(now_ns=400) is None  # goes on serving


def test_of_two_serving_the_later_wins_and_the_other_steps_down() -> None:
    old = ShardRole("a", standby=False)
    assert old.decide(now_ns=100) == "serve"  # an active instance serves at once
    # It hung; its standby took over at 500; it comes back and sees that token.
    old.heard(token_key("kf", "b", Shard(), 500), True)
    assert old.decide(now_ns=900) == "step down" and old.since_ns is None
    # From then on it is a standby: it waits while b serves.
    assert old.decide(now_ns=1000) is None
    new = ShardRole("b", standby=True)
    new.heard(token_key("kf", "a", Shard(), 100), True)
    new.heard(token_key("kf", "a", Shard(), 100), False)
    assert new.decide(now_ns=500) == "serve"
    new.heard(token_key("kf", "a", Shard(), 100), True)  # the old one's stale token
    assert new.decide(now_ns=900) is None  # b began later: it stays
