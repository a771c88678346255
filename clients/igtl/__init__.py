"""``kf-igtl``: kf-service as an OpenIGTLink source for 3D Slicer (docs/slicer.md).

A Zenoh subscriber of ``{prefix}/filtered/**`` and ``{prefix}/alerts/**`` on one side,
an OpenIGTLink server (PlusServer's role, port 18944) on the other. The modules, each
with one job:

- ``crc64``, ``codec``, ``content``: the OpenIGTLink wire format (our own codec: see
  the README's dependency section);
- ``naming``, ``alerts``, ``translate``, ``messages``: contract messages to OpenIGTLink
  messages (pure);
- ``decimate``: ``--rate``, newest wins; ``queue``: one client's bounded queue;
- ``inbound``: what clients send, checked; ``client``: one connection;
- ``intake``: the hand-off from Zenoh's callbacks; ``streams``: which streams are
  bridged; ``server``: the loop;
- ``metrics``: Prometheus; ``cli``: the command.
"""

from .codec import CodecError, Header, pack_message, parse_header, split_body
from .content import Point, Status
from .naming import DeviceNames, frame_name

__all__ = [
    "CodecError",
    "DeviceNames",
    "Header",
    "Point",
    "Status",
    "frame_name",
    "pack_message",
    "parse_header",
    "split_body",
]
