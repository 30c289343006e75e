"""`roadtwin service foxglove`: the site's live data on the Foxglove WebSocket protocol.

``main(site_config)`` subscribes ``roadtwin/<site>/**`` and serves, through foxglove-sdk's
WebSocket server (``foxglove.start_server``, protocol ``foxglove.websocket.v1``), the channels
the archiver writes: ``/tf`` (foxglove.FrameTransform) and ``/scene`` (foxglove.SceneUpdate),
built by the same :class:`roadtwin.archive_format.foxglove.SceneBuilder` with the same official
schemas, and one channel per bus key (topic = the key, schema = the message's generated JSON
Schema, as in the archive). Every channel is JSON-encoded, so Foxglove and Lichtblick show the
same scene live that an archive shows after the fact.

The static scene (roadway, anchors) is sent when a client subscribes to /scene and every
STATIC_EVERY_S, so a client that joins late sees it. The protocol has no authentication
(docs/foxglove.md): ``[foxglove] host`` is loopback by default; ``tls_certificate`` +
``tls_private_key`` make it wss:// only. Nothing a client sends is acted on: the server
advertises no client publishing, parameters nor services.

Threading: the bus calls on zenoh threads put messages into a bounded inbox (overflow counted
``dropped``); the SDK calls the ServerListener methods on its own threads (they only count and
set a flag); one worker (:meth:`FoxgloveLive.loop`, under the ServiceLoop's WorkerGuard) builds
the views and logs them on the channels. On SIGINT/SIGTERM the loop stops, the server is
stopped and the channels closed.

Counters: ``received``, ``published`` (messages logged on channels, views included),
``dropped`` (inbox full), ``rejected_future`` (dated more than ``[site] max_ahead_s`` ahead),
``rejected`` (could not be encoded), ``channels``, ``subscriptions`` (open now) and
``subscribes`` (ever).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from roadtwin import keys
from roadtwin.archive_format import foxglove as views
from roadtwin.errors import RoadtwinError
from roadtwin.geometry.roadway import Roadway
from roadtwin.messages import Message
from roadtwin.schemas_gen import message_schema_bytes
from roadtwin.services import SYSTEM_CLOCK, AheadGuard, Clock, Inbox, ServiceError, ServiceLoop

if TYPE_CHECKING:  # pragma: no cover - typing only
    import foxglove as fg

    from roadtwin.config import SiteConfig

_log = logging.getLogger(__name__)

SERVICE = "foxglove"
#: Worker wake-up period when nothing arrives (s).
TICK_S = 0.25
#: The static scene (roadway, anchors) is sent again this often (s).
STATIC_EVERY_S = 10.0
#: Bus messages queued for the worker before new ones are dropped (counted ``dropped``).
QUEUE_SIZE = 10_000
#: Log one warning per this many messages refused as dated in the future (the first always).
FUTURE_LOG_EVERY = 1000


@dataclass(frozen=True)
class LiveSettings:
    """What the live service needs from the site file."""

    site: str
    host: str = "127.0.0.1"
    port: int = 8765
    frame: str = views.DEFAULT_FRAME
    anchors: Mapping[str, tuple[float, float, float]] = field(default_factory=dict)
    axis_start_m: tuple[float, ...] = ()
    axis_end_m: tuple[float, ...] = ()
    #: The site's roadway ([site.roadway]): drawn on /scene.
    roadway: Roadway | None = None
    tls_certificate: str = ""
    tls_private_key: str = ""
    backlog: int = 1024
    instance: str = "main"
    health_interval_s: float = 5.0
    max_ahead_s: float = 5.0

    @property
    def url(self) -> str:
        """ws://host:port (wss:// with TLS): what Foxglove's "Open connection" takes."""
        return url_of(self.host, self.port, bool(self.tls_certificate))


def url_of(host: str, port: int, tls: bool = False) -> str:
    """The WebSocket URL of a server bound to host:port (an IPv6 host in brackets)."""
    shown = f"[{host}]" if ":" in host else host
    return f"{'wss' if tls else 'ws'}://{shown}:{port}"


def settings_from_site(site_config: SiteConfig) -> LiveSettings:
    """LiveSettings of a :class:`roadtwin.config.SiteConfig` ([foxglove], [site], anchors)."""
    fox = site_config.foxglove
    return LiveSettings(
        site=site_config.site.name,
        host=fox.host,
        port=fox.port,
        frame=site_config.site.frame,
        anchors={a.id: tuple(a.position_m) for a in site_config.anchors},
        axis_start_m=tuple(site_config.site.axis_start_m),
        axis_end_m=tuple(site_config.site.axis_end_m),
        roadway=site_config.roadway,
        tls_certificate=fox.tls_certificate,
        tls_private_key=fox.tls_private_key,
        backlog=fox.backlog,
        instance=fox.instance,
        health_interval_s=fox.health_interval_s,
        max_ahead_s=float(site_config.site.max_ahead_s),
    )


class FoxgloveLive:
    """Bus messages in (any thread), Foxglove channels out (the worker thread).

    Owns a private ``foxglove.Context``: its channels reach only this server (not an MCAP
    writer or another server of the process).
    """

    def __init__(
        self,
        settings: LiveSettings,
        *,
        clock_ns: Callable[[], int] = time.time_ns,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        import foxglove as fg  # here: the rest of roadtwin needs no foxglove-sdk

        self._fg = fg
        self.settings = settings
        self._clock_ns = clock_ns
        self._monotonic = monotonic
        self.counters: dict[str, int] = {
            "received": 0, "published": 0, "dropped": 0, "rejected_future": 0, "rejected": 0,
            "channels": 0, "subscriptions": 0, "subscribes": 0,
        }  # fmt: skip
        self._lock = threading.Lock()  # counters written by the SDK's threads
        self.inbox: Inbox[Message] = Inbox(QUEUE_SIZE, on_drop=self._dropped)
        self.ahead = AheadGuard(settings.max_ahead_s, clock_ns)
        self.scene = views.SceneBuilder(settings.anchors, frame=settings.frame,
                                        axis_start_m=settings.axis_start_m,
                                        axis_end_m=settings.axis_end_m,
                                        roadway_model=settings.roadway)  # fmt: skip
        self.context = fg.Context()
        self._channels: dict[str, fg.Channel] = {}
        self._static_due = threading.Event()
        self._static_at = 0.0
        self.server: Any = None

    # ---------------------------------------------------------------- server

    def start(self) -> None:
        """Start the WebSocket server (ServiceError if it cannot listen or read its TLS files)."""
        s = self.settings
        tls: dict[str, bytes] = {}
        if s.tls_certificate:
            try:
                tls = {"tls_cert": Path(s.tls_certificate).read_bytes(),
                       "tls_key": Path(s.tls_private_key).read_bytes()}  # fmt: skip
            except OSError as exc:
                raise ServiceError(f"{SERVICE}: cannot read [foxglove] TLS files: {exc}") from None
        # The /tf and /scene channels exist from the start, so a client sees them advertised.
        for topic in views.TOPIC_SCHEMAS:
            self._channel_for(topic)
        try:
            self.server = self._fg.start_server(
                name=f"roadtwin {s.site}", host=s.host, port=s.port, context=self.context,
                server_listener=self, message_backlog_size=s.backlog, **tls,
            )  # fmt: skip
        except Exception as exc:  # the SDK raises its own error types (bind failure, bad TLS)
            raise ServiceError(f"{SERVICE}: cannot serve on {s.host}:{s.port}: {exc}") from None
        _log.info("foxglove: serving %s on %s (no authentication: docs/foxglove.md)", s.site,
                  url_of(s.host, self.server.port, bool(tls)))  # fmt: skip

    @property
    def port(self) -> int:
        """The port listened on (after start)."""
        return int(self.server.port) if self.server is not None else self.settings.port

    def close(self) -> None:
        """Stop the server and close the channels (idempotent)."""
        server, self.server = self.server, None
        if server is None:
            return
        server.stop()
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()
        _log.info("foxglove: stopped; counters %s", self.health_counters())

    # ServerListener (called on the SDK's threads)

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self.counters["subscriptions"] += 1
            self.counters["subscribes"] += 1
        if channel.topic == views.SCENE_TOPIC:
            self._static_due.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self.counters["subscriptions"] = max(0, self.counters["subscriptions"] - 1)

    # ---------------------------------------------------------------- data

    def _dropped(self) -> None:
        with self._lock:
            self.counters["dropped"] += 1

    def on_message(self, msg: Message) -> None:
        """Bus callback (any thread): queue (never blocks; full: counted ``dropped``)."""
        self.inbox.put(msg)

    def _channel_for(self, topic: str, msg: Message | None = None) -> fg.Channel:
        ch = self._channels.get(topic)
        if ch is None:
            fg = self._fg
            if msg is None:
                name = views.TOPIC_SCHEMAS[topic]
                data = views.official_schema_bytes(name)
            else:
                name, data = msg.SCHEMA_NAME, message_schema_bytes(type(msg))
            schema = fg.Schema(name=name, encoding="jsonschema", data=data)
            ch = fg.Channel(topic, schema=schema, message_encoding="json", context=self.context)
            self._channels[topic] = ch
            with self._lock:
                self.counters["channels"] = len(self._channels)
        return ch

    def _log_on(self, topic: str, payload: bytes, t_ns: int, msg: Message | None = None) -> None:
        self._channel_for(topic, msg).log(payload, log_time=int(t_ns))
        self.counters["published"] += 1

    def handle(self, msg: Message) -> None:
        """One bus message: its own channel, then its /tf and /scene views."""
        c = self.counters
        c["received"] += 1
        t_ns = int(msg.t_ns)
        if self.ahead.refuses(t_ns):
            c["rejected_future"] += 1
            if c["rejected_future"] % FUTURE_LOG_EVERY == 1:
                _log.warning("foxglove: refused %s dated %.1f s ahead of this host's clock",
                             msg.key(), (t_ns - self._clock_ns()) / 1e9)  # fmt: skip
            return
        try:
            self._log_on(msg.key(), msg.to_json(), t_ns, msg)
            for topic, obj in self.scene.views(msg):
                self._log_on(topic, views.encode(obj), t_ns)
        except (RoadtwinError, ValueError) as exc:  # NaN in a view, a key it cannot form
            c["rejected"] += 1
            _log.warning("foxglove: cannot serve %s: %s", type(msg).__name__, exc)

    def send_static(self) -> None:
        """The roadway and anchors on /scene, stamped now."""
        now = self._clock_ns()
        for topic, obj in self.scene.static(now):
            self._log_on(topic, views.encode(obj), now)
        self._static_at = self._monotonic()

    def loop(self, stop: threading.Event) -> None:
        """The worker: serve what comes; the static scene when due."""
        while not stop.is_set():
            for msg in self.inbox.take(TICK_S):
                self.handle(msg)
            if self._static_due.is_set() or self._monotonic() - self._static_at >= STATIC_EVERY_S:
                self._static_due.clear()
                self.send_static()

    def health_counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counters)


def main(site: SiteConfig, *, stop: threading.Event | None = None,
         ready: Callable[[FoxgloveLive], object] | None = None,
         clock: Clock | None = None) -> int:  # fmt: skip
    """Serve the site on the Foxglove WebSocket protocol until SIGINT/SIGTERM (or ``stop``);
    returns the exit code (0, or EXIT_WORKER_FAILED when its worker kept crashing).
    ``ready(live)`` once it listens and is subscribed (tests read ``live.port``)."""
    settings = settings_from_site(site)
    clock = clock if clock is not None else SYSTEM_CLOCK
    live = FoxgloveLive(settings, clock_ns=clock.time_ns, monotonic=clock.monotonic)
    loop = ServiceLoop(SERVICE, settings.site, settings.instance,
                       counters=live.health_counters, clock=clock, stop=stop,
                       health_interval_s=settings.health_interval_s, metrics=site.metrics)  # fmt: skip
    with loop.connect(site.bus):
        live.start()
        try:
            loop.subscribe(keys.site_wildcard(settings.site), live.inbox)
            return loop.run(
                live.loop, finish=live.close, ready=None if ready is None else lambda: ready(live)
            )
        finally:
            live.close()
