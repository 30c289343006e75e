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

Reads are batched: the loop waits for the socket, then takes up to ``[ingest] batch_datagrams``
datagrams without blocking and assembles them under one lock; each carries its ARRIVAL time,
the kernel's receive timestamp (SO_TIMESTAMPNS), which the MAC window is judged against, so an
ingest that falls behind does not refuse authentic datagrams as stale.

Several processes (``[ingest] processes`` > 1, :mod:`roadtwin.uwb_ingest.shard`): each binds
the one UDP port with SO_REUSEPORT (the kernel spreads the anchors over them by source
address) and owns the blink assembly of one shard of the tags (roadtwin.locator.shard): a
datagram of another shard's tag is handed to its owner over a local datagram socket, with its
arrival time, untouched (the owner checks its MAC).

Overload: datagrams that waited in the kernel's queue longer than ``[ingest] max_lag_ms``
(arrival to read) are shed (``shed_stale``), so the fresh ones are assembled; Health says
"degraded" with reason "overloaded", counts ``overloaded`` and gives the lag (``lag_ms``, the
largest of the heartbeat's window).

Flood resistance: a read buffer one byte larger than the largest legal datagram (so anything
bigger is seen as oversize), cheap checks before the CRC (wire.decode), no per-sender state,
bounded assembler memory, and a large kernel receive buffer so bursts queue instead of being
dropped. Only a sender that forges valid
CRCs *and* known tag ids can disturb assembly; authenticating anchors needs a MAC (the header
flags are reserved for it).

It runs in a :class:`~roadtwin.services.ServiceLoop`. The publisher is injectable
(``publish``), so the loop is tested with a real socket and no bus.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from roadtwin import keys
from roadtwin.bus.anchor_keys import load_anchor_keys
from roadtwin.constants import DEFAULT_HEALTH_INTERVAL_S, DEFAULT_MAX_AHEAD_S, NS_PER_S
from roadtwin.errors import ConfigError, RoadtwinError
from roadtwin.messages import Message
from roadtwin.services import SYSTEM_CLOCK, Clock, ServiceLoop
from roadtwin.uwb_ingest.assembly import DATAGRAM_COUNTER_PREFIX, AssemblerConfig, BlinkAssembler
from roadtwin.uwb_ingest.auth import DatagramAuth
from roadtwin.uwb_ingest.timebase import (
    DEFAULT_MAX_BEHIND_S,
    REJECTED_FUTURE,
    REJECTED_TIME_BASE,
    TimeBase,
)
from roadtwin.uwb_wire import MAX_DATAGRAM_BYTES, Reason

if TYPE_CHECKING:  # pragma: no cover - typing only
    from roadtwin.config import SiteConfig

_log = logging.getLogger(__name__)

SERVICE_NAME = "uwb-ingest"
#: Default UDP port of the anchors' reports (unassigned by IANA, above the registered range).
DEFAULT_UDP_PORT = 47_600
#: Kernel receive buffer asked for: ~2 s of a 1000-anchor-report/s site at 1400 B, so a burst
#: or a flood queues rather than dropping valid reports (the kernel may cap it at rmem_max).
DEFAULT_RCVBUF_BYTES = 4 * 1024 * 1024
#: Longest the loop blocks in recv, so a stop request is seen within this time.
STOP_POLL_S = 0.1
#: Log a rejected datagram at most once per this many (the first always).
REJECT_LOG_EVERY = 1000

#: Service-level counters, beside the assembler's.
SERVICE_COUNTERS = (
    "datagrams_received",
    "publish_errors",
    "socket_errors",
    "health_published",
    "worker_crashes",
    "datagrams_forwarded",
    "datagrams_from_peers",
    "forward_errors",
    "forward_refused",
    "shed_stale",
    "overloaded",
    "lag_ms",
)
#: Linux SO_TIMESTAMPNS / SCM_TIMESTAMPNS (not in Python's socket module): the kernel's
#: receive time of each datagram as a struct timespec in the ancillary data.
SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@qq")
_ARRIVAL = struct.Struct("<q")
_UCRED = struct.Struct("@iII")  # pid, uid, gid (SCM_CREDENTIALS)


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
    #: [ingest] anchor_keys_file / require_mac / mac_window_s (uwb_ingest.auth).
    anchor_keys_file: str = ""
    require_mac: bool = False
    mac_window_s: float = 5.0
    #: [ingest] batch_datagrams / max_lag_ms (module docstring).
    batch_datagrams: int = 256
    max_lag_ms: float = 0.0  # the site file's default is IngestConfig.max_lag_ms
    #: Sharding over processes: this process's index of ``processes`` and the shard of each
    #: tag (roadtwin.uwb_ingest.shard); processes 1: one process for every tag.
    processes: int = 1
    process_index: int = 0
    tag_shard: dict[str, int] | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.udp_port <= 65_535:
            raise ConfigError(f"ingest.udp_port: {self.udp_port} is not a UDP port")
        if not self.health_interval_s > 0:
            raise ConfigError("ingest.health_interval_s must be > 0")
        if not (self.max_ahead_s > 0 and self.max_behind_s > 0):
            raise ConfigError("site.max_ahead_s and ingest.max_behind_s must be > 0")
        if self.require_mac and not self.anchor_keys_file:
            raise ConfigError("ingest.require_mac needs ingest.anchor_keys_file")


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
        if settings.anchor_keys_file or settings.require_mac:
            secrets = load_anchor_keys(settings.anchor_keys_file)
            unknown = set(secrets) - set(settings.assembler.anchors)
            if unknown:
                raise ConfigError(
                    f"ingest.anchor_keys_file: keys of unknown anchors {sorted(unknown)}"
                )
            self.assembler.auth = DatagramAuth(
                secrets, require=settings.require_mac, window_s=settings.mac_window_s,
                clock_ns=wall_clock,
            ).check  # fmt: skip
        self._publish = publish
        self._clock = clock
        self._wall_clock = wall_clock
        self._sock: socket.socket | None = None
        self._peer_sock: socket.socket | None = None
        self._uid = os.getuid()
        self._max_lag_ns = int(settings.max_lag_ms * 1e6)
        self._lag_ns = 0  # largest lag since the last heartbeat (the Health's lag_ms)
        self._service_counters = dict.fromkeys(SERVICE_COUNTERS, 0)
        for reason in Reason:
            self.assembler.counters.setdefault(DATAGRAM_COUNTER_PREFIX + reason.value, 0)
        self._lock = threading.Lock()  # counters are read from other threads (tests, health)
        self._loop: ServiceLoop | None = None

    # ---------------------------------------------------------------- lifetime

    def bind(self) -> tuple[str, int]:
        """Open and bind the UDP socket; returns the bound (host, port) (port 0 picks one)."""
        if self._sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.settings.rcvbuf_bytes)
                if self.settings.processes > 1:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
                try:
                    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                except OSError:  # not Linux: the read time stands in for the arrival
                    pass
                sock.bind((self.settings.udp_host, self.settings.udp_port))
            except OSError as exc:
                sock.close()
                raise ConfigError(
                    f"ingest: cannot bind UDP {self.settings.udp_host}:{self.settings.udp_port}:"
                    f" {exc}"
                ) from None
            sock.settimeout(STOP_POLL_S)
            self._sock = sock
            if self.settings.processes > 1 and self._peer_sock is None:
                from roadtwin.uwb_ingest.shard import peer_socket

                self._peer_sock = peer_socket(self.settings)
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._peer_sock is not None:
            self._peer_sock.close()
            self._peer_sock = None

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
            out["lag_ms"] = self._lag_ns // 1_000_000
        if self._loop is not None:
            out["health_published"] = self._loop.beat.sent
            if self._loop.guard is not None:
                out["worker_crashes"] = self._loop.guard.crashes
        return out

    def _count(self, name: str) -> None:
        self._service_counters[name] += 1

    # ---------------------------------------------------------------- loop

    def run(self, stop: threading.Event, loop: ServiceLoop | None = None) -> int:
        """Receive until ``stop`` is set; then flush open blinks and send a last heartbeat.

        The receive loop is the ServiceLoop's worker; the loop's thread sends the heartbeats.
        Without ``loop`` (tests) one is made that publishes through this server's ``publish``.
        Returns the exit code: 0, or EXIT_WORKER_FAILED when the loop kept crashing.
        """
        if loop is None:
            s = self.settings
            clock = Clock(self._wall_clock, lambda: self._clock() / NS_PER_S)
            own = ServiceLoop(SERVICE_NAME, s.assembler.site, s.instance,
                              counters=lambda: self.counters, clock=clock, stop=stop,
                              health_interval_s=s.health_interval_s,
                              publish=self._safe_publish)  # fmt: skip
            with own.connect():
                return self.run(stop, own)
        self.bind()
        self._loop = loop
        return loop.run(self._receive, status=self._status, finish=self._flush)

    def _flush(self) -> None:
        with self._lock:
            frames = self.assembler.flush()
        self._publish_frames(frames)

    def _receive(self, stop: threading.Event) -> None:
        """The receive loop (the WorkerGuard's target): batches of datagrams in, frames out,
        until stop."""
        assert self._sock is not None
        self._sock.setblocking(False)
        if self._peer_sock is not None:
            self._peer_sock.setblocking(False)
        while not stop.is_set():
            now = self._clock()
            with self._lock:
                frames = self.assembler.poll(now)  # close what is due, so the wait below is > 0
                deadline = self.assembler.next_deadline_ns()
            self._publish_frames(frames, now)
            wait_ns = STOP_POLL_S * NS_PER_S if deadline is None else deadline - now
            got = self.receive_batch(min(STOP_POLL_S, max(wait_ns, 0) / NS_PER_S))
            if not got:
                continue
            now = self._clock()
            frames = []
            with self._lock:
                for data, arrival_ns in got:
                    frames += self.assembler.push_datagram(data, now, arrival_ns)
            self._publish_frames(frames, now)

    def receive_batch(self, timeout_s: float) -> list[tuple[bytes, int]]:
        """Wait up to ``timeout_s`` for the socket(s), then take what is queued, at most
        ``batch_datagrams`` per socket: [(datagram, arrival Unix ns)], this shard's only (the
        others' are handed to their owners)."""
        socks = [self._sock] if self._peer_sock is None else [self._sock, self._peer_sock]
        try:
            ready, _, _ = select.select(socks, [], [], timeout_s)
        except (OSError, ValueError):  # closed under us at the stop
            return []
        out: list[tuple[bytes, int]] = []
        for sock in ready:
            if sock is self._sock:
                self._read_udp(out)
            else:
                self._read_peers(out)
        if not out:
            return out
        # overload: what waited in the kernel queue longer than max_lag_ms is shed, so the
        # fresh datagrams are assembled (their blinks would be too old to matter anyway)
        wall = self._wall_clock()
        worst = wall - min(a for _d, a in out)
        with self._lock:
            self._lag_ns = max(self._lag_ns, worst)
        if self._max_lag_ns and worst > self._max_lag_ns:
            fresh = [(d, a) for d, a in out if wall - a <= self._max_lag_ns]
            with self._lock:
                self._service_counters["shed_stale"] += len(out) - len(fresh)
            out = fresh
        return out

    def _read_udp(self, out: list[tuple[bytes, int]]) -> None:
        assert self._sock is not None
        sock = self._sock
        route = self._route if self.settings.processes > 1 else None
        anc = socket.CMSG_SPACE(_TIMESPEC.size)
        received = 0
        for _ in range(self.settings.batch_datagrams):
            try:
                data, ancdata, _flags, _addr = sock.recvmsg(MAX_DATAGRAM_BYTES + 1, anc)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self._socket_error(exc)
                break
            arrival = 0
            for level, kind, value in ancdata:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = _TIMESPEC.unpack_from(value)
                    arrival = sec * NS_PER_S + nsec
            if not arrival:
                arrival = self._wall_clock()
            received += 1
            if route is not None and route(data, arrival):
                continue
            out.append((data, arrival))
        if received:
            with self._lock:
                self._service_counters["datagrams_received"] += received

    def _route(self, data: bytes, arrival_ns: int) -> bool:
        """Hand a datagram of another shard's tag to its owner; True when it went there."""
        from roadtwin.uwb_ingest.shard import first_tag, peer_address

        tag = first_tag(data)
        owner = (
            None
            if tag is None or self.settings.tag_shard is None
            else self.settings.tag_shard.get(tag)
        )
        if owner is None or owner == self.settings.process_index:
            return False
        assert self._peer_sock is not None
        try:
            self._peer_sock.sendto(_ARRIVAL.pack(arrival_ns) + data,
                                   peer_address(self.settings, owner))  # fmt: skip
        except OSError:  # the owner is down (or its queue full): counted, the datagram is lost
            with self._lock:
                self._count("forward_errors")
        else:
            with self._lock:
                self._count("datagrams_forwarded")
        return True

    def _read_peers(self, out: list[tuple[bytes, int]]) -> None:
        assert self._peer_sock is not None
        anc = socket.CMSG_SPACE(_UCRED.size)
        for _ in range(self.settings.batch_datagrams):
            try:
                data, ancdata, _flags, _addr = self._peer_sock.recvmsg(
                    _ARRIVAL.size + MAX_DATAGRAM_BYTES + 1, anc
                )
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self._socket_error(exc)
                break
            uid = None
            for level, kind, value in ancdata:
                if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                    uid = _UCRED.unpack_from(value)[1]
            if uid != self._uid or len(data) <= _ARRIVAL.size:
                with self._lock:  # only another ingest process of this user may hand datagrams
                    self._count("forward_refused")
                continue
            with self._lock:
                self._count("datagrams_from_peers")
            out.append((data[_ARRIVAL.size :], _ARRIVAL.unpack_from(data)[0]))

    def _socket_error(self, exc: OSError) -> None:
        with self._lock:
            self._count("socket_errors")
            errors = self._service_counters["socket_errors"]
        if errors % REJECT_LOG_EVERY == 1:
            _log.warning("uwb-ingest: socket error (%d so far): %s", errors, exc)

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

    def _publish_frames(self, frames: list[Any], now_ns: int | None = None) -> None:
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

    def _status(self, counters: dict[str, int], prev: dict[str, int]) -> str:
        """The heartbeat status. Since the last heartbeat: "degraded" when only garbage arrived,
        publishing failed, blinks were refused for a bad time base (``rejected_time_base``), or
        every blink was dated in the future; else "ok" (the worker's own verdict, "failed" /
        "degraded" after a recent crash, overrides it in the loop)."""

        def delta(name: str) -> int:
            return counters.get(name, 0) - prev.get(name, 0)

        rejected = sum(delta(DATAGRAM_COUNTER_PREFIX + r.value) for r in Reason)
        with self._lock:
            self._lag_ns = 0  # lag_ms is the largest lag of each heartbeat's window
        if self._loop is not None:
            self._loop.beat.reason = ""
        if delta("shed_stale") > 0:
            with self._lock:
                self._count("overloaded")
            if self._loop is not None:
                self._loop.beat.reason = "overloaded"
            return "degraded"  # Health counts it (overloaded, shed_stale) and the lag (lag_ms)
        if (
            delta("publish_errors") > 0
            or (rejected > 0 and delta("datagrams_ok") == 0)
            or delta(REJECTED_TIME_BASE) > 0
            or (delta(REJECTED_FUTURE) > 0 and delta("frames_emitted") == 0)
        ):
            return "degraded"
        return "ok"


# -------------------------------------------------------------------- site file and main


def settings_from_site(site: SiteConfig) -> IngestSettings:
    """IngestSettings from the loaded site file: [site] name and max_ahead_s, [[anchors]], the
    tags of [[machines]], and [ingest] (:class:`roadtwin.config.IngestConfig`)."""
    ing = site.ingest
    asm = AssemblerConfig(
        site=site.name,
        anchors=site.anchor_ids,
        anchor_positions_m=tuple(tuple(float(v) for v in a.position_m) for a in site.anchors),  # type: ignore[misc]
        tags=frozenset(site.tags),
        blink_timeout_ms=float(ing.blink_timeout_ms),
        clock_epoch_unix_ns=int(ing.clock_epoch_unix_ns),
        tdoa_margin_m=float(ing.tdoa_margin_m),
        max_open_blinks_per_tag=int(ing.max_open_blinks_per_tag),
        seq_window=int(ing.seq_window),
        seq_restart_gap=int(ing.seq_restart_gap),
        seq_resync_reports=int(ing.seq_resync_reports),
        seq_resync_anchors=int(ing.seq_resync_anchors),
        seq_resync_window_ms=float(ing.seq_resync_window_ms),
        seq_reorder_ms=float(ing.seq_reorder_ms),
        max_skew_ns=int(ing.max_skew_ns),
        reference_anchor=ing.reference_anchor,
        hearing_memory=int(ing.hearing_memory),
    )
    return IngestSettings(
        assembler=asm,
        udp_host=ing.udp_host,
        udp_port=int(ing.udp_port),
        health_interval_s=float(ing.health_interval_s),
        instance=ing.instance,
        max_ahead_s=float(site.site.max_ahead_s),
        max_behind_s=float(ing.max_behind_s),
        anchor_keys_file=ing.anchor_keys_file,
        require_mac=bool(ing.require_mac),
        mac_window_s=float(ing.mac_window_s),
        batch_datagrams=int(ing.batch_datagrams),
        max_lag_ms=float(ing.max_lag_ms),
        **_shard_settings(site),
    )


def _shard_settings(site: SiteConfig) -> dict[str, Any]:
    """processes / process_index / tag_shard of this ingest process (uwb_ingest.shard)."""
    from roadtwin.sharding import ingest_processes, tag_shards

    n = ingest_processes(site)
    if n <= 1:
        return {}
    return {"processes": n, "process_index": max(int(site.ingest.process_index), 0),
            "tag_shard": tag_shards(site, n)}  # fmt: skip


def main(
    site: SiteConfig,
    *,
    publish: Publish | None = None,
    stop: threading.Event | None = None,
    bound: Callable[[tuple[str, int]], None] | None = None,
    clock: Clock | None = None,
) -> int:
    """Run uwb-ingest until SIGINT/SIGTERM (or ``stop``). Returns the exit code: 0, or
    EXIT_WORKER_FAILED when the receive loop kept crashing.

    publish: where messages go (default: a Bus opened from ``site.bus``); bound: called with
    the bound (host, port) once the socket is ready. A ``get`` on ``roadtwin/<site>/uwb/*/tdoa``
    answers the latest frame of each tag.
    """
    settings = settings_from_site(site)
    if settings.assembler.clock_epoch_unix_ns == 0:
        _log.warning(
            "uwb-ingest: [ingest] clock_epoch_unix_ns = 0 (not set): every blink maps to 1970 "
            "and will be refused (rejected_time_base). Set it to the Unix time in ns at which "
            "the anchor clock read 0 (deploy/MULTI-HOST.md, 'Time base')"
        )
    clock = clock if clock is not None else SYSTEM_CLOCK
    loop = ServiceLoop(SERVICE_NAME, site.name, settings.instance, publish=publish,
                       counters=lambda: server.counters, clock=clock, stop=stop,
                       health_interval_s=settings.health_interval_s, metrics=site.metrics)  # fmt: skip
    server = IngestServer(settings, loop.publish, wall_clock=clock.time_ns,
                          clock=lambda: int(clock.monotonic() * NS_PER_S))  # fmt: skip
    with loop.connect(None if publish is not None else site.bus), server:
        addr = server.bind()
        loop.serve_latest(keys.kind_wildcard(site.name, keys.KIND_TDOA))
        _log.info(
            "uwb-ingest: listening on udp %s:%d; anchor clock zero at %d ns Unix "
            "([ingest] clock_epoch_unix_ns)",
            *addr,
            settings.assembler.clock_epoch_unix_ns,
        )
        if bound is not None:
            bound(addr)
        code = server.run(loop.stop, loop)
        _log.info("uwb-ingest: stopped (exit %d); counters %s", code, server.counters)
        return code


if __name__ == "__main__":  # python -m roadtwin.uwb_ingest.service [SITE.toml]
    import sys

    from roadtwin.services import run_service

    sys.exit(run_service(SERVICE_NAME, sys.argv[1] if len(sys.argv) > 1 else None))
