"""The command path's checks: who signed a MachineCommand, may they, is it allowed, fresh, safe.

A :class:`~roadtwin.messages.MachineCommand` reaches the PLC only when every check passes, in
this order (the first that fails names the refusal: ``CommandResult.check``, the audit row's
check, the Health counter ``commands.rejected.<check>``):

=====================  ===================================================================
check                  refused when
=====================  ===================================================================
wrong_site             the command names another site
unknown_machine        the command's machine has no PLC at this collector
unsigned               no key_id / sig_alg / signature
unknown_operator       the operator has no key in ``[plc.commands] operators_file``
unknown_key            key_id is not one of that operator's keys (the ``operator`` field
                       alone proves nothing: the key must belong to that operator)
bad_signature          unsupported sig_alg, undecodable or wrong signature (forged/altered)
stale / future         ``|now - t_ns| > max_age_s`` (past / future)
rate_limited           the key sent more than ``identity_rate_per_s`` (burst
                       ``identity_burst``) commands of this lane (safety / other)
replayed               command_id already seen (kept across restarts in the audit file)
unknown_target         the target is not on the machine's command list
not_authorised         no role of the operator grants the target, or not on that machine
out_of_range           wrong type, outside [min, max], or not one of a bool's ``values``
rate_of_change         the change from the PLC's current value exceeds max_rate_per_s x dt
interlock_estop        a moving command while the emergency stop is set
interlock_methane      a moving command while methane_pct > methane_limit_pct
interlock_fault        a moving command while fault_code != 0
interlock_unknown      a moving command while an interlock variable cannot be read (good)
=====================  ===================================================================

"Moving" is the target's ``moves_above`` / ``moves_if``; a stop and a fault acknowledgement
are never interlocked. The authentication checks come first so that an unauthenticated
command leaves no trace but its audit row (its command_id is not recorded: nobody can burn an
operator's ids); an authenticated, fresh command's id is recorded before the other checks, so
one signed command gets exactly one decision (an interlocked command replayed after the
interlock clears is refused as replayed, not executed).

The canonical encoding (:func:`canonical_bytes`), key ids, signing and the operators' keys
file live in the neutral :mod:`roadtwin.commands.signing` (twin-store checks signatures too)
and are re-exported here.

This module is pure (no I/O but reading the keys file): the clock and the PLC state are
arguments; :mod:`roadtwin.plc.command_service` runs it inside plc-collector.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

# the signing half: a neutral module (twin-store checks signatures too), re-exported here
from roadtwin.commands.signing import (  # noqa: F401
    DOMAIN,
    SIG_ALG,
    SIGNED_FIELDS,
    OperatorKey,
    canonical_bytes,
    generate_key,
    key_id_for,
    load_operator_keys,
    load_private_key,
    parse_operator_keys,
    sign,
    verify,
)
from roadtwin.config import CommandTarget, PlcCommandsConfig
from roadtwin.constants import NS_PER_S
from roadtwin.messages import MachineCommand

#: The variables the interlocks read (names of the [plc.nodes] map).
ESTOP_VARIABLE = "emergency_stop"
METHANE_VARIABLE = "methane_pct"
FAULT_VARIABLE = "fault_code"
INTERLOCK_VARIABLES = (ESTOP_VARIABLE, METHANE_VARIABLE, FAULT_VARIABLE)

#: Every refusal a check can give, in check order (the Health counters are pre-seeded).
#: (A payload that is not a valid MachineCommand never gets here: the bus refuses and counts
#: it, ``bus.rejected.*``.)
CHECKS = ("wrong_site", "unknown_machine", "unsigned", "unknown_operator",
          "unknown_key", "bad_signature", "stale", "future", "rate_limited", "replayed", "unknown_target",
          "not_authorised", "out_of_range", "rate_of_change", "interlock_estop",
          "interlock_methane", "interlock_fault", "interlock_unknown",
          "audit_unavailable", "stopping")  # fmt: skip
#: The check of a command whose PLC write failed (status "failed").
CHECK_PLC_WRITE = "plc_write"
#: The check of a command still queued when the collector stops: answered, never executed.
CHECK_STOPPING = "stopping"


# -------------------------------------------------------------------- checks


@dataclass(frozen=True)
class Refusal:
    """A failed check: its name (:data:`CHECKS`) and what was wrong."""

    check: str
    detail: str

    @property
    def message(self) -> str:
        return f"{self.check}: {self.detail}"


@dataclass(frozen=True)
class Admitted:
    """A command that passed every check not needing the PLC: its target and the value to
    write (inverted for an inverting bool target)."""

    target: CommandTarget
    write_value: bool | int | float


@dataclass(frozen=True)
class PlcReading:
    """A variable read from the PLC just before the decision: value and OPC UA status."""

    value: Any
    good: bool


class CommandPolicy:
    """The site's [plc.commands] and the operators' keys; the checks as methods (no I/O)."""

    def __init__(self, cfg: PlcCommandsConfig, operator_keys: Mapping[str, OperatorKey],
                 site: str, machines: Iterable[str]) -> None:  # fmt: skip
        self.cfg = cfg
        self.keys = dict(operator_keys)
        self.site = site
        self.machines = frozenset(machines)
        self._operators_with_keys = frozenset(k.operator for k in self.keys.values())
        self.max_age_ns = int(cfg.max_age_s * NS_PER_S)

    def operators_with_keys(self) -> frozenset[str]:
        return self._operators_with_keys

    # authentication: no state is touched before it passes
    def screen(self, cmd: MachineCommand) -> Refusal | None:
        """The authentication checks that need no cryptography (dictionary look-ups, a few
        microseconds): what a flood of unsigned or unknown-key commands fails, on the bus
        callback, before anything is queued."""
        if cmd.site != self.site:
            return Refusal("wrong_site", f"command for site {cmd.site!r}, this is {self.site!r}")
        if cmd.machine not in self.machines:
            return Refusal("unknown_machine", f"no PLC for machine {cmd.machine!r} here")
        if not (cmd.key_id or cmd.sig_alg or cmd.signature):
            return Refusal("unsigned", "the command carries no signature")
        if cmd.operator not in self._operators_with_keys:
            return Refusal("unknown_operator", f"no key for operator {cmd.operator!r}")
        key = self.keys.get(cmd.key_id)
        if key is None or key.operator != cmd.operator:
            return Refusal("unknown_key",
                           f"key {cmd.key_id!r} is not a key of operator {cmd.operator!r}")
        if cmd.sig_alg != SIG_ALG:
            return Refusal("bad_signature", f"unsupported sig_alg {cmd.sig_alg!r}")
        return None

    def authenticate(self, cmd: MachineCommand, now_ns: int) -> Refusal | None:
        """:meth:`screen`, the signature (Ed25519, a few hundred microseconds), freshness."""
        refusal = self.screen(cmd)
        if refusal is not None:
            return refusal
        key = self.keys[cmd.key_id]
        if not verify(cmd, key.public_key):
            return Refusal("bad_signature", f"signature does not verify with key {cmd.key_id}")
        age_ns = now_ns - cmd.t_ns
        if age_ns > self.max_age_ns:
            return Refusal("stale", f"issued {age_ns / NS_PER_S:.3f} s ago "
                           f"(max_age_s {self.cfg.max_age_s:g})")  # fmt: skip
        if -age_ns > self.max_age_ns:
            return Refusal("future", f"dated {-age_ns / NS_PER_S:.3f} s ahead "
                           f"(max_age_s {self.cfg.max_age_s:g})")  # fmt: skip
        return None

    def is_safety(self, cmd: MachineCommand) -> bool:
        """Does ``cmd`` ask for a stop: its target is one of ``safety_targets``, or it sets a
        numeric target to a value that does not move the machine (a speed to 0)? Such
        commands take the safety lane of the collector."""
        if cmd.target in self.cfg.safety_targets:
            return True
        target = self.cfg.targets.get(cmd.target)
        if target is None or target.type == "bool" or target.moves_above is None:
            return False
        v = cmd.value
        return (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                and v <= target.moves_above)  # fmt: skip

    def admit(self, cmd: MachineCommand) -> Admitted | Refusal:
        """Target on the machine's list, operator authorised, value in range (after the id
        was recorded)."""
        known = cmd.target in self.cfg.targets
        if not known or cmd.target not in self.cfg.machine_targets(cmd.machine):
            return Refusal("unknown_target", f"{cmd.target!r} is not a command of {cmd.machine}")
        target = self.cfg.targets[cmd.target]
        grant = self.cfg.operators.get(cmd.operator)
        if grant is None:
            return Refusal("not_authorised", f"operator {cmd.operator!r} has no role")
        if "*" not in grant.machines and cmd.machine not in grant.machines:
            return Refusal("not_authorised", f"operator {cmd.operator!r} may not command "
                           f"machine {cmd.machine}")  # fmt: skip
        granted = {t for role in grant.roles for t in self.cfg.roles.get(role, ())}
        if "*" not in granted and cmd.target not in granted:
            return Refusal("not_authorised", f"no role of {cmd.operator!r} "
                           f"({', '.join(grant.roles) or 'none'}) grants {cmd.target}")  # fmt: skip
        return self._in_range(cmd, target)

    def _in_range(self, cmd: MachineCommand, target: CommandTarget) -> Admitted | Refusal:
        v = cmd.value
        if target.type == "bool":
            if not isinstance(v, bool):
                return Refusal("out_of_range", f"{cmd.target} takes true/false, got {v!r}")
            if v not in target.values:
                return Refusal("out_of_range", f"{cmd.target} takes {list(target.values)}, "
                               f"got {v!r}")  # fmt: skip
            return Admitted(target, (not v) if target.invert else v)
        if isinstance(v, bool):
            return Refusal("out_of_range", f"{cmd.target} takes a number, got {v!r}")
        if target.type == "int" and float(v) != int(v):
            return Refusal("out_of_range", f"{cmd.target} takes an integer, got {v!r}")
        if v < target.min:
            return Refusal("out_of_range", f"{v!r} below the minimum {target.min!r}")
        if v > target.max:
            return Refusal("out_of_range", f"{v!r} above the maximum {target.max!r}")
        return Admitted(target, int(v) if target.type == "int" else float(v))

    def moves(self, cmd: MachineCommand, target: CommandTarget) -> bool:
        """Would the command move the machine (so the interlocks apply)?"""
        if target.type == "bool":
            return target.moves_if is not None and cmd.value == target.moves_if
        return target.moves_above is not None and float(cmd.value) > target.moves_above

    def plc_checks(self, cmd: MachineCommand, admitted: Admitted,
                   state: Mapping[str, PlcReading], now_ns: int,
                   last_accepted_ns: int | None) -> Refusal | None:  # fmt: skip
        """Rate of change and interlocks, on the PLC state read just now."""
        target = admitted.target
        if target.type != "bool" and target.max_rate_per_s > 0:
            cur = state.get(target.variable)
            if cur is None or not cur.good or isinstance(cur.value, bool) or cur.value is None:
                return Refusal("rate_of_change", f"current {target.variable} unknown")
            window_s = self.cfg.rate_window_s
            if last_accepted_ns is not None:
                window_s = min(window_s, max(0.0, (now_ns - last_accepted_ns) / NS_PER_S))
            allowed = target.max_rate_per_s * window_s
            step = abs(float(admitted.write_value) - float(cur.value))
            if step > allowed + 1e-9 * max(1.0, abs(float(cur.value))):
                return Refusal("rate_of_change", f"change {step:g} from {cur.value!r} exceeds "
                               f"{target.max_rate_per_s:g}/s x {window_s:.3f} s = {allowed:g}")
        if not self.moves(cmd, target):
            return None  # a stop / an acknowledgement is never blocked by an interlock
        readings = {n: state.get(n) for n in INTERLOCK_VARIABLES}
        for name, r in readings.items():
            if r is None or not r.good or r.value is None:
                return Refusal("interlock_unknown", f"{name} cannot be read")
        estop, methane, fault = (r.value for r in readings.values() if r is not None)
        if estop:
            return Refusal("interlock_estop", "emergency stop is set")
        if float(methane) > self.cfg.methane_limit_pct:
            return Refusal("interlock_methane", f"methane {float(methane):g} % above the limit "
                           f"{self.cfg.methane_limit_pct:g} %")  # fmt: skip
        if int(fault) != 0:
            return Refusal("interlock_fault", f"PLC fault code {int(fault)}")
        return None

    def variables_to_read(self, target: CommandTarget,
                          cmd: MachineCommand | None = None) -> tuple[str, ...]:  # fmt: skip
        """What :meth:`plc_checks` needs read from the PLC for ``cmd``: nothing for a command
        that does not move the machine and has no rate limit (a stop, an acknowledgement:
        one round trip to the PLC fewer on the safety lane)."""
        if cmd is not None and not self.moves(cmd, target) \
                and (target.type == "bool" or target.max_rate_per_s <= 0):  # fmt: skip
            return ()
        return (target.variable, *INTERLOCK_VARIABLES)
