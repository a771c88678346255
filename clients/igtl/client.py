"""One connected OpenIGTLink client: its socket, its header version, its own queue.

The socket is non-blocking. A batch of messages is written with one ``send``; what the
socket does not take stays in flight, and everything newer waits in the client's
``SendQueue`` (newest wins per device name) until the socket is writable again, so a
client that reads slowly, or not at all, costs the others nothing. The kernel's send
buffer is kept small (``SEND_BUFFER_BYTES``) for the same reason: a large one would
hold seconds of old poses for a slow client, ahead of the newest.
"""

from __future__ import annotations

import socket

from .inbound import InboundParser
from .messages import Outgoing
from .queue import SendQueue

#: Requested SO_SNDBUF per client, bytes (Linux doubles it): ~0.2 s of one array's
#: TRANSFORM and POINT at 200 fps.
SEND_BUFFER_BYTES = 32_768
#: Bytes read from a client at a time.
RECV_BYTES = 65_536


class ClientConnection:
    """A client of the bridge.

    Attributes:
        version: the highest header version the client has sent (1 until it sends a
            version 2 message, as PlusServer decides).
        progress_s: when its socket last took bytes while some were waiting (monotonic
            s), or None when nothing waits: how long it has been stalled.
    """

    def __init__(self, sock: socket.socket, peer: str, max_events: int = 256) -> None:
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # a pose must not wait
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        self.sock = sock
        self.peer = peer
        self.version = 1
        self.queue = SendQueue(max_events)
        self.progress_s: float | None = None
        self._parser = InboundParser()
        self._inflight: memoryview | None = None
        self._inflight_messages: list[Outgoing] = []

    def fileno(self) -> int:
        """The socket's file descriptor."""
        return self.sock.fileno()

    def receive(self) -> bool:
        """Read what the client sent; False when it has closed the connection.

        Raises:
            GarbageError: the bytes are not OpenIGTLink.
        """
        try:
            data = self.sock.recv(RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return True
        except OSError:  # reset by the peer
            return False
        if not data:
            return False
        for header in self._parser.feed(data):
            self.version = max(self.version, header.version)
        return True

    @property
    def wants_write(self) -> bool:
        """Whether bytes are waiting for the socket to become writable."""
        return self._inflight is not None

    def send(self, messages: list[Outgoing], now_s: float) -> list[Outgoing]:
        """Queue the messages this client's version gets and write what the socket
        takes; the messages now written in full.

        Raises:
            OSError: the connection is broken.
        """
        for message in messages:
            if message.for_version(self.version):
                self.queue.put(message)
        return self.flush(now_s)

    def flush(self, now_s: float) -> list[Outgoing]:
        """Write until the socket is full or nothing waits; the messages written in full.

        Raises:
            OSError: the connection is broken.
        """
        written: list[Outgoing] = []
        while True:
            if self._inflight is None:
                batch = self.queue.take()
                if not batch:
                    self.progress_s = None
                    return written
                version = self.version
                self._inflight = memoryview(b"".join(m.packed(version) for m in batch))
                self._inflight_messages = batch
            try:
                sent = self.sock.send(self._inflight)
            except (BlockingIOError, InterruptedError):
                sent = 0
            if sent or self.progress_s is None:  # it took bytes, or its stall begins
                self.progress_s = now_s
            self._inflight = self._inflight[sent:]
            if len(self._inflight):
                return written
            self._inflight = None
            written += self._inflight_messages
            self._inflight_messages = []

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()
