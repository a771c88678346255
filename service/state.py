"""The state reply, and the rate at which the worker gives it.

A UI that joins late asks ``{prefix}/service/{instance}/state`` for what is tracked now.
The reply is bounded (``limits.state_max_arrays`` arrays, the total beside them), and
queries are answered between frames at most ``limits.state_replies_per_s``: a flood of
queries waits in Zenoh's ring (the oldest overwritten) rather than in the frame path.
"""

from __future__ import annotations

from . import __version__
from .pipeline import ArrayPipeline
from .tools import ToolBook
from .wire import ActiveAlert, ServiceState


def service_state(
    pipelines: list[ArrayPipeline],
    tools: ToolBook,
    *,
    instance: str,
    uptime_s: float,
    config_digest: str,
    max_arrays: int,
    shard: str = "0/1",
    serving_since_ns: int | None = None,
) -> ServiceState:
    """Streams, fiducial status, active alerts and the geometry of each, for the first
    ``max_arrays`` of ``pipelines``, and the definitions heard for arrays not tracked."""
    listed = pipelines[:max_arrays]
    tracked = [(p.tracker_name, p.array_name) for p in listed]
    seen = set(tracked)
    quiet = [key for key in tools.heard() if key not in seen]
    return ServiceState(
        version=__version__,
        instance=instance,
        uptime_s=round(uptime_s, 3),
        config_digest=config_digest,
        arrays=[p.state() for p in listed],
        active_alerts=[
            ActiveAlert(tracker=p.tracker_name, array=p.array_name, alert=a)
            for p in listed
            for a in p.active.values()
        ],
        arrays_total=len(pipelines),
        tools=[tools.state(*key) for key in (tracked + quiet)[:max_arrays]],
        shard=shard,
        role="active" if serving_since_ns is not None else "standby",
        serving_since_ns=serving_since_ns,
    )


class ReplyBudget:
    """A token bucket: ``rate_per_s`` replies per second, a burst of up to one second's.

    Args:
        rate_per_s: replies per second.
        now_ns: the clock's reading at the start, ns.
    """

    def __init__(self, rate_per_s: float, now_ns: int) -> None:
        self._rate = rate_per_s
        self._burst = max(rate_per_s, 1.0)
        self._tokens = 1.0
        self._last_ns = now_ns

    def allowance(self, now_ns: int) -> int:
        """Replies that may be given now (then ``spend`` what was given)."""
        elapsed_s = (now_ns - self._last_ns) * 1e-9
        self._last_ns = now_ns
        self._tokens = min(self._burst, self._tokens + self._rate * elapsed_s)
        return int(self._tokens)

    def spend(self, replies: int) -> None:
        """``replies`` were given."""
        self._tokens -= replies
