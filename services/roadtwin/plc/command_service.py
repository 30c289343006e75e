"""plc-collector's command path: MachineCommand from the bus -> checks -> PLC -> CommandResult.

Built so that a flood cannot crowd out a stop (issue 22):

- The bus callback (zenoh's thread) does almost nothing: :class:`CommandIntake` files the raw
  sample under the operator key it claims (a byte search for ``"key_id"``, microseconds; a
  known key of the operators file, else one shared queue), and its own thread decodes and
  validates them round robin across those queues (the bus's strict decoding,
  ``roadtwin.bus.decode_payload``, and the key the command arrived on), then
  :meth:`CommandProcessor.submit`. The claim only orders the decoding, it decides nothing:
  every command is decoded and checked in full. The decoding (~45 us of Python per command)
  had been done on the callback, in arrival order, so a stop waited behind every flood
  command the link held ahead of it (1,500 x 45 us, many times that on a loaded host); now
  behind one decode per flooding key.
- While an authenticated safety command is being decided and executed, the intake and the
  other lane hold back (at most SAFETY_YIELD_S per item): they would otherwise share the GIL
  with the stop's audit and PLC write while they work through a flood.
- On the bus callback, :meth:`CommandProcessor.submit` runs the checks that need no
  cryptography (:meth:`CommandPolicy.screen`: site, machine, signature present, operator and
  key known; microseconds). What fails them (an unsigned or unknown-key flood) is never
  queued: :class:`RejectRecorder` counts it.
- What passes waits for its signature check in one of two lanes: the **safety lane**
  (:meth:`CommandPolicy.is_safety`: stop cutting, stop travel, emergency stop requests, a
  speed to 0) and the other lane, each a :class:`FairLane` served by its own thread: one
  queue per key (``lane_size``, the oldest dropped beyond it, ``commands.dropped``), taken
  round robin. A flood under one key delays another key's command by at most one signature
  check per round, and nothing of the other lane (a slow PLC write included) waits in front
  of a stop.
- In its lane a command is authenticated (:meth:`CommandPolicy.authenticate`: signature,
  freshness), refused if its id was seen in this run (``replayed``, from memory) or its key
  is past its token bucket (``rate_limited``: ``identity_rate_per_s``, ``identity_burst``,
  per key and lane), then, as before:

  1. records its id and a ``pending`` audit row in one transaction (``replayed`` if seen
     before a restart);
  2. checks target, authorisation and range (:meth:`CommandPolicy.admit`);
  3. reads the target and interlock variables from the PLC now and checks rate of change
     and interlocks (:meth:`CommandPolicy.plc_checks`);
  4. writes the node, reads it back: ``executed`` with the value read back, or ``failed``
     with the OPC UA status (check ``plc_write``);
  5. updates the audit row, logs one structured line, publishes the CommandResult.

  Every command that passes authentication is audited (committed before the PLC is
  written) and answered.
- Refusals before step 1 are cheap: :class:`RejectRecorder` gives each claimed identity
  (the key id once authenticated; the operator named if it has a key; else ``?``)
  ``reject_detail_burst`` refusals (refill ``reject_detail_per_s``) with their own audit
  row (written in batches, one commit per batch, not per refusal), log line and answer;
  beyond that a flood is counted per window, identity and check in
  ``command_reject_summary`` (one row and one log line per window), unanswered.

Nothing reaches the PLC unless its audit row is committed first (see :mod:`roadtwin.plc.audit`).
Health counters: ``commands.received``, ``commands.executed``, ``commands.failed``,
``commands.dropped`` (a key's lane full), ``commands.rejected``,
``commands.rejected.<check>`` for every check, ``commands.rejects_counted`` (refusals
counted in the summary only), ``commands.safety`` (commands that took the safety lane).
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

from roadtwin.config import SiteConfig
from roadtwin.errors import InputError
from roadtwin.messages import CommandResult, MachineCommand
from roadtwin.plc.audit import AuditError, CommandAudit
from roadtwin.plc.client import WriteOutcome, severity
from roadtwin.plc.commands import (
    CHECK_PLC_WRITE,
    CHECK_STOPPING,
    CHECKS,
    NS_PER_S,
    Admitted,
    CommandPolicy,
    PlcReading,
    Refusal,
    load_operator_keys,
)
from roadtwin.services import STOP_POLL_S, Counters

_log = logging.getLogger(__name__)

#: Longest wait for one PLC read or write of the command path (s).
PLC_TIMEOUT_S = 10.0
#: Kept for compatibility: the lanes are bounded per key (``[plc.commands] lane_size``).
INBOX_SIZE = 1000
#: Length of one window of counted refusals (ns): one summary row per identity and check.
SUMMARY_WINDOW_NS = NS_PER_S
#: Refusals with their own row waiting for the recorder at most; more are only counted.
DETAIL_QUEUE_MAX = 10_000
#: The check of a command dropped unverified from a full lane (summary rows only).
CHECK_QUEUE_FULL = "queue_full"
#: Identity of a refusal naming no operator that has a key.
UNKNOWN_IDENTITY = "?"
#: Lanes.
LANE_SAFETY, LANE_OTHER = "safety", "other"
#: Raw commands waiting for their decoding, per claimed key (beyond: the oldest is dropped,
#: counted ``commands.dropped_undecoded``).
INTAKE_PER_KEY = 10_000
#: At the stop, what the intake still holds is decoded for at most this long (s); the rest is
#: counted ``commands.dropped_undecoded`` and logged.
INTAKE_STOP_DRAIN_S = 0.5
#: Longest the intake and the other lane wait, per item, for an authenticated safety command
#: in progress to finish (s): bounded, so a PLC write that hangs holds nothing up for long.
SAFETY_YIELD_S = 1.0
#: The queue of raw commands claiming no known key (unsigned, unknown, unreadable).
UNKNOWN_CLAIM = ""
#: What precedes a command's key id in its JSON payload (MachineCommand.to_json).
_KEY_ID_FIELD = b'"key_id"'


class Plc(Protocol):
    """What the processor needs of the collector (PlcCollector)."""

    def read(self, machine: str, names: list[str],
             timeout_s: float) -> dict[str, tuple[Any, int]]: ...  # fmt: skip

    def write(self, machine: str, name: str, value: bool | int | float,
              timeout_s: float) -> WriteOutcome: ...  # fmt: skip


def audit_path(site: SiteConfig) -> Path:
    """``[plc.commands] audit_file``, else ``<var_dir>/plc-commands-<instance>.sqlite3``."""
    cfg = site.plc.commands
    if cfg.audit_file:
        return Path(cfg.audit_file)
    return site.var_dir / f"plc-commands-{site.plc.instance}.sqlite3"


def counter_names() -> tuple[str, ...]:
    return ("commands.received", "commands.executed", "commands.failed", "commands.dropped",
            "commands.rejected", "commands.rejects_counted", "commands.safety",
            "commands.undecodable", "commands.dropped_undecoded",
            *(f"commands.rejected.{c}" for c in CHECKS))  # fmt: skip


def claimed_key(payload: bytes, known: frozenset[str]) -> str:
    """The key id a raw command payload claims, when it is one of ``known``; else
    UNKNOWN_CLAIM. A byte search, no JSON parsing: it only orders the decoding (an escaped or
    odd payload lands in the shared queue and is decoded there like any other)."""
    at = payload.find(_KEY_ID_FIELD)
    if at < 0:
        return UNKNOWN_CLAIM
    start = payload.find(b'"', payload.find(b":", at + len(_KEY_ID_FIELD)) + 1) + 1
    end = payload.find(b'"', start)
    if start <= 0 or end < 0:
        return UNKNOWN_CLAIM
    try:
        kid = payload[start:end].decode("ascii")
    except UnicodeDecodeError:
        return UNKNOWN_CLAIM
    return kid if kid in known else UNKNOWN_CLAIM


class CommandIntake:
    """Raw commands from the bus callback, decoded on a thread of their own, round robin
    across the keys they claim (see the module docstring).

    :meth:`on_sample` is the zenoh callback (never blocks); :meth:`run` decodes into
    ``submit(key, cmd)`` until ``stop``, then what is left for at most INTAKE_STOP_DRAIN_S.
    """

    def __init__(self, known_keys: frozenset[str], submit: Callable[[str, MachineCommand], None],
                 counters: Counters, monotonic: Callable[[], float],
                 safety_idle: threading.Event | None = None) -> None:  # fmt: skip
        self.known = known_keys
        self._submit = submit
        self._safety_idle = safety_idle
        self.counters = counters
        self._monotonic = monotonic
        self._cond = threading.Condition()
        self._queues: OrderedDict[str, deque[tuple[str, str, bytes]]] = OrderedDict()
        #: Set once :meth:`run` has handed over everything it will (the lanes drain after).
        self.done = threading.Event()

    def on_sample(self, sample: Any) -> None:
        """The zenoh callback of the command subscription: file the raw sample."""
        payload = sample.payload.to_bytes()
        item = (str(sample.key_expr), str(sample.encoding), payload)
        claim = claimed_key(payload, self.known)
        dropped = False
        with self._cond:
            q = self._queues.get(claim)
            if q is None:
                q = self._queues[claim] = deque()
            if len(q) >= INTAKE_PER_KEY:
                q.popleft()
                dropped = True
            q.append(item)
            self._cond.notify()
        if dropped:
            self.counters.count("commands.dropped_undecoded")

    def pending(self) -> dict[str, int]:
        """Raw commands waiting for their decoding, per claim (UNKNOWN_CLAIM: the shared)."""
        with self._cond:
            return {claim: len(q) for claim, q in self._queues.items()}

    def _pop(self, timeout_s: float) -> tuple[str, str, bytes] | None:
        with self._cond:
            if not self._queues:
                self._cond.wait(timeout_s)
            return _round_robin(self._queues)

    def _decode(self, item: tuple[str, str, bytes]) -> None:
        from roadtwin.bus import decode_payload  # zenoh: only where the bus runs

        if self._safety_idle is not None:  # a stop being executed goes first
            self._safety_idle.wait(SAFETY_YIELD_S)
        key, encoding, payload = item
        try:
            cmd = decode_payload(encoding, payload, (MachineCommand,))
            if cmd.key() != key:
                raise InputError("command", f"a command of {cmd.key()} arrived on {key}")
        except InputError as exc:
            n = self.counters.count("commands.undecodable")
            if n == 1 or n % 1000 == 0:
                _log.warning("commands: %d undecodable command(s) on the bus, the last: %s",
                             n, exc)  # fmt: skip
            return
        assert isinstance(cmd, MachineCommand)
        self._submit(key, cmd)

    def run(self, stop: threading.Event) -> None:
        self.done.clear()
        try:
            while not stop.is_set():
                item = self._pop(STOP_POLL_S)
                if item is not None:
                    self._decode(item)
            deadline = self._monotonic() + INTAKE_STOP_DRAIN_S
            while self._monotonic() < deadline:
                item = self._pop(0.0)
                if item is None:
                    return
                self._decode(item)
            with self._cond:
                left = sum(len(q) for q in self._queues.values())
                self._queues.clear()
            if left:
                self.counters.count("commands.dropped_undecoded", left)
                _log.warning("commands: stopping: %d command(s) not decoded", left)
        finally:
            self.done.set()


class TokenBucket:
    """``burst`` tokens, refilled at ``rate_per_s``; :meth:`take` spends one if there is one."""

    def __init__(self, rate_per_s: float, burst: float, now_ns: int) -> None:
        self.rate_per_s = rate_per_s
        self.burst = float(burst)
        self.tokens = float(burst)
        self.t_ns = now_ns

    def take(self, now_ns: int) -> bool:
        # tokens = min(burst, tokens + rate * dt)
        dt_s = max(0, now_ns - self.t_ns) / NS_PER_S
        self.tokens = min(self.burst, self.tokens + self.rate_per_s * dt_s)
        self.t_ns = max(self.t_ns, now_ns)
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


@dataclass(frozen=True)
class Queued:
    """A command waiting in a lane: when it arrived and its place in the arrival order."""

    cmd: MachineCommand
    received_ns: int
    order: int


QT = TypeVar("QT")


def _round_robin(queues: OrderedDict[str, deque[QT]]) -> QT | None:
    """The first item of the first queue, which then goes to the back of the round (a queue
    left empty is removed); None when there is none. The caller holds the lock."""
    for key in list(queues):
        q = queues.pop(key)
        item = q.popleft()
        if q:
            queues[key] = q
        return item
    return None


class FairLane:
    """One bounded FIFO per key, taken round robin across keys (thread-safe).

    A full key queue drops its oldest command (``on_drop(queued)``): a flood under one key
    stays in that key's queue, and each other key gets its turn once per round.
    """

    def __init__(self, per_key: int, clock_ns: Callable[[], int],
                 on_drop: Callable[[Queued], None]) -> None:  # fmt: skip
        self.per_key = per_key
        self._clock_ns = clock_ns
        self._on_drop = on_drop
        self._cond = threading.Condition()
        self._queues: OrderedDict[str, deque[Queued]] = OrderedDict()
        self._order = itertools.count()

    def put(self, cmd: MachineCommand, received_ns: int | None = None) -> None:
        item = Queued(cmd, self._clock_ns() if received_ns is None else received_ns,
                      next(self._order))  # fmt: skip
        dropped = None
        with self._cond:
            q = self._queues.get(cmd.key_id)
            if q is None:
                q = self._queues[cmd.key_id] = deque()
            if len(q) >= self.per_key:
                dropped = q.popleft()
            q.append(item)
            self._cond.notify()
        if dropped is not None:
            self._on_drop(dropped)

    def _pop(self) -> Queued | None:
        return _round_robin(self._queues)

    def take(self, timeout_s: float) -> Queued | None:
        """The next command round robin, waiting up to ``timeout_s``."""
        with self._cond:
            if not self._queues:
                self._cond.wait(timeout_s)
            return self._pop()

    def drain(self) -> list[Queued]:
        """Everything queued, in arrival order."""
        with self._cond:
            items = [i for q in self._queues.values() for i in q]
            self._queues.clear()
        return sorted(items, key=lambda i: i.order)

    def __len__(self) -> int:
        with self._cond:
            return sum(len(q) for q in self._queues.values())


@dataclass
class _Tally:
    count: int
    first_ns: int
    last_ns: int
    last_id: str


class RejectRecorder:
    """Refusals before a command's id is recorded: cheap, whatever their number.

    :meth:`add` (any thread, microseconds) gives each identity a token bucket: a refusal
    within it is queued for its own audit row and answer; past it, it is counted into the
    window's tally of (identity, authenticated, check). :meth:`run` (a thread) writes the
    queued rows in one transaction per batch, then answers them; once a window it writes
    the tallies to ``command_reject_summary`` and logs one line per tally.
    """

    def __init__(self, audit: CommandAudit, answer: Callable[[MachineCommand, str, str], None],
                 counters: Counters, clock_ns: Callable[[], int], rate_per_s: float,
                 burst: int) -> None:  # fmt: skip
        self.audit = audit
        self._answer = answer
        self.counters = counters
        self._clock_ns = clock_ns
        self.rate_per_s = rate_per_s
        self.burst = burst
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._buckets: dict[str, TokenBucket] = {}
        self._detail: list[tuple[MachineCommand, int, bool, Refusal]] = []
        self._tally: dict[tuple[str, bool, str], _Tally] = {}
        self._window_ns = clock_ns()

    def add(self, cmd: MachineCommand, received_ns: int, identity: str, authenticated: bool,
            refusal: Refusal, detail_allowed: bool = True, is_check: bool = True) -> None:  # fmt: skip
        """One refusal (``is_check`` False: a drop, not counted among the refusals)."""
        if is_check:
            self.counters.count("commands.rejected")
            self.counters.count(f"commands.rejected.{refusal.check}")
        with self._lock:
            bucket = self._buckets.get(identity)
            if bucket is None:
                bucket = self._buckets[identity] = TokenBucket(self.rate_per_s, self.burst,
                                                               received_ns)  # fmt: skip
            if detail_allowed and len(self._detail) < DETAIL_QUEUE_MAX \
                    and bucket.take(received_ns):  # fmt: skip
                self._detail.append((cmd, received_ns, authenticated, refusal))
                self._wake.notify()
                return
            key = (identity, authenticated, refusal.check)
            t = self._tally.get(key)
            if t is None:
                self._tally[key] = _Tally(1, received_ns, received_ns, cmd.command_id)
            else:
                t.count += 1
                t.last_ns, t.last_id = max(t.last_ns, received_ns), cmd.command_id
        self.counters.count("commands.rejects_counted")

    def run(self, stop: threading.Event) -> None:
        """Write and answer until ``stop``, then everything left."""
        while not stop.is_set():
            with self._lock:
                if not self._detail:
                    self._wake.wait(STOP_POLL_S)
            self.flush(final=False)
        self.flush(final=True)

    def flush(self, final: bool = True) -> None:
        """Write the queued refusals (one commit), answer them; the tallies when their
        window is over (or ``final``)."""
        now = self._clock_ns()
        with self._lock:
            batch, self._detail = self._detail, []
            tallies: dict[tuple[str, bool, str], _Tally] = {}
            if final or now - self._window_ns >= SUMMARY_WINDOW_NS:
                tallies, self._tally = self._tally, {}
                start, self._window_ns = self._window_ns, now
        if batch:
            try:
                self.audit.refused_many([(c, r, a, f.check, f.detail) for c, r, a, f in batch])
            except AuditError as exc:
                _log.error("commands: %d refusal(s) not audited: %s", len(batch), exc)
            for cmd, _r, _a, refusal in batch:
                self._answer(cmd, refusal.check, refusal.message)
        if tallies:
            rows = [(start, now, ident, auth, check, t.count, t.first_ns, t.last_ns, t.last_id)
                    for (ident, auth, check), t in tallies.items()]  # fmt: skip
            try:
                self.audit.summarise(rows)
            except AuditError as exc:
                _log.error("commands: refusal summary not audited: %s", exc)
            for (ident, auth, check), t in tallies.items():
                _log.warning("command flood: %d refused identity=%s authenticated=%s check=%s "
                             "in %.2f s (counted in command_reject_summary, not answered)",
                             t.count, ident, auth, check, (now - start) / NS_PER_S)  # fmt: skip


class CommandProcessor:
    """The command path of one collector: :meth:`submit` from the bus, :meth:`run` the
    lanes; :meth:`handle` decides one command synchronously (tests, tools)."""

    def __init__(self, policy: CommandPolicy, audit: CommandAudit, plc: Plc,
                 publish: Callable[[CommandResult], None], clock_ns: Callable[[], int],
                 counters: Counters | None = None) -> None:  # fmt: skip
        self.policy = policy
        self.audit = audit
        self.plc = plc
        self._publish = publish
        self._clock_ns = clock_ns
        self.counters = counters if counters is not None else Counters()
        for name in counter_names():
            self.counters.count(name, 0)
        cfg = policy.cfg
        self.rejects = RejectRecorder(audit, self._answer_reject, self.counters, clock_ns,
                                      cfg.reject_detail_per_s, cfg.reject_detail_burst)
        self.safety_lane = FairLane(cfg.lane_size, clock_ns, self._dropped)
        #: The other lane (``inbox`` for compatibility: ``inbox.put(cmd)`` queues a command).
        self.inbox = FairLane(cfg.lane_size, clock_ns, self._dropped)
        #: (machine, variable) -> collector time of the last executed command on it.
        self._last_ns: dict[tuple[str, str], int] = {}
        self._state = threading.Lock()
        #: command ids recorded in this run -> t_ns (a replay is refused without a write)
        self._recent: dict[str, int] = {}
        self._buckets: dict[tuple[str, str], TokenBucket] = {}
        self._recorder_stop = threading.Event()
        #: Clear while an authenticated safety command is decided and executed.
        self._safety_idle = threading.Event()
        self._safety_idle.set()
        #: The bus side: subscribe ``intake.on_sample`` (raw zenoh samples) to the command keys.
        self.intake = CommandIntake(frozenset(policy.keys), self.submit, self.counters,
                                    time.monotonic, self._safety_idle)  # fmt: skip
        self._intake_running = False

    # ---------------------------------------------------------------- the bus side

    def submit(self, _key: str, cmd: MachineCommand) -> None:
        """A MachineCommand from the bus (zenoh's thread): screened, then queued in its lane
        or counted as refused; never blocks, never writes."""
        received_ns = self._clock_ns()
        self.counters.count("commands.received")
        refusal = self.policy.screen(cmd)
        if refusal is None:
            with self._state:
                seen = cmd.command_id in self._recent
            if seen:  # a replay of a command recorded in this run: refused from memory before
                # its signature is checked, so a captured stop replayed in bulk does not fill
                # its key's lane (only an authenticated command's id is ever recorded)
                refusal = Refusal("replayed", f"command_id {cmd.command_id} already seen")
        if refusal is not None:
            self.rejects.add(cmd, received_ns, self._identity(cmd, False), False, refusal)
            return
        if self.policy.is_safety(cmd):
            self.counters.count("commands.safety")
            self.safety_lane.put(cmd, received_ns)
        else:
            self.inbox.put(cmd, received_ns)

    def _dropped(self, item: Queued) -> None:
        self.counters.count("commands.dropped")
        self.rejects.add(item.cmd, item.received_ns, self._identity(item.cmd, False), False,
                         Refusal(CHECK_QUEUE_FULL, "dropped unverified: the key's lane is full"),
                         detail_allowed=False, is_check=False)  # fmt: skip

    def _identity(self, cmd: MachineCommand, authenticated: bool) -> str:
        if authenticated:
            return cmd.key_id
        key = self.policy.keys.get(cmd.key_id)
        if key is not None and key.operator == cmd.operator:
            return cmd.key_id
        if cmd.operator in self.policy.operators_with_keys():
            return cmd.operator
        return UNKNOWN_IDENTITY

    # ---------------------------------------------------------------- the lanes

    def run(self, stop: threading.Event) -> None:
        """Serve both lanes and the recorder until ``stop`` (a thread of the collector's
        worker); then what is queued is answered and audited (check "stopping")."""
        self._recorder_stop = threading.Event()  # a restarted worker gets a new recorder
        recorder = threading.Thread(target=self.rejects.run, args=(self._recorder_stop,),
                                    name="commands-rejects", daemon=True)  # fmt: skip
        safety = threading.Thread(target=self._serve, args=(self.safety_lane, stop),
                                  name="commands-safety", daemon=True)  # fmt: skip
        intake = threading.Thread(target=self.intake.run, args=(stop,), name="commands-intake",
                                  daemon=True)  # fmt: skip
        recorder.start()
        self._intake_running = True
        intake.start()
        safety.start()
        try:
            self._serve(self.inbox, stop)
            safety.join()
        finally:
            intake.join()
            self._intake_running = False
            self._recorder_stop.set()
            recorder.join()

    def _serve(self, lane: FairLane, stop: threading.Event) -> None:
        while not stop.is_set():
            item = lane.take(STOP_POLL_S)
            if item is not None:
                if lane is not self.safety_lane:  # a stop being executed goes first
                    self._safety_idle.wait(SAFETY_YIELD_S)
                self._process(item.cmd, item.received_ns, stopping=False, sync=False)
        if self._intake_running:  # what the intake still decodes joins the lanes first
            self.intake.done.wait(INTAKE_STOP_DRAIN_S + 1.0)
        # what is still queued is answered and audited, not executed and not left unanswered:
        # an operator waiting on a result learns that it was not carried out
        for item in lane.drain():
            self._process(item.cmd, item.received_ns, stopping=True, sync=False)

    def handle(self, cmd: MachineCommand, stopping: bool = False) -> CommandResult | None:
        """Authenticate, audit, check and execute ``cmd`` now, refusals written at once; with
        ``stopping`` it is refused (check "stopping") once authenticated and audited."""
        self.counters.count("commands.received")
        return self._process(cmd, self._clock_ns(), stopping, sync=True)

    def _reject(self, cmd: MachineCommand, received_ns: int, authenticated: bool,
                refusal: Refusal, sync: bool) -> CommandResult | None:  # fmt: skip
        if not sync:
            self.rejects.add(cmd, received_ns, self._identity(cmd, authenticated),
                             authenticated, refusal)  # fmt: skip
            return None
        try:
            self.audit.refused(cmd, received_ns, authenticated, refusal.check, refusal.detail)
        except AuditError as exc:
            _log.error("command %s: %s", cmd.command_id, exc)
        return self._answer(cmd, "rejected", refusal.check, refusal.message)

    def _process(self, cmd: MachineCommand, received_ns: int, stopping: bool,
                 sync: bool) -> CommandResult | None:  # fmt: skip
        refusal = self.policy.authenticate(cmd, received_ns)
        if refusal is not None:
            return self._reject(cmd, received_ns, refusal.check not in _UNAUTHENTICATED,
                                refusal, sync)  # fmt: skip
        lane = LANE_SAFETY if self.policy.is_safety(cmd) else LANE_OTHER
        if lane == LANE_SAFETY and not sync:
            self._safety_idle.clear()  # the intake and the other lane hold back meanwhile
            try:
                return self._process_authenticated(cmd, received_ns, stopping, sync, lane)
            finally:
                self._safety_idle.set()
        return self._process_authenticated(cmd, received_ns, stopping, sync, lane)

    def _process_authenticated(self, cmd: MachineCommand, received_ns: int, stopping: bool,
                               sync: bool, lane: str) -> CommandResult | None:  # fmt: skip
        refusal: Refusal | None = None
        with self._state:
            if cmd.command_id in self._recent:
                refusal = Refusal("replayed", f"command_id {cmd.command_id} already seen")
            else:
                bucket = self._buckets.get((cmd.key_id, lane))
                if bucket is None:
                    cfg = self.policy.cfg
                    bucket = self._buckets[(cmd.key_id, lane)] = TokenBucket(
                        cfg.identity_rate_per_s, cfg.identity_burst, received_ns)
                if not bucket.take(received_ns):
                    refusal = Refusal("rate_limited", f"key {cmd.key_id} sent more than "
                                      f"{self.policy.cfg.identity_rate_per_s:g}/s ({lane})")
                else:
                    self._remember(cmd, received_ns)
        if refusal is not None:
            return self._reject(cmd, received_ns, True, refusal, sync)
        try:
            seq = self.audit.first_sight(cmd, received_ns,
                                         received_ns - self.policy.max_age_ns)  # fmt: skip
        except AuditError as exc:
            # no audit row, no command: refuse rather than act unrecorded
            _log.error("command %s: %s", cmd.command_id, exc)
            with self._state:
                self._recent.pop(cmd.command_id, None)
            return self._answer(cmd, "rejected", "audit_unavailable",
                                f"audit_unavailable: {exc}")  # fmt: skip
        if seq is None:
            return self._answer(cmd, "rejected", "replayed",
                                f"replayed: command_id {cmd.command_id} already seen")  # fmt: skip
        if stopping:
            return self._decide(seq, cmd, "rejected", CHECK_STOPPING,
                                f"{CHECK_STOPPING}: the collector stopped before executing it;"
                                " send a new command once it is back")  # fmt: skip
        decided = self.policy.admit(cmd)
        if isinstance(decided, Refusal):
            return self._decide(seq, cmd, "rejected", decided.check, decided.message)
        return self._execute(seq, cmd, decided)

    def _remember(self, cmd: MachineCommand, now_ns: int) -> None:
        """Record ``cmd``'s id in memory (under ``_state``); ids dated before the freshness
        window are forgotten (refused as stale anyway)."""
        self._recent[cmd.command_id] = cmd.t_ns
        if len(self._recent) % 256 == 0:
            cut = now_ns - self.policy.max_age_ns
            self._recent = {k: t for k, t in self._recent.items() if t >= cut}

    def _execute(self, seq: int, cmd: MachineCommand, admitted: Admitted) -> CommandResult:
        target = admitted.target
        names = list(self.policy.variables_to_read(target, cmd))
        raw = self.plc.read(cmd.machine, names, PLC_TIMEOUT_S) if names else {}
        state = {n: PlcReading(v, severity(code) == "good") for n, (v, code) in raw.items()}
        now_ns = self._clock_ns()
        last = self._last_ns.get((cmd.machine, target.variable))
        refusal = self.policy.plc_checks(cmd, admitted, state, now_ns, last)
        if refusal is not None:
            return self._decide(seq, cmd, "rejected", refusal.check, refusal.message)
        out = self.plc.write(cmd.machine, target.variable, admitted.write_value, PLC_TIMEOUT_S)
        if not out.ok:
            return self._decide(seq, cmd, "failed", CHECK_PLC_WRITE,
                                f"{CHECK_PLC_WRITE}: {target.variable}: {out.status}")  # fmt: skip
        self._last_ns[(cmd.machine, target.variable)] = self._clock_ns()
        detail = f"{target.variable} = {out.value!r} (read back)"
        return self._decide(seq, cmd, "executed", "", detail, out.value)

    def _decide(self, seq: int, cmd: MachineCommand, status: str, check: str, message: str,
                read_back: Any = None) -> CommandResult:  # fmt: skip
        try:
            self.audit.decide(seq, status, check, message, self._clock_ns(), read_back)
        except AuditError as exc:  # the pending row stays: the audit still shows the command
            _log.error("command %s: %s", cmd.command_id, exc)
        return self._answer(cmd, status, check, message)

    def _answer_reject(self, cmd: MachineCommand, check: str, message: str) -> None:
        """The answer to a refusal the recorder wrote (counted there already)."""
        self._answer(cmd, "rejected", check, message, counted=True)

    def _answer(self, cmd: MachineCommand, status: str, check: str, message: str,
                counted: bool = False) -> CommandResult:  # fmt: skip
        if status != "rejected":
            self.counters.count(f"commands.{status}")
        elif not counted:
            self.counters.count("commands.rejected")
            self.counters.count(f"commands.rejected.{check}")
        level = logging.INFO if status == "executed" else logging.WARNING
        _log.log(level, "command id=%s machine=%s operator=%s key_id=%s target=%s value=%r "
                 "reason=%r outcome=%s check=%s detail=%r", cmd.command_id, cmd.machine,
                 cmd.operator, cmd.key_id or "-", cmd.target, cmd.value, cmd.reason, status,
                 check or "-", message)  # fmt: skip
        result = CommandResult(site=cmd.site, machine=cmd.machine, command_id=cmd.command_id,
                               t_ns=self._clock_ns(), status=status,  # type: ignore[arg-type]
                               message=message, check=check)  # fmt: skip
        self._publish(result)
        return result


#: Refusals given before the signature was verified (the audit row says unauthenticated).
_UNAUTHENTICATED = frozenset({"wrong_site", "unknown_machine", "unsigned", "unknown_operator",
                              "unknown_key", "bad_signature"})  # fmt: skip


def make_processor(site: SiteConfig, plc: Plc, publish: Callable[[CommandResult], None],
                   clock_ns: Callable[[], int], machines: list[str],
                   counters: Counters | None = None) -> CommandProcessor:  # fmt: skip
    """The processor of a site: its policy, the operators' keys, the audit file."""
    cfg = site.plc.commands
    policy = CommandPolicy(cfg, load_operator_keys(cfg.operators_file), site.name, machines)
    _log.info("plc-collector: commands: %d operator key(s), %d target(s), audit %s, "
              "max_age_s %g", len(policy.keys), len(cfg.targets), audit_path(site),
              cfg.max_age_s)  # fmt: skip
    return CommandProcessor(policy, CommandAudit(audit_path(site)), plc, publish, clock_ns,
                            counters)  # fmt: skip


__all__ = ["NS_PER_S", "CommandProcessor", "audit_path", "make_processor"]
