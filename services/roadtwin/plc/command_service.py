"""plc-collector's command path: MachineCommand from the bus -> checks -> PLC -> CommandResult.

:class:`CommandProcessor` takes the commands the collector's subscription queued (one at a
time, in arrival order, on its own thread: a slow PLC write never holds up the bus nor the
samples) and for each one:

1. authenticates it (:meth:`CommandPolicy.authenticate`); a refusal is audited and answered;
2. records its id and a ``pending`` audit row in one transaction (``replayed`` if seen);
3. checks target, authorisation and range (:meth:`CommandPolicy.admit`);
4. reads the target and interlock variables from the PLC now and checks rate of change and
   interlocks (:meth:`CommandPolicy.plc_checks`);
5. writes the node, reads it back: ``executed`` with the value read back, or ``failed`` with
   the OPC UA status (check ``plc_write``);
6. updates the audit row, logs one structured line, publishes the CommandResult.

Nothing reaches the PLC unless its audit row is committed first (see :mod:`roadtwin.plc.audit`).
Health counters: ``commands.received``, ``commands.executed``, ``commands.failed``,
``commands.dropped`` (queue full), ``commands.rejected`` and ``commands.rejected.<check>``
for every check.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from roadtwin.config import SiteConfig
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
from roadtwin.services import STOP_POLL_S, Counters, Inbox

_log = logging.getLogger(__name__)

#: Longest wait for one PLC read or write of the command path (s).
PLC_TIMEOUT_S = 10.0
#: Commands queued at most; more are dropped (``commands.dropped``), unanswered.
INBOX_SIZE = 1000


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
            "commands.rejected",
            *(f"commands.rejected.{c}" for c in CHECKS))  # fmt: skip


class CommandProcessor:
    """The command path of one collector; :meth:`handle` decides one command."""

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
        # bounded: a flood of (unauthenticated) commands is dropped and counted, not queued
        # until the disk fills with their audit rows
        self.inbox: Inbox[MachineCommand] = Inbox(INBOX_SIZE,
                                                  lambda: self.counters.count("commands.dropped"))
        #: (machine, variable) -> collector time of the last executed command on it.
        self._last_ns: dict[tuple[str, str], int] = {}

    def run(self, stop: threading.Event) -> None:
        """Handle queued commands until ``stop`` (a thread of the collector's worker)."""
        while not stop.is_set():
            for cmd in self.inbox.take(STOP_POLL_S):
                self.handle(cmd)
        # what is still queued is answered and audited, not executed and not left unanswered:
        # an operator waiting on a result learns that it was not carried out
        for cmd in self.inbox.drain():
            self.handle(cmd, stopping=True)

    def handle(self, cmd: MachineCommand, stopping: bool = False) -> CommandResult:
        """Authenticate, audit, check and execute ``cmd``; with ``stopping`` it is refused
        (check "stopping") once authenticated and audited."""
        received_ns = self._clock_ns()
        self.counters.count("commands.received")
        refusal = self.policy.authenticate(cmd, received_ns)
        if refusal is not None:
            try:
                self.audit.refused(cmd, received_ns, refusal.check not in _UNAUTHENTICATED,
                                   refusal.check, refusal.detail)  # fmt: skip
            except AuditError as exc:
                _log.error("command %s: %s", cmd.command_id, exc)
            return self._answer(cmd, "rejected", refusal.check, refusal.message)
        try:
            seq = self.audit.first_sight(cmd, received_ns,
                                         received_ns - self.policy.max_age_ns)  # fmt: skip
        except AuditError as exc:
            # no audit row, no command: refuse rather than act unrecorded
            _log.error("command %s: %s", cmd.command_id, exc)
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

    def _execute(self, seq: int, cmd: MachineCommand, admitted: Admitted) -> CommandResult:
        target = admitted.target
        names = list(self.policy.variables_to_read(target))
        raw = self.plc.read(cmd.machine, names, PLC_TIMEOUT_S)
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

    def _answer(self, cmd: MachineCommand, status: str, check: str, message: str) -> CommandResult:
        if status == "rejected":
            self.counters.count("commands.rejected")
            self.counters.count(f"commands.rejected.{check}")
        else:
            self.counters.count(f"commands.{status}")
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
