"""`roadtwin up`, the supervisor: the processes (:class:`Stack`: start, readiness, the ordered
stop), the staged start (:class:`Starter`), restarts (:class:`RestartPolicy`), the watch on
every Health (:class:`Supervisor`) and :func:`run_up`. See :mod:`roadtwin.up`."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any, TextIO
from urllib.parse import urlsplit

from roadtwin import keys
from roadtwin.config import load_site
from roadtwin.errors import ConfigError, RoadtwinError
from roadtwin.messages import Health, MachinePose, Message, PlcSample, TagFix
from roadtwin.plc.local import uses_sim
from roadtwin.up.site import (
    DASHBOARD,
    FOXGLOVE,
    INSTANCE_SEP,
    PLC_COLLECTOR,
    SIM_ANCHORS,
    SIM_PLC,
    endpoint_of,
    instance_site_file,
    resolve_site,
    site_services,
)

#: Health.service name of each service that publishes Health (the router does not).
HEALTH_NAME = {
    "twin-store": "twin-store",
    "archiver": "archiver",
    "foxglove": "foxglove",
    "dashboard": "dashboard",
    "pose-fusion": "pose-fusion",
    "plc-collector": "plc-collector",
    "locator": "locator",
    "uwb-ingest": "uwb-ingest",
}
#: Longest wait for the router to accept connections (s): a zenoh router opens in < 1 s; the
#: bound is a hang guard, generous so that a busy host starts slowly rather than not at all.
ROUTER_READY_S = 60.0
#: Longest wait for a service's first Health (s); after it, a live process is taken as ready.
SERVICE_READY_S = 8.0
#: Longest wait for plc-sim to listen (s): asyncua imports and builds the address space in
#: ~2 s; a hang guard, generous for a busy host (15 s was exceeded at a load average of 20).
SIM_PLC_READY_S = 60.0
#: Start the services without waiting for each one's first Health (issue 22: the bus recovers
#: what a late subscriber missed; see Stack.wait_ready).
RECOVERING_START = True
#: What `up` starts only once the pose path has delivered its first pose (or PRIORITY_START_S
#: after it started): the simulated PLC and its collector (asyncua's import alone is 1.5 s of
#: CPU in each) and the viewers. Started with the rest, their start-up shared the 2 cores of
#: this host with the pose path's and put the first pose seconds later (issue 22).
DEFERRED = (SIM_PLC, FOXGLOVE, DASHBOARD, PLC_COLLECTOR)
#: Longest the DEFERRED services wait for the first pose (s): a site whose pose path is slow
#: or broken still gets its PLC and viewers.
PRIORITY_START_S = 10.0
#: Everything must be gone this long after the stop starts (s).
STOP_BUDGET_S = 4.5
#: Longest wait for one process after its SIGINT before going on to the next (s).
STOP_STEP_S = 1.5
#: The recording services, which read the whole site: signalled once every publisher has
#: exited (a lagging pose-fusion still publishes its last poses after its SIGINT; a store
#: stopped before it lost them) or at the latest STORE_RESERVE_S before the budget's end.
RECORDERS = ("twin-store", "archiver")
STORE_RESERVE_S = 1.5
#: Pause after the anchors stop, so blinks in flight reach the store before ingest stops (s):
#: blink timeout (50 ms) + locator and pose latency, with margin.
DRAIN_S = 0.4
#: Period of the live status line (s).
STATUS_INTERVAL_S = 3.0
#: Poll period of the supervision loop (s).
POLL_S = 0.1
#: Linux prctl option: signal sent to the child when its parent dies.
PR_SET_PDEATHSIG = 1
#: Restart policy defaults: first backoff after a child exits (s), doubled per recent exit
#: up to RESTART_BACKOFF_MAX_S; more than RESTART_LIMIT restarts within RESTART_WINDOW_S
#: and the child keeps failing: the stack stops.
RESTART_BACKOFF_S = 0.5
RESTART_BACKOFF_MAX_S = 8.0
RESTART_LIMIT = 5
RESTART_WINDOW_S = 60.0
#: Health.service name of `up` itself.
UP_HEALTH_NAME = "up"
#: Health statuses that `up` reports when a service turns to them.
BAD_STATUS = ("failed", "degraded")
#: Exit codes of a clean stop: 0, or death by the SIGINT we sent (a child still starting up,
#: before its handler is installed, dies of SIGINT's default action: it stopped as asked; or,
#: still importing, ends with `roadtwin`'s EXIT_INTERRUPTED, 130: the same, issue 22, where
#: every service starts at once and the last may still be starting when a short run ends).
CLEAN_EXIT = (0, -signal.SIGINT, 130)
LOG_DIR = Path("up") / "logs"


# --------------------------------------------------------------------------------------------
# Processes.


def _child_setup() -> None:  # pragma: no cover - runs in the forked child
    """Die with the parent (Linux): a SIGKILLed `up` must not leave services behind."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def service_argv(name: str, site_path: Path, python: str = sys.executable) -> list[str]:
    """Command line of one service (or of the simulated anchors)."""
    if name == SIM_ANCHORS:
        return [python, "-m", "roadtwin.sim.live", "--config", str(site_path)]
    if INSTANCE_SEP in name:  # one shard of a service: its own site file
        service = name.partition(INSTANCE_SEP)[0]
        shard_file = instance_site_file(site_path, name)
        return [python, "-m", "roadtwin.cli", "service", service, "--config", str(shard_file)]
    return [python, "-m", "roadtwin.cli", "service", name, "--config", str(site_path)]


@dataclass
class Managed:
    """One child process."""

    name: str
    popen: subprocess.Popen[bytes]
    endpoint: str
    log_path: Path | None = None
    killed: bool = False
    #: Its exit was handled by the supervision (reported, restarted or given up on).
    handled: bool = False

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None


@dataclass
class BusWatch:
    """Counts fixes, poses and PLC samples and keeps each service's latest Health (zenoh
    threads write)."""

    site: str
    health: dict[str, Health] = field(default_factory=dict)
    #: The latest Health of each (service, instance): the shards of a service apart.
    instances: dict[tuple[str, str], Health] = field(default_factory=dict)
    fixes: int = 0
    poses: int = 0
    plc_samples: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def on_message(self, key: str, msg: Message) -> None:
        with self._lock:
            if isinstance(msg, Health):
                self.health[msg.service] = msg
                self.instances[(msg.service, msg.instance)] = msg
            elif isinstance(msg, TagFix):
                self.fixes += 1
            elif isinstance(msg, MachinePose):
                self.poses += 1
            elif isinstance(msg, PlcSample):
                self.plc_samples += 1

    def snapshot(self) -> tuple[int, int, dict[str, Health]]:
        with self._lock:
            return self.fixes, self.poses, dict(self.health)

    def rows_stored(self) -> int | None:
        """Rows committed by the twin-store, from its latest Health (None before the first)."""
        h = self.snapshot()[2].get("twin-store")
        if h is None:
            return None
        return int(h.counters.get("written", 0)) + int(h.counters.get("backfilled", 0))


def _opc_tcp_target(endpoint: str) -> list[tuple[str, int]]:
    """[(host, port)] of an opc.tcp://host:port endpoint ([] if it names no port)."""
    parts = urlsplit(endpoint)
    host = parts.hostname or "127.0.0.1"
    if parts.port is None:
        return []
    return [("127.0.0.1" if host in ("0.0.0.0", "::") else host, parts.port)]


def _tcp_endpoints(endpoints: Iterable[str]) -> list[tuple[str, int]]:
    out = []
    for ep in endpoints:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.rpartition(":")
        if proto in ("tcp", "tls") and port.isdigit():  # both are TCP underneath
            out.append(("127.0.0.1" if host in ("0.0.0.0", "[::]", "") else host, int(port)))
    return out


def listening(target: tuple[str, int], timeout_s: float = 0.2) -> bool:
    """True when something accepts TCP connections on ``target`` (host, port) now."""
    try:
        with socket.create_connection(target, timeout=timeout_s):
            return True
    except OSError:
        return False


class Stack:
    """Router + services (+ simulated anchors) as child processes of this one.

    ``with Stack(site_path) as stack: stack.start_all(); ...`` stops everything on exit.
    """

    def __init__(
        self,
        site_path: Path,
        *,
        python: str = sys.executable,
        log_dir: Path | None = None,
        env: Mapping[str, str] | None = None,
        stop: threading.Event | None = None,
    ) -> None:
        self.site_path = Path(site_path)
        #: Set: every wait of the start gives up at once (a SIGINT while a child starts).
        self.stop_requested = stop if stop is not None else threading.Event()
        self.site = load_site(self.site_path)
        self.python = python
        self.log_dir = log_dir if log_dir is not None else self.site.var_dir / LOG_DIR
        self.env = dict(os.environ if env is None else env)
        self.procs: list[Managed] = []
        self.watch = BusWatch(self.site.name)
        self._bus: Any = None
        self._logs: list[IO[bytes]] = []

    # ---------------------------------------------------------------- start

    def start(self, name: str, argv: Sequence[str] | None = None) -> Managed:
        """Start one child (its output to ``<log_dir>/<name>.log``)."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        log = open(log_path, "ab")
        self._logs.append(log)
        popen = subprocess.Popen(
            list(argv) if argv is not None else service_argv(name, self.site_path, self.python),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=self.env,
            process_group=0,
            preexec_fn=_child_setup,
        )
        proc = Managed(name, popen, endpoint_of(name, self.site), log_path)
        self.procs.append(proc)
        return proc

    def respawn(self, old: Managed) -> Managed:
        """Start ``old``'s service again in its place (same stop order); ``old`` must be gone."""
        old.handled = True
        new = self.start(old.name)
        self.procs.remove(new)
        self.procs[self.procs.index(old)] = new
        return new

    def wait_router(self, proc: Managed, timeout_s: float = ROUTER_READY_S) -> None:
        """Until the router accepts TCP connections on its endpoints (RoadtwinError if not)."""
        self.wait_listening(proc, _tcp_endpoints(self.site.router.listen if self.site.router
                                                 else ()), timeout_s)  # fmt: skip

    def wait_listening(self, proc: Managed, targets: Sequence[tuple[str, int]],
                       timeout_s: float) -> None:  # fmt: skip
        """Until ``proc`` accepts TCP connections on ``targets[0]`` (RoadtwinError if it exits
        or does not within timeout_s); returns at once when the stop is requested."""
        deadline = time.monotonic() + timeout_s
        while targets and not self.stop_requested.is_set():
            if not proc.alive():
                raise RoadtwinError(
                    f"{proc.name} exited with code {proc.popen.returncode}; see {proc.log_path}"
                )
            if listening(targets[0]):
                return
            if time.monotonic() > deadline:
                raise RoadtwinError(
                    f"{proc.name} not listening on {targets[0]} after {timeout_s} s"
                )
            self.stop_requested.wait(POLL_S)

    def wait_ready(self, proc: Managed) -> bool:
        """Until a just started child is ready: the router listening (raises if not), a
        service's first Health (False when it is late but alive); plc-sim and plc-collector
        at once (start_ready starts the collector once the simulator listens)."""
        if proc.name == "router":
            self.wait_router(proc)
            if not self.stop_requested.is_set():
                self.open_watch()
            return True
        if proc.name == SIM_PLC:
            return True  # waited for by plc-collector
        self.open_watch()
        if proc.name in (PLC_COLLECTOR, FOXGLOVE, DASHBOARD):
            # a producer / viewers nothing else waits for: their start-up overlaps the others'
            return True
        if RECOVERING_START:
            # issue 22: every output is on a recovering publisher and the store, the archiver,
            # locator and pose-fusion ask the caches for what they missed when they start: no
            # service needs another to be up first, so all start at once (a start took 12 s
            # with each one waited for in turn)
            return True
        return self.wait_health(proc)

    def open_watch(self) -> None:
        """Join the bus and watch Health, fixes and poses."""
        from roadtwin.bus import Bus

        if self._bus is None:
            self._bus = Bus(self.site.bus.for_identity(f"{UP_HEALTH_NAME}.main")).open()
            self._bus.subscribe(keys.site_wildcard(self.site.name), self.watch.on_message)

    def wait_health(self, proc: Managed, timeout_s: float = SERVICE_READY_S) -> bool:
        """Until the service's first Health arrives (True), or the timeout passes with it still
        running, or the stop is requested (False). RoadtwinError if it exits."""
        service, _, instance = proc.name.partition(INSTANCE_SEP)
        hname = HEALTH_NAME.get(service)
        deadline = time.monotonic() + timeout_s
        while not self.stop_requested.is_set():
            if not proc.alive():
                raise RoadtwinError(
                    f"{proc.name} exited with code {proc.popen.returncode}; see {proc.log_path}"
                )
            if hname is None or (hname in self.watch.snapshot()[2] and (
                    not instance or (hname, instance) in self.watch.instances)):  # fmt: skip
                return True
            if time.monotonic() > deadline:
                return False
            self.stop_requested.wait(POLL_S)
        return False

    def start_ready(self, name: str) -> bool:
        """Start ``name`` once what it needs is there (plc-collector: plc-sim listening) and
        wait until it is ready (:meth:`wait_ready`)."""
        if name == PLC_COLLECTOR:
            for sim in (p for p in self.procs if p.name == SIM_PLC):
                try:
                    self.wait_listening(sim, _opc_tcp_target(self.site.plc.sim.endpoint),
                                        SIM_PLC_READY_S)  # fmt: skip
                except RoadtwinError:
                    if not sim.alive() or not RECOVERING_START:
                        raise
                    # a slow start on a loaded host: the collector reconnects until it listens
                    # (what it missed meanwhile is an outage on the record, issue 22)
        return self.wait_ready(self.start(name))

    def start_services(self, names: Sequence[str] | None = None) -> None:
        """Router first (waited for), then the others (default: site_services), started at once
        and then each waited for by its first Health (not plc-sim, plc-collector and the
        viewers: nothing waits for them)."""
        started = []
        for name in site_services(self.site) if names is None else names:
            self.start_ready(name)
            started.append(self.procs[-1])
        if RECOVERING_START:  # started at once: return once each has said it is up
            for proc in started:
                if proc.name not in (SIM_PLC, PLC_COLLECTOR, FOXGLOVE, DASHBOARD, "router"):
                    self.wait_health(proc)

    def start_all(self, with_sim: bool = True) -> None:
        self.start_services()
        if with_sim:
            self.start(SIM_ANCHORS)

    # ---------------------------------------------------------------- supervise

    def exited(self) -> list[Managed]:
        """Children that ended on their own (and whose exit is not handled yet)."""
        return [p for p in self.procs if not p.handled and not p.alive()]

    def table(self) -> str:
        rows = [("pid", "service", "endpoint")] + [
            (str(p.pid), p.name, p.endpoint) for p in self.procs
        ]
        w0 = max(len(r[0]) for r in rows)
        w1 = max(len(r[1]) for r in rows)
        return "\n".join(f"{a:>{w0}}  {b:<{w1}}  {c}" for a, b, c in rows)

    # ---------------------------------------------------------------- stop

    def stop(self, budget_s: float = STOP_BUDGET_S) -> bool:
        """SIGINT each child in reverse start order (plc-collector at once, plc-sim without a
        wait; the recorders once the publishers are gone), then SIGKILL what is left at the end
        of the budget. True when every child exited by itself with code 0."""
        deadline = time.monotonic() + budget_s
        # The collector does not wait for the UWB chain: it stops while the anchors, ingest
        # and locator drain (what it published last still reaches the store, stopped last).
        # plc-sim (hardware; ~1 s to close its server) follows as soon as its client is gone.
        early = [p for p in self.procs if p.name == PLC_COLLECTOR and p.alive()]
        # foxglove and the dashboard, viewers, go at once too (their clients see the end
        # either way: the page shows its stale state).
        viewers = [p for p in self.procs if p.name in (FOXGLOVE, DASHBOARD) and p.alive()]
        signalled: set[int] = set()

        def interrupt(p: Managed) -> None:
            if p.pid not in signalled:  # one SIGINT each: a second could cut a stop short
                signalled.add(p.pid)
                with contextlib.suppress(ProcessLookupError):
                    p.popen.send_signal(signal.SIGINT)

        def release_sim() -> None:
            if not any(c.alive() for c in early):
                for sim in (c for c in self.procs if c.name == SIM_PLC and c.alive()):
                    interrupt(sim)

        for p in early + viewers:
            interrupt(p)
        for p in reversed(self.procs):
            release_sim()
            if p.name.partition(INSTANCE_SEP)[0] in RECORDERS:
                publishers = [q for q in self.procs if q.pid in signalled and q.name != SIM_PLC
                              and q.name.partition(INSTANCE_SEP)[0] not in RECORDERS]
                reserve_end = deadline - STORE_RESERVE_S
                while any(q.alive() for q in publishers) and time.monotonic() < reserve_end:
                    time.sleep(0.02)
                    release_sim()
            if p.alive() and p.pid not in signalled:
                # the shards of a service (locator@shard0, ...) stop together, in parallel
                base = p.name.partition(INSTANCE_SEP)[0]
                group = [q for q in self.procs if q.alive()
                         and (q is p or (INSTANCE_SEP in p.name
                                         and q.name.partition(INSTANCE_SEP)[0] == base))]  # fmt: skip
                for q in group:
                    interrupt(q)
                # plc-sim is not waited for here: nothing on the bus depends on it
                step_end = min(deadline, time.monotonic() + (0 if p.name == SIM_PLC
                                                             else STOP_STEP_S))  # fmt: skip
                while any(q.alive() for q in group) and time.monotonic() < step_end:
                    time.sleep(0.02)
                    release_sim()
            if p.name == SIM_ANCHORS:
                time.sleep(min(DRAIN_S, max(deadline - time.monotonic(), 0.0)))
            if p.name == "router" or p is self.procs[0]:
                self._close_bus()  # before the router goes, so the session closes cleanly
        while any(p.alive() for p in self.procs) and time.monotonic() < deadline:
            time.sleep(0.02)
        for p in self.procs:
            if p.alive():
                p.killed = True
                with contextlib.suppress(ProcessLookupError):
                    p.popen.kill()
        for p in self.procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.popen.wait(timeout=0.5)
        self._close_bus()
        for log in self._logs:
            log.close()
        self._logs.clear()
        return all(
            not p.killed and p.popen.returncode in CLEAN_EXIT for p in self.procs if not p.handled
        )

    def _close_bus(self) -> None:
        if self._bus is not None:
            bus, self._bus = self._bus, None
            bus.close()

    def __enter__(self) -> Stack:
        return self

    def __exit__(self, *exc_info: object) -> None:
        if any(p.alive() for p in self.procs) or self._bus is not None:
            self.stop()


class Starter:
    """The start of `run_up`, one step per supervision poll, so that nothing blocks the
    supervision or a stop:

    1. :meth:`begin`: the router (waited for until it listens), then the pose path at once
       (every service but DEFERRED, then the simulated anchors);
    2. :meth:`step`: once the first pose is on the bus (or PRIORITY_START_S passed, or the site
       has no machine) the DEFERRED ones, plc-collector last, once plc-sim listens (or
       SIM_PLC_READY_S passed: the collector reconnects until it does, and the outage is on
       the record). True once everything is started and the collector says in its Health
       that it is connected to every PLC (or SERVICE_READY_S passed; with the simulator
       SIM_PLC_READY_S, a hang guard: it is local and must come up): the collector is the
       slowest to start (asyncua; 15 s at a load average of 20), and a run's ``--duration``
       counts from here.
    """

    def __init__(self, stack: Stack, names: Sequence[str],
                 clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        self.stack = stack
        self._clock = clock
        self.first = [n for n in names if n not in DEFERRED]
        self.later = [n for n in names if n in DEFERRED]
        self.collector = PLC_COLLECTOR in self.later
        if self.collector:
            self.later.remove(PLC_COLLECTOR)
        self._began = 0.0
        self._later_at: float | None = None
        self._collector_at: float | None = None

    def begin(self) -> None:
        """Start the router and the pose path (RoadtwinError: the router did not come up)."""
        self._began = self._clock()
        for name in self.first:
            if self.stack.stop_requested.is_set():
                return
            if name == "router":
                self.stack.start_ready(name)  # waited for: every other child connects to it
            else:
                self.stack.start(name)
        if not self.stack.stop_requested.is_set():
            self.stack.start(SIM_ANCHORS)

    def step(self) -> bool:
        """Start what is due; True when everything is started."""
        now = self._clock()
        if self._later_at is None:
            if not (self.stack.watch.poses or not self.stack.site.machines
                    or now - self._began >= PRIORITY_START_S):  # fmt: skip
                return False
            for name in self.later:
                self.stack.start(name)
            self._later_at = now
        if self.collector:
            sims = [p for p in self.stack.procs if p.name == SIM_PLC]
            target = _opc_tcp_target(self.stack.site.plc.sim.endpoint)
            if sims and target and not listening(target[0], POLL_S) \
                    and now - self._later_at < SIM_PLC_READY_S:  # fmt: skip
                return False
            self.stack.start(PLC_COLLECTOR)
            self.collector = False
            self._collector_at = now
        if self._collector_at is not None:
            plc = self.stack.site.plc
            wait_s = SIM_PLC_READY_S if uses_sim(plc) else SERVICE_READY_S
            h = self.stack.watch.snapshot()[2].get(HEALTH_NAME[PLC_COLLECTOR])
            linked = h is not None and h.counters.get("connected", 0) >= len(plc.machines)
            if not linked and now - self._collector_at < wait_s:
                return False
            self._collector_at = None
        return True


# --------------------------------------------------------------------------------------------
# Supervision.


@dataclass(frozen=True)
class RestartPolicy:
    """When a child that exited is started again, and when `up` gives up on it."""

    backoff_s: float = RESTART_BACKOFF_S
    backoff_max_s: float = RESTART_BACKOFF_MAX_S
    limit: int = RESTART_LIMIT
    window_s: float = RESTART_WINDOW_S

    def __post_init__(self) -> None:
        if not (self.backoff_s >= 0 and self.backoff_max_s >= self.backoff_s):
            raise ConfigError("restart policy: need 0 <= backoff_s <= backoff_max_s")
        if self.limit < 0 or not self.window_s > 0:
            raise ConfigError("restart policy: need limit >= 0 and window_s > 0")

    def backoff(self, recent_exits: int) -> float:
        """Wait before the restart that follows the ``recent_exits``-th exit in the window."""
        return float(min(self.backoff_s * 2 ** max(recent_exits - 1, 0), self.backoff_max_s))


#: Health counters worth showing when a service reports "failed" or "degraded".
TELLING_COUNTERS = (
    "backend_errors",
    "backend_down_s",
    "spool_pending_rows",
    "dropped_disk",
    "disk_errors",
    "rejected_future",
    "worker_crashes",
)
#: Bytes read from the end of a child's log to find its last error.
LOG_TAIL_BYTES = 65_536
#: Longest error line quoted from a child's log (characters).
ERROR_LINE_CHARS = 400


def last_error_line(log_path: Path | None) -> str:
    """The last ERROR record (or CLI error line) of a child's log, "" if none."""
    if log_path is None:
        return ""
    try:
        with open(log_path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(fh.tell() - LOG_TAIL_BYTES, 0))
            tail = fh.read().decode("utf-8", errors="replace")
    except OSError:
        return ""
    for line in reversed(tail.splitlines()):
        if "level=ERROR" in line or ": error: " in line or " ERROR " in line:
            line = line.strip()
            return line if len(line) <= ERROR_LINE_CHARS else line[: ERROR_LINE_CHARS - 3] + "..."
    return ""


def describe_exit(code: int | None) -> str:
    """How a child ended: "exited with code 2" / "was killed by SIGKILL"."""
    if code is not None and code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


class Supervisor:
    """Restarts the children of a :class:`Stack` that exit, reports services whose Health
    turns bad, and publishes `up`'s own Health (see the module docstring)."""

    def __init__(
        self,
        stack: Stack,
        out: TextIO,
        policy: RestartPolicy | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.stack = stack
        self.out = out
        self.policy = policy if policy is not None else RestartPolicy()
        self._clock = clock
        self._started = clock()
        self.exits: dict[str, list[float]] = {}
        self.restarts: dict[str, int] = {}
        self.due: dict[str, tuple[float, Managed]] = {}
        self.status_seen: dict[str, str] = {}
        #: Services that reported "failed" at some point of the run.
        self.failed_services: set[str] = set()

    def say(self, text: str) -> None:
        print(f"roadtwin up: {text}", file=self.out, flush=True)

    def poll(self) -> str | None:
        """One supervision step; returns the reason to stop the stack (a child keeps
        failing), else None."""
        now = self._clock()
        p_ = self.policy
        for p in self.stack.exited():
            p.handled = True
            recent = [t for t in self.exits.get(p.name, []) if now - t <= p_.window_s] + [now]
            self.exits[p.name] = recent
            why = last_error_line(p.log_path)
            detail = f" ({why})" if why else ""
            if len(recent) > p_.limit:
                return (
                    f"{p.name} keeps failing: {len(recent)} exits within {p_.window_s:.0f} s "
                    f"(limit {p_.limit} restarts), the last: it {describe_exit(p.popen.returncode)}"
                    f"{detail}; see {p.log_path}"
                )
            delay = p_.backoff(len(recent))
            self.due[p.name] = (now + delay, p)
            self.say(
                f"{p.name} (pid {p.pid}) {describe_exit(p.popen.returncode)}{detail}; "
                f"restarting in {delay:.1f} s (exit {len(recent)} of at most {p_.limit + 1} "
                f"within {p_.window_s:.0f} s); see {p.log_path}"
            )
        for name, (at, old) in list(self.due.items()):
            if now >= at:
                del self.due[name]
                new = self.stack.respawn(old)
                self.restarts[name] = self.restarts.get(name, 0) + 1
                self.say(f"{name} restarted (pid {new.pid}; {self.restarts[name]} restarts)")
        self.check_health()
        return None

    def check_health(self) -> None:
        """Report a service whose Health turns "failed"/"degraded", and its recovery."""
        health = self.stack.watch.snapshot()[2]
        for svc, h in sorted(health.items()):
            if svc == UP_HEALTH_NAME or h.status == "stopping":
                continue
            prev = self.status_seen.get(svc)
            if h.status == prev:
                continue
            self.status_seen[svc] = h.status
            if h.status in BAD_STATUS:
                if h.status == "failed":
                    self.failed_services.add(svc)
                telling = [f"{k}={h.counters[k]}" for k in TELLING_COUNTERS if h.counters.get(k)]
                proc = next((p for p in self.stack.procs
                             if HEALTH_NAME.get(p.name.partition(INSTANCE_SEP)[0]) == svc), None)  # fmt: skip
                why = last_error_line(proc.log_path if proc else None)
                self.say(
                    f"{svc} reports {h.status.upper()}"
                    + (f" ({', '.join(telling)})" if telling else "")
                    + (f": {why}" if why else "")
                    + (f"; see {proc.log_path}" if proc else "")
                )
            elif prev in BAD_STATUS and h.status == "ok":
                self.say(f"{svc} is ok again")

    def counters(self) -> dict[str, int]:
        names = [p.name for p in self.stack.procs]
        out = {"restarts": sum(self.restarts.values())}
        out.update({f"restarts.{n}": self.restarts.get(n, 0) for n in names})
        out["children_alive"] = sum(1 for p in self.stack.procs if p.alive())
        out["services_failed"] = len(self.failed_services)
        return out

    def status(self) -> str:
        now = self._clock()
        bad = any(s in BAD_STATUS for s in self.status_seen.values())
        recent = any(now - t <= self.policy.window_s for ts in self.exits.values() for t in ts)
        return "degraded" if bad or recent or self.due else "ok"

    def publish_health(self, status: str | None = None) -> None:
        """up's own Health on the bus (a failed publish, e.g. while the router restarts, is
        skipped: the next one follows)."""
        bus = self.stack._bus
        if bus is None:
            return
        health = Health(
            site=self.stack.site.name,
            service=UP_HEALTH_NAME,
            instance="main",
            t_ns=time.time_ns(),
            status=status or self.status(),  # type: ignore[arg-type]
            uptime_s=max(0.0, self._clock() - self._started),
            counters=self.counters(),
        )
        with contextlib.suppress(RoadtwinError):
            bus.put(health)


# --------------------------------------------------------------------------------------------
# run_up.


def _status_line(
    stack: Stack, last: tuple[float, int, int], sup: Supervisor | None = None
) -> tuple[str, tuple[float, int, int]]:
    now = time.monotonic()
    fixes, poses, _ = stack.watch.snapshot()
    dt = max(now - last[0], 1e-9)
    rows = stack.watch.rows_stored()
    line = (
        f"fixes/s {(fixes - last[1]) / dt:6.1f}  poses/s {(poses - last[2]) / dt:5.1f}  "
        f"rows stored {rows if rows is not None else '-'}"
    )
    if stack.site.plc.machines:
        line += f"  plc samples {stack.watch.plc_samples}"
    if sup is not None:
        line += f"  restarts {sum(sup.restarts.values())}"
        bad = [f"{n} {st}" for n, st in sorted(sup.status_seen.items()) if st in BAD_STATUS]
        if bad:
            line += "  " + ", ".join(bad)
    return line, (now, fixes, poses)


def run_up(
    config: Path | None,
    mysql_url: str | None,
    duration_s: float | None,
    *,
    out: TextIO | None = None,
    stop: threading.Event | None = None,
    policy: RestartPolicy | None = None,
    secure_bus: bool = True,
    plc_alarms: tuple[str, ...] = (),
    stop_budget_s: float = STOP_BUDGET_S,
) -> int:
    """Run the simulated site until SIGINT/SIGTERM, ``duration_s`` or a child that keeps
    failing; 0 on a clean run (see the module docstring for the exit code). secure_bus: see
    :func:`resolve_site`. stop_budget_s: how long the stop waits for the children to exit by
    themselves before it kills what is left (and the run counts as failed)."""
    out = out if out is not None else sys.stdout
    stop = stop if stop is not None else threading.Event()
    site, site_path = resolve_site(config, mysql_url, secure_bus=secure_bus, plc_alarms=plc_alarms)
    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():

        def handler(signum: int, frame: FrameType | None) -> None:
            stop.set()

        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    tty = out.isatty()
    failed = False
    stack = Stack(site_path, stop=stop)
    sup = Supervisor(stack, out, policy)
    starter = Starter(stack, site_services(stack.site))
    try:
        try:
            starter.begin()
        except RoadtwinError as exc:
            print(f"roadtwin up: {exc}", file=out)
            failed = True
            stop.set()
        started: float | None = None  # everything started (the table printed) at
        next_status = time.monotonic()
        last = (next_status, 0, 0)
        while not stop.is_set():
            now = time.monotonic()
            if started is None and starter.step():
                started = now
                print(f"roadtwin up: site {site.name!r} from {site_path}", file=out)
                print(stack.table(), file=out)
                if any(p.name == DASHBOARD for p in stack.procs):
                    print(f"twin view: {endpoint_of(DASHBOARD, stack.site).split(' ')[0]}",
                          file=out)  # fmt: skip
                print(f"logs: {stack.log_dir}", file=out)
                out.flush()
                last = (now, *stack.watch.snapshot()[:2])
            if started is not None and duration_s is not None and now - started >= duration_s:
                break
            reason = sup.poll()
            if reason is not None:
                print(f"roadtwin up: {reason}; stopping everything", file=out, flush=True)
                failed = True
                break
            if now >= next_status:
                sup.publish_health()
                if tty and started is not None and now > started:
                    line, last = _status_line(stack, last, sup)
                    print(line, file=out, flush=True)
                next_status = now + STATUS_INTERVAL_S
            stop.wait(POLL_S)
        if not failed:
            sup.check_health()  # a last look: what the services said before the stop
        sup.publish_health("stopping")
        clean = stack.stop(stop_budget_s)
        if not clean:
            for p in stack.procs:
                if not p.handled and (p.killed or p.popen.returncode not in CLEAN_EXIT):
                    print(
                        f"roadtwin up: {p.name} (pid {p.pid}) "
                        + (
                            "killed after the grace period"
                            if p.killed
                            else f"exit code {p.popen.returncode}"
                        ),
                        file=out,
                    )
        if sup.failed_services:
            print(
                "roadtwin up: the run failed: "
                + ", ".join(sorted(sup.failed_services))
                + " reported FAILED (see above and the logs)",
                file=out,
            )
        print("roadtwin up: stopped", file=out, flush=True)
        return 0 if clean and not failed and not sup.failed_services else 1
    finally:
        if stack.procs:
            stack.__exit__(None, None, None)
        for s, h in old.items():
            signal.signal(s, h)
