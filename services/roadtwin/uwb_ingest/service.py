"""The uwb-ingest service: a UDP socket -> BlinkAssembler -> TdoaFrame on the bus, plus Health.

``main(site_config)`` binds ``[ingest] udp_host:udp_port``, publishes every frame on
``roadtwin/<site>/uwb/<tag>/tdoa`` and a Health heartbeat (all counters) on
``roadtwin/<site>/health/uwb-ingest/<instance>`` every ``health_interval_s``; SIGINT/SIGTERM
stop it cleanly (open blinks flushed, final "stopping" heartbeat, socket and session closed).

Flood resistance: one socket read per datagram into a preallocated buffer one byte larger than
the largest legal datagram (so anything bigger is seen as oversize without copying it), cheap
checks before the CRC (wire.decode), no per-sender state, bounded assembler memory, and a large
kernel receive buffer so bursts queue instead of being dropped. Only a sender that forges valid
CRCs *and* known tag ids can disturb assembly; authenticating anchors needs a MAC (the header
flags are reserved for it).

The publisher is injectable (``publish``), so the loop is tested with a real socket and no bus.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from roadtwin.errors import ConfigError, RoadtwinError
from roadtwin.messages import Health, Message
from roadtwin.services import stop_on_signals
from roadtwin.uwb_ingest.assembly import (
    DATAGRAM_COUNTER_PREFIX,
    DEFAULT_BLINK_TIMEOUT_MS,
    DEFAULT_MAX_OPEN_BLINKS,
    DEFAULT_MAX_SKEW_NS,
    DEFAULT_SEQ_RESTART_GAP,
    DEFAULT_SEQ_WINDOW,
    DEFAULT_TDOA_MARGIN_M,
    AssemblerConfig,
    BlinkAssembler,
)
from roadtwin.uwb_ingest.wire import MAX_DATAGRAM_BYTES, Reason

_log = logging.getLogger(__name__)

SERVICE_NAME = "uwb-ingest"
#: Default UDP port of the anchors' reports (unassigned by IANA, above the registered range).
DEFAULT_UDP_PORT = 47_600
#: Heartbeat period: often enough for a dashboard, rare enough to cost nothing.
DEFAULT_HEALTH_INTERVAL_S = 5.0
#: Kernel receive buffer asked for: ~2 s of a 1000-anchor-report/s site at 1400 B, so a burst
#: or a flood queues rather than dropping valid reports (the kernel may cap it at rmem_max).
DEFAULT_RCVBUF_BYTES = 4 * 1024 * 1024
#: Longest the loop blocks in recv, so a stop request is seen within this time.
STOP_POLL_S = 0.1
#: Log a rejected datagram at most once per this many (the first always).
REJECT_LOG_EVERY = 1000
#: Nanoseconds per second.
NS_PER_S = 1_000_000_000

#: Service-level counters, beside the assembler's.
SERVICE_COUNTERS = ("datagrams_received", "publish_errors", "socket_errors", "health_published")


@dataclass(frozen=True)
class IngestSettings:
    """Everything the service needs; ``settings_from_site`` builds it from the site file."""

    assembler: AssemblerConfig
    udp_host: str = "127.0.0.1"
    udp_port: int = DEFAULT_UDP_PORT
    health_interval_s: float = DEFAULT_HEALTH_INTERVAL_S
    instance: str = "main"
    rcvbuf_bytes: int = DEFAULT_RCVBUF_BYTES

    def __post_init__(self) -> None:
        if not 0 <= self.udp_port <= 65_535:
            raise ConfigError(f"ingest.udp_port: {self.udp_port} is not a UDP port")
        if not self.health_interval_s > 0:
            raise ConfigError("ingest.health_interval_s must be > 0")


Publish = Callable[[Message], None]


class IngestServer:
    """The receive loop. ``with IngestServer(settings, publish) as srv: srv.run(stop_event)``.

    clock: monotonic ns (blink timeouts, heartbeat period); wall_clock: Unix ns (Health.t_ns).
    """

    def __init__(
        self,
        settings: IngestSettings,
        publish: Publish,
        *,
        clock: Callable[[], int] = time.monotonic_ns,
        wall_clock: Callable[[], int] = time.time_ns,
    ) -> None:
        self.settings = settings
        self.assembler = BlinkAssembler(settings.assembler)
        self._publish = publish
        self._clock = clock
        self._wall_clock = wall_clock
        self._sock: socket.socket | None = None
        self._started_ns = clock()
        self._service_counters = dict.fromkeys(SERVICE_COUNTERS, 0)
        for reason in Reason:
            self.assembler.counters.setdefault(DATAGRAM_COUNTER_PREFIX + reason.value, 0)
        self._lock = threading.Lock()  # counters are read from other threads (tests, health)
        self._last_health_counters: dict[str, int] = {}

    # ---------------------------------------------------------------- lifetime

    def bind(self) -> tuple[str, int]:
        """Open and bind the UDP socket; returns the bound (host, port) (port 0 picks one)."""
        if self._sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.settings.rcvbuf_bytes)
                sock.bind((self.settings.udp_host, self.settings.udp_port))
            except OSError as exc:
                sock.close()
                raise ConfigError(
                    f"ingest: cannot bind UDP {self.settings.udp_host}:{self.settings.udp_port}:"
                    f" {exc}"
                ) from None
            sock.settimeout(STOP_POLL_S)
            self._sock = sock
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> IngestServer:
        self.bind()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ---------------------------------------------------------------- counters

    @property
    def counters(self) -> dict[str, int]:
        """A snapshot of every counter (assembler rejects by reason + service counters)."""
        with self._lock:
            return {**self.assembler.counters, **self._service_counters}

    def _count(self, name: str) -> None:
        self._service_counters[name] += 1

    # ---------------------------------------------------------------- loop

    def run(self, stop: threading.Event) -> None:
        """Receive until ``stop`` is set; then flush open blinks and send a last heartbeat."""
        self.bind()
        assert self._sock is not None
        sock = self._sock
        buf = bytearray(MAX_DATAGRAM_BYTES + 1)  # one more byte: a bigger datagram shows oversize
        view = memoryview(buf)
        interval_ns = round(self.settings.health_interval_s * NS_PER_S)
        self._emit_health("starting")
        next_health = self._clock() + interval_ns
        while not stop.is_set():
            now = self._clock()
            deadline = self.assembler.next_deadline_ns()
            wake = min(next_health, deadline if deadline is not None else next_health)
            sock.settimeout(min(STOP_POLL_S, max(wake - now, 0) / NS_PER_S))
            try:
                n = sock.recv_into(buf)
            except TimeoutError:
                n = -1
            except OSError as exc:  # e.g. ICMP-induced errors; never fatal
                with self._lock:
                    self._count("socket_errors")
                _log.warning("uwb-ingest: socket error %s", exc)
                n = -1
            now = self._clock()
            with self._lock:
                if n >= 0:
                    self._count("datagrams_received")
                    frames = self.assembler.push_datagram(bytes(view[:n]), now)
                else:
                    frames = self.assembler.poll(now)
            self._publish_frames(frames)
            if now >= next_health:
                self._emit_health("ok")
                next_health = now + interval_ns
        with self._lock:
            frames = self.assembler.flush()
        self._publish_frames(frames)
        self._emit_health("stopping")

    def _publish_frames(self, frames: list[Any]) -> None:
        for frame in frames:
            self._safe_publish(frame)

    def _safe_publish(self, msg: Message) -> None:
        try:
            self._publish(msg)
        except RoadtwinError as exc:  # bus trouble must not stop ingest
            with self._lock:
                self._count("publish_errors")
                errors = self._service_counters["publish_errors"]
            if errors % REJECT_LOG_EVERY == 1:
                _log.warning("uwb-ingest: publish failed (%d so far): %s", errors, exc)

    def _emit_health(self, status: str) -> None:
        counters = self.counters
        if status == "ok":
            status = self._status(counters)
        self._last_health_counters = counters
        health = Health(
            site=self.settings.assembler.site,
            service=SERVICE_NAME,
            instance=self.settings.instance,
            t_ns=self._wall_clock(),
            status=status,  # type: ignore[arg-type]
            uptime_s=max(self._clock() - self._started_ns, 0) / NS_PER_S,
            counters=counters,
        )
        self._safe_publish(health)
        with self._lock:
            self._count("health_published")

    def _status(self, counters: dict[str, int]) -> str:
        """ "degraded" when, since the last heartbeat, only garbage arrived or publishing failed."""
        prev = self._last_health_counters

        def delta(name: str) -> int:
            return counters.get(name, 0) - prev.get(name, 0)

        rejected = sum(delta(DATAGRAM_COUNTER_PREFIX + r.value) for r in Reason)
        if delta("publish_errors") > 0 or (rejected > 0 and delta("datagrams_ok") == 0):
            return "degraded"
        return "ok"


# -------------------------------------------------------------------- site file and main


def _get(obj: Any, name: str, default: Any = None) -> Any:
    """Attribute or mapping key ``name`` of ``obj`` (the site config may be either)."""
    if obj is None:
        return default
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def settings_from_site(site_config: Any) -> IngestSettings:
    """IngestSettings from the loaded site file ([site] name, [[anchors]], [[machines]] tags,
    [ingest] udp_host, udp_port, blink_timeout_ms, clock_epoch_unix_ns, tdoa_margin_m,
    max_open_blinks_per_tag, seq_window, seq_restart_gap, max_skew_ns, reference_anchor,
    health_interval_s, instance). Accepts roadtwin.config.SiteConfig or the same as dicts."""
    site = _get(site_config, "site")
    name = _get(site, "name", site if isinstance(site, str) else None)
    if not isinstance(name, str):
        raise ConfigError("site.name missing")
    anchors = _get(site_config, "anchors") or ()
    ids = tuple(str(_get(a, "id")) for a in anchors)
    positions = tuple(
        tuple(float(v) for v in (_get(a, "position_m") or _get(a, "position"))) for a in anchors
    )
    tags: set[str] = set(_get(site_config, "tags") or ())
    for machine in _get(site_config, "machines") or ():
        mtags = _get(machine, "tags") or ()
        tags.update(mtags.keys() if isinstance(mtags, dict) else (_get(t, "id", t) for t in mtags))
    ing = _get(site_config, "ingest") or {}
    asm = AssemblerConfig(
        site=name,
        anchors=ids,
        anchor_positions_m=positions,  # type: ignore[arg-type]
        tags=frozenset(str(t) for t in tags),
        blink_timeout_ms=float(_get(ing, "blink_timeout_ms", DEFAULT_BLINK_TIMEOUT_MS)),
        clock_epoch_unix_ns=int(_get(ing, "clock_epoch_unix_ns", 0)),
        tdoa_margin_m=float(_get(ing, "tdoa_margin_m", DEFAULT_TDOA_MARGIN_M)),
        max_open_blinks_per_tag=int(_get(ing, "max_open_blinks_per_tag", DEFAULT_MAX_OPEN_BLINKS)),
        seq_window=int(_get(ing, "seq_window", DEFAULT_SEQ_WINDOW)),
        seq_restart_gap=int(_get(ing, "seq_restart_gap", DEFAULT_SEQ_RESTART_GAP)),
        max_skew_ns=int(_get(ing, "max_skew_ns", DEFAULT_MAX_SKEW_NS)),
        reference_anchor=str(_get(ing, "reference_anchor", "") or ""),
    )
    return IngestSettings(
        assembler=asm,
        udp_host=str(_get(ing, "udp_host", "127.0.0.1")),
        udp_port=int(_get(ing, "udp_port", DEFAULT_UDP_PORT)),
        health_interval_s=float(_get(ing, "health_interval_s", DEFAULT_HEALTH_INTERVAL_S)),
        instance=str(_get(ing, "instance", "main")),
    )


class BusPublisher:
    """Publish callable over a roadtwin Bus: one declared publisher per key, reused."""

    def __init__(self, bus: Any) -> None:
        self._bus = bus
        self._pubs: dict[str, Any] = {}

    def __call__(self, msg: Message) -> None:
        key = msg.key()
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self._bus.publisher(key, type(msg))
        pub.put(msg)


def main(
    site_config: Any,
    *,
    publish: Publish | None = None,
    stop: threading.Event | None = None,
    bound: Callable[[tuple[str, int]], None] | None = None,
) -> int:
    """Run uwb-ingest until SIGINT/SIGTERM (or ``stop``). Returns the exit code (0).

    publish: where messages go (default: a Bus opened from ``site_config.bus``);
    bound: called with the bound (host, port) once the socket is ready.
    """
    settings = settings_from_site(site_config)
    stop = stop if stop is not None else threading.Event()
    with stop_on_signals(stop, "uwb-ingest"):
        if publish is not None:
            _serve(settings, publish, stop, bound)
            return 0
        from roadtwin.bus import Bus  # imported here: the loop itself needs no zenoh

        bus_cfg = _get(site_config, "bus")
        with Bus(bus_cfg) as bus:
            _serve(settings, BusPublisher(bus), stop, bound)
    return 0


def _serve(
    settings: IngestSettings,
    publish: Publish,
    stop: threading.Event,
    bound: Callable[[tuple[str, int]], None] | None,
) -> None:
    with IngestServer(settings, publish) as server:
        addr = server.bind()
        _log.info("uwb-ingest: listening on udp %s:%d", *addr)
        if bound is not None:
            bound(addr)
        server.run(stop)
        _log.info("uwb-ingest: stopped; counters %s", server.counters)


if __name__ == "__main__":  # python -m roadtwin.uwb_ingest.service [SITE.toml]
    import sys

    from roadtwin.config import load_site

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    sys.exit(main(load_site(sys.argv[1] if len(sys.argv) > 1 else None)))
