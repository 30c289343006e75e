"""The uwb-ingest service: a UDP socket -> BlinkAssembler -> TdoaFrame on the bus, plus Health.

``main(site_config)`` binds ``[ingest] udp_host:udp_port``, publishes every frame on
``roadtwin/<site>/uwb/<tag>/tdoa`` and a Health heartbeat (all counters) on
``roadtwin/<site>/health/uwb-ingest/<instance>`` every ``health_interval_s``; SIGINT/SIGTERM
stop it cleanly (open blinks flushed, final "stopping" heartbeat, socket and session closed).

The receive loop runs under :class:`~roadtwin.services.WorkerGuard` (an unexpected exception is
logged with its traceback, counted ``worker_crashes`` and the loop restarted; after too many the
service stops with EXIT_WORKER_FAILED); the heartbeat runs in the calling thread, so it keeps
telling the truth while the loop is down: "degraded" after a recent crash or while blinks are
refused for a bad time base, "failed" once the worker has failed.

Time base: every report's receive time is mapped to Unix time and checked against this host's
clock (:mod:`roadtwin.uwb_ingest.timebase`) before it touches any state.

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
from roadtwin.services import WorkerGuard, stop_on_signals
from roadtwin.uwb_ingest.assembly import (
    DATAGRAM_COUNTER_PREFIX,
    DEFAULT_BLINK_TIMEOUT_MS,
    DEFAULT_MAX_OPEN_BLINKS,
    DEFAULT_MAX_SKEW_NS,
    DEFAULT_TDOA_MARGIN_M,
    AssemblerConfig,
    BlinkAssembler,
)
from roadtwin.uwb_ingest.sequence import (
    DEFAULT_SEQ_REORDER_MS,
    DEFAULT_SEQ_RESTART_GAP,
    DEFAULT_SEQ_RESYNC_ANCHORS,
    DEFAULT_SEQ_RESYNC_REPORTS,
    DEFAULT_SEQ_RESYNC_WINDOW_MS,
    DEFAULT_SEQ_WINDOW,
)
from roadtwin.uwb_ingest.timebase import (
    DEFAULT_MAX_BEHIND_S,
    REJECTED_FUTURE,
    REJECTED_TIME_BASE,
    TimeBase,
)
from roadtwin.uwb_wire import MAX_DATAGRAM_BYTES, Reason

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
#: Default of ``[site] max_ahead_s`` when the site is given as a mapping without it (s).
DEFAULT_MAX_AHEAD_S = 5.0

#: Service-level counters, beside the assembler's.
SERVICE_COUNTERS = (
    "datagrams_received",
    "publish_errors",
    "socket_errors",
    "health_published",
    "worker_crashes",
)


@dataclass(frozen=True)
class IngestSettings:
    """Everything the service needs; ``settings_from_site`` builds it from the site file."""

    assembler: AssemblerConfig
    udp_host: str = "127.0.0.1"
    udp_port: int = DEFAULT_UDP_PORT
    health_interval_s: float = DEFAULT_HEALTH_INTERVAL_S
    instance: str = "main"
    rcvbuf_bytes: int = DEFAULT_RCVBUF_BYTES
    #: [site] max_ahead_s: a blink mapped further ahead of this host's clock is refused (s).
    max_ahead_s: float = DEFAULT_MAX_AHEAD_S
    #: [ingest] max_behind_s: a blink mapped further behind means a wrong time base (s).
    max_behind_s: float = DEFAULT_MAX_BEHIND_S

    def __post_init__(self) -> None:
        if not 0 <= self.udp_port <= 65_535:
            raise ConfigError(f"ingest.udp_port: {self.udp_port} is not a UDP port")
        if not self.health_interval_s > 0:
            raise ConfigError("ingest.health_interval_s must be > 0")
        if not (self.max_ahead_s > 0 and self.max_behind_s > 0):
            raise ConfigError("site.max_ahead_s and ingest.max_behind_s must be > 0")


Publish = Callable[[Message], None]


class IngestServer:
    """The receive loop. ``with IngestServer(settings, publish) as srv: srv.run(stop_event)``.

    clock: monotonic ns (blink timeouts); wall_clock: Unix ns (time-base check, Health.t_ns).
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
        self.time_base = TimeBase(
            settings.assembler.clock_epoch_unix_ns,
            settings.max_ahead_s,
            settings.max_behind_s,
            clock_ns=wall_clock,
        )
        self.assembler = BlinkAssembler(settings.assembler, self.time_base)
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
        self._guard: WorkerGuard | None = None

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
            out = {**self.assembler.counters, **self._service_counters}
        if self._guard is not None:
            out["worker_crashes"] = self._guard.crashes
        return out

    def _count(self, name: str) -> None:
        self._service_counters[name] += 1

    # ---------------------------------------------------------------- loop

    def run(self, stop: threading.Event) -> int:
        """Receive until ``stop`` is set; then flush open blinks and send a last heartbeat.

        The receive loop runs in a WorkerGuard thread; this thread sends the heartbeats. Returns
        the exit code: 0, or EXIT_WORKER_FAILED when the loop kept crashing.
        """
        self.bind()
        self._emit_health("starting")
        guard = WorkerGuard(f"{SERVICE_NAME}-receive", self._receive, stop)
        self._guard = guard
        guard.start()
        while not stop.wait(self.settings.health_interval_s):
            self._emit_health("ok")
        guard.join()
        with self._lock:
            frames = self.assembler.flush()
        self._publish_frames(frames)
        self._emit_health("failed" if guard.failed.is_set() else "stopping")
        return guard.exit_code()

    def _receive(self, stop: threading.Event) -> None:
        """The receive loop (the WorkerGuard's target): datagrams in, frames out, until stop."""
        buf = bytearray(MAX_DATAGRAM_BYTES + 1)  # one more byte: a bigger datagram shows oversize
        view = memoryview(buf)
        while not stop.is_set():
            now = self._clock()
            with self._lock:
                frames = self.assembler.poll(now)  # close what is due, so the wait below is > 0
                deadline = self.assembler.next_deadline_ns()
            self._publish_frames(frames)
            wait_ns = STOP_POLL_S * NS_PER_S if deadline is None else deadline - now
            n = self.receive_once(min(STOP_POLL_S, max(wait_ns, 0) / NS_PER_S), buf)
            if n < 0:
                continue
            now = self._clock()
            with self._lock:
                self._count("datagrams_received")
                frames = self.assembler.push_datagram(bytes(view[:n]), now)
            self._publish_frames(frames)

    def receive_once(self, timeout_s: float, buf: bytearray) -> int:
        """One datagram into ``buf`` within ``timeout_s`` (0: do not wait): its size, or -1.

        No datagram (a timeout, or EAGAIN / EWOULDBLOCK of the non-blocking socket) is no error;
        anything else (e.g. an ICMP-induced error) is counted ``socket_errors``, never fatal.
        """
        assert self._sock is not None
        self._sock.settimeout(timeout_s)
        try:
            return self._sock.recv_into(buf)
        except (TimeoutError, BlockingIOError):  # BlockingIOError: EAGAIN / EWOULDBLOCK
            return -1
        except OSError as exc:
            with self._lock:
                self._count("socket_errors")
                errors = self._service_counters["socket_errors"]
            if errors % REJECT_LOG_EVERY == 1:
                _log.warning("uwb-ingest: socket error (%d so far): %s", errors, exc)
            return -1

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
        """The heartbeat status. Since the last heartbeat: "degraded" when only garbage arrived,
        publishing failed, blinks were refused for a bad time base (``rejected_time_base``), or
        every blink was dated in the future; then the worker's own verdict ("failed" / "degraded"
        after a recent crash) overrides."""
        prev = self._last_health_counters

        def delta(name: str) -> int:
            return counters.get(name, 0) - prev.get(name, 0)

        rejected = sum(delta(DATAGRAM_COUNTER_PREFIX + r.value) for r in Reason)
        status = "ok"
        if (
            delta("publish_errors") > 0
            or (rejected > 0 and delta("datagrams_ok") == 0)
            or delta(REJECTED_TIME_BASE) > 0
            or (delta(REJECTED_FUTURE) > 0 and delta("frames_emitted") == 0)
        ):
            status = "degraded"
        return self._guard.status(status) if self._guard is not None else status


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
    [site] max_ahead_s, [ingest] udp_host, udp_port, blink_timeout_ms, clock_epoch_unix_ns,
    max_behind_s, tdoa_margin_m, max_open_blinks_per_tag, seq_window, seq_restart_gap,
    seq_resync_reports, seq_resync_anchors, seq_resync_window_ms, seq_reorder_ms, max_skew_ns,
    reference_anchor, health_interval_s, instance). Accepts roadtwin.config.SiteConfig or the
    same as dicts."""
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
        seq_resync_reports=int(_get(ing, "seq_resync_reports", DEFAULT_SEQ_RESYNC_REPORTS)),
        seq_resync_anchors=int(_get(ing, "seq_resync_anchors", DEFAULT_SEQ_RESYNC_ANCHORS)),
        seq_resync_window_ms=float(_get(ing, "seq_resync_window_ms", DEFAULT_SEQ_RESYNC_WINDOW_MS)),
        seq_reorder_ms=float(_get(ing, "seq_reorder_ms", DEFAULT_SEQ_REORDER_MS)),
        max_skew_ns=int(_get(ing, "max_skew_ns", DEFAULT_MAX_SKEW_NS)),
        reference_anchor=str(_get(ing, "reference_anchor", "") or ""),
    )
    return IngestSettings(
        assembler=asm,
        udp_host=str(_get(ing, "udp_host", "127.0.0.1")),
        udp_port=int(_get(ing, "udp_port", DEFAULT_UDP_PORT)),
        health_interval_s=float(_get(ing, "health_interval_s", DEFAULT_HEALTH_INTERVAL_S)),
        instance=str(_get(ing, "instance", "main")),
        max_ahead_s=float(_get(site, "max_ahead_s", DEFAULT_MAX_AHEAD_S)),
        max_behind_s=float(_get(ing, "max_behind_s", DEFAULT_MAX_BEHIND_S)),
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
    """Run uwb-ingest until SIGINT/SIGTERM (or ``stop``). Returns the exit code: 0, or
    EXIT_WORKER_FAILED when the receive loop kept crashing.

    publish: where messages go (default: a Bus opened from ``site_config.bus``);
    bound: called with the bound (host, port) once the socket is ready.
    """
    settings = settings_from_site(site_config)
    stop = stop if stop is not None else threading.Event()
    if settings.assembler.clock_epoch_unix_ns == 0:
        _log.warning(
            "uwb-ingest: [ingest] clock_epoch_unix_ns = 0 (not set): every blink maps to 1970 "
            "and will be refused (rejected_time_base). Set it to the Unix time in ns at which "
            "the anchor clock read 0 (deploy/MULTI-HOST.md, 'Time base')"
        )
    with stop_on_signals(stop, "uwb-ingest"):
        if publish is not None:
            return _serve(settings, publish, stop, bound)
        from roadtwin.bus import Bus  # imported here: the loop itself needs no zenoh

        bus_cfg = _get(site_config, "bus")
        with Bus(bus_cfg) as bus:
            return _serve(settings, BusPublisher(bus), stop, bound)


def _serve(
    settings: IngestSettings,
    publish: Publish,
    stop: threading.Event,
    bound: Callable[[tuple[str, int]], None] | None,
) -> int:
    with IngestServer(settings, publish) as server:
        addr = server.bind()
        _log.info(
            "uwb-ingest: listening on udp %s:%d; anchor clock zero at %d ns Unix "
            "([ingest] clock_epoch_unix_ns)",
            *addr,
            settings.assembler.clock_epoch_unix_ns,
        )
        if bound is not None:
            bound(addr)
        code = server.run(stop)
        _log.info("uwb-ingest: stopped (exit %d); counters %s", code, server.counters)
        return code


if __name__ == "__main__":  # python -m roadtwin.uwb_ingest.service [SITE.toml]
    import sys

    from roadtwin.config import load_site

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    sys.exit(main(load_site(sys.argv[1] if len(sys.argv) > 1 else None)))
