"""Fan-out of bus messages to the browsers' WebSockets, never blocking the bus callback.

:meth:`Hub.offer` runs on a zenoh callback thread: it encodes the message once, remembers it
as the latest of its key (a browser that connects gets those first), and appends it to each
client's bounded queue; a full queue drops its *oldest* frame and counts it (``ws.dropped``):
a slow browser loses old data, never the bus nor the other browsers. Waking a client's sender
is ``loop.call_soon_threadsafe``, which does not wait. Each client's sender coroutine sends
what is queued as one JSON array per wake-up.

A frame: ``{"kind": "pose", "key": "...", "rx_ns": <server receive time>, "msg": {...}}``,
with ``"extra": {...}`` from the kind's annotator (the guidance of a pose); the server's own
frames (:meth:`Hub.broadcast`, the alarm summary) are ``{"kind": "alarms", "rx_ns": ...,
"msg": {...}}``.
"""

from __future__ import annotations

import asyncio
import json
import threading
from collections import deque
from collections.abc import Callable
from typing import Any

from roadtwin import keys
from roadtwin.messages import Message
from roadtwin.services import Counters

#: Kinds pushed to browsers (TDOA frames stay on the bus: too many, nothing to draw).
PUSHED_KINDS = (keys.KIND_POSE, keys.KIND_PLC, keys.KIND_FIX, keys.KIND_CMD_RESULT,
                keys.KIND_HEALTH)  # fmt: skip


class Client:
    """One browser: a bounded queue of encoded frames and a wake-up event."""

    def __init__(self, loop: asyncio.AbstractEventLoop, size: int, counters: Counters) -> None:
        self.loop = loop
        self._queue: deque[str] = deque()
        self._size = size
        self._lock = threading.Lock()
        self._counters = counters
        self.event = asyncio.Event()
        self._wake_pending = False
        self.dropped = 0
        self.closed = False

    def push(self, frame: str) -> None:
        with self._lock:
            if len(self._queue) >= self._size:
                self._queue.popleft()
                self.dropped += 1
                self._counters.count("ws.dropped")
            self._queue.append(frame)
            if self._wake_pending:
                return
            self._wake_pending = True
        try:
            self.loop.call_soon_threadsafe(self._wake)
        except RuntimeError:  # the loop is closed: the server is stopping
            self.closed = True

    def _wake(self) -> None:
        with self._lock:
            self._wake_pending = False
        self.event.set()

    def take(self) -> list[str]:
        with self._lock:
            out = list(self._queue)
            self._queue.clear()
        return out


class Hub:
    def __init__(self, counters: Counters, clock_ns: Callable[[], int],
                 client_queue: int) -> None:  # fmt: skip
        self.counters = counters
        self._clock_ns = clock_ns
        self.client_queue = client_queue
        self._lock = threading.Lock()
        self._clients: set[Client] = set()
        self._latest: dict[str, str] = {}
        #: Observers of every message (the command gateway waits for CommandResults).
        self.observers: list[Callable[[str, Message], None]] = []
        #: Per kind: extra data for the frame of a message (the guidance of a pose).
        self.annotators: dict[str, Callable[[Message], dict[str, Any] | None]] = {}

    def offer(self, key: str, msg: Message) -> None:
        """A message from the bus (any thread; never blocks)."""
        self.counters.count("messages.received")
        for obs in self.observers:
            obs(key, msg)
        kind = keys.parse_key(key).kind
        if kind not in PUSHED_KINDS:
            return
        body: dict[str, Any] = {"kind": kind, "key": key, "rx_ns": self._clock_ns(),
                                "msg": msg.to_dict()}  # fmt: skip
        annotate = self.annotators.get(kind)
        if annotate is not None:
            extra = annotate(msg)
            if extra is not None:
                body["extra"] = extra
        frame = json.dumps(body, separators=(",", ":"))
        with self._lock:
            if kind != keys.KIND_CMD_RESULT:
                self._latest[key] = frame
            clients = list(self._clients)
        for c in clients:
            c.push(frame)

    def broadcast(self, kind: str, payload: dict[str, Any]) -> None:
        """A frame of the server's own (any thread): kept as the latest of its kind."""
        frame = json.dumps({"kind": kind, "key": kind, "rx_ns": self._clock_ns(), "msg": payload},
                           separators=(",", ":"))  # fmt: skip
        with self._lock:
            self._latest[kind] = frame
            clients = list(self._clients)
        for c in clients:
            c.push(frame)

    def attach(self, loop: asyncio.AbstractEventLoop) -> Client:
        client = Client(loop, self.client_queue, self.counters)
        with self._lock:
            self._clients.add(client)
            latest = list(self._latest.values())
        for frame in latest:
            client.push(frame)
        self.counters.count("ws.connects")
        return client

    def detach(self, client: Client) -> None:
        with self._lock:
            self._clients.discard(client)
        client.closed = True

    def shutdown(self) -> None:
        """Tell every client's sender to close its WebSocket (the server is stopping)."""
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            c.closed = True
            try:
                c.loop.call_soon_threadsafe(c.event.set)
            except RuntimeError:
                pass

    def clients(self) -> int:
        with self._lock:
            return len(self._clients)
