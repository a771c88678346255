"""``kf-sim --lockstep``: each raw frame waits for the service's answer to the one before.

kf-service keeps only the newest waiting frame of an array and sheds one that a newer
frame overtakes (docs/protocol.md, "Timeliness"): what a UI wants live, but not what a
validation run wants. In lockstep the simulator (or the replay) publishes a raw frame
only once the service has published the filtered frame of the array's previous one,
so every frame is filtered, in order, whatever the host's load: a replay then
reproduces the recorded output bit for bit. The scheduled pace still holds as a lower
bound on the time between frames (``--speed``; 0 runs as fast as the service answers).

A frame the service does not answer within ``timeout_s`` (rejected, or shed after a
stall past its age bound) is counted and the run goes on.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import msgspec

from kf_service.transport import Bus
from kf_service.wire import parse_stream_key


class _Seq(msgspec.Struct):
    """Just the ``seq`` of a RawFrame or a FilteredFrame."""

    seq: int


_SEQ = msgspec.json.Decoder(_Seq)


class Lockstep:
    """Holds each raw put until the service answered it.

    Args:
        bus: the simulator's session (it subscribes to ``{prefix}/filtered/**``).
        prefix: the key prefix.
        timeout_s: how long a frame waits for its answer, s.
    """

    def __init__(self, bus: Bus, prefix: str, timeout_s: float = 1.0) -> None:
        self._prefix = prefix
        self._timeout_s = timeout_s
        self._answered: dict[tuple[str, str], int] = {}
        self._changed = threading.Condition()
        #: Frames that got no answer within the timeout.
        self.unanswered = 0
        bus.subscribe(f"{prefix}/filtered/**", self._on_filtered)

    def _on_filtered(self, key: str, payload: bytes) -> None:
        try:
            stream = parse_stream_key(self._prefix, "filtered", key)
            seq = _SEQ.decode(payload).seq
        except (ValueError, msgspec.DecodeError):
            return
        with self._changed:  # one publisher per stream: answers come in order
            self._answered[stream] = seq
            self._changed.notify_all()

    def wrap(
        self, tracker: str, array: str, put: Callable[[bytes], None]
    ) -> Callable[[bytes], None]:
        """``put`` for the raw frames of ``tracker/array``, returning once answered."""
        stream = (tracker, array)

        def put_answered(payload: bytes) -> None:
            seq = _SEQ.decode(payload).seq
            put(payload)
            with self._changed:
                done = self._changed.wait_for(
                    lambda: self._answered.get(stream, -1) == seq, self._timeout_s
                )
            if not done:
                self.unanswered += 1

        return put_answered
