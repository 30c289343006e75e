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

The canonical encoding (:func:`canonical_bytes`) is what the operator signs: a domain line,
then one ``name:len:utf8-text\\n`` record per field in :data:`SIGNED_FIELDS` order. Numbers
are written in one way whatever their JSON type (40, 40.0 -> ``num:40``; 0.5 -> ``num:0.5``,
Python's shortest round-trip repr), booleans ``bool:true``; a change to any field, the value
type included, breaks the signature.

This module is pure (no I/O but reading the keys file): the clock and the PLC state are
arguments; :mod:`roadtwin.plc.command_service` runs it inside plc-collector.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import hashlib
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from roadtwin import keys
from roadtwin.config import CommandTarget, PlcCommandsConfig
from roadtwin.constants import NS_PER_S
from roadtwin.errors import ConfigError
from roadtwin.messages import MachineCommand

SIG_ALG = "ed25519"
#: First line of the signed bytes: a signature over a command cannot pass for anything else.
DOMAIN = b"roadtwin.MachineCommand.v2\n"
#: Every field but the signature, in the signed order.
SIGNED_FIELDS = ("site", "machine", "command_id", "t_ns", "operator", "target", "value",
                 "reason", "key_id", "sig_alg")  # fmt: skip
#: Integers up to this are exact as floats: 40.0 and 40 encode alike below it.
_EXACT_INT = 2**53

#: The variables the interlocks read (names of the [plc.nodes] map).
ESTOP_VARIABLE = "emergency_stop"
METHANE_VARIABLE = "methane_pct"
FAULT_VARIABLE = "fault_code"
INTERLOCK_VARIABLES = (ESTOP_VARIABLE, METHANE_VARIABLE, FAULT_VARIABLE)

#: Every refusal a check can give, in check order (the Health counters are pre-seeded).
#: (A payload that is not a valid MachineCommand never gets here: the bus refuses and counts
#: it, ``bus.rejected.*``.)
CHECKS = ("wrong_site", "unknown_machine", "unsigned", "unknown_operator",
          "unknown_key", "bad_signature", "stale", "future", "replayed", "unknown_target",
          "not_authorised", "out_of_range", "rate_of_change", "interlock_estop",
          "interlock_methane", "interlock_fault", "interlock_unknown",
          "audit_unavailable", "stopping")  # fmt: skip
#: The check of a command whose PLC write failed (status "failed").
CHECK_PLC_WRITE = "plc_write"
#: The check of a command still queued when the collector stops: answered, never executed.
CHECK_STOPPING = "stopping"


# -------------------------------------------------------------------- canonical encoding


def _number_text(value: float | int) -> str:
    if isinstance(value, int):
        return str(value)
    if value.is_integer() and abs(value) < _EXACT_INT:
        return str(int(value))
    return repr(value)


def _value_text(value: Any) -> str:
    if isinstance(value, bool):
        return "bool:true" if value else "bool:false"
    if isinstance(value, (int, float)):
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError("a command value must be finite")
        return "num:" + _number_text(value)
    raise TypeError(f"unsupported command value {value!r}")


def canonical_bytes(cmd: MachineCommand) -> bytes:
    """The bytes an operator signs: every field of ``cmd`` but ``signature``."""
    out = [DOMAIN]
    for name in SIGNED_FIELDS:
        value = getattr(cmd, name)
        text = _value_text(value) if name == "value" else str(value)
        data = text.encode("utf-8")
        out.append(f"{name}:{len(data)}:".encode("ascii") + data + b"\n")
    return b"".join(out)


def key_id_for(operator: str, public_key: Ed25519PublicKey) -> str:
    """``<operator>-<first 16 hex of sha256(raw public key)>``: readable and bound to the key."""
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return f"{operator}-{hashlib.sha256(raw).hexdigest()[:16]}"


def sign(cmd: MachineCommand, private_key: Ed25519PrivateKey, key_id: str) -> MachineCommand:
    """``cmd`` with key_id, sig_alg and the Ed25519 signature over its canonical bytes."""
    unsigned = dataclasses.replace(cmd, key_id=key_id, sig_alg=SIG_ALG, signature="")
    sig = private_key.sign(canonical_bytes(unsigned))
    return dataclasses.replace(unsigned, signature=base64.b64encode(sig).decode("ascii"))


def verify(cmd: MachineCommand, public_key: Ed25519PublicKey) -> bool:
    """True when ``cmd.signature`` is ``public_key``'s Ed25519 signature of its canonical bytes."""
    if cmd.sig_alg != SIG_ALG:
        return False
    try:
        sig = base64.b64decode(cmd.signature, validate=True)
    except (binascii.Error, ValueError):
        return False
    try:
        public_key.verify(sig, canonical_bytes(cmd))
    except InvalidSignature:
        return False
    return True


# -------------------------------------------------------------------- keys


@dataclass(frozen=True)
class OperatorKey:
    """One line of the operators file: an operator's public key and its id."""

    operator: str
    key_id: str
    public_key: Ed25519PublicKey

    def line(self) -> str:
        raw = self.public_key.public_bytes(serialization.Encoding.Raw,
                                           serialization.PublicFormat.Raw)  # fmt: skip
        return f"{self.operator} {self.key_id} {SIG_ALG} {base64.b64encode(raw).decode('ascii')}"


def generate_key(operator: str, private_path: Path) -> OperatorKey:
    """A new Ed25519 key of ``operator``: the private key to ``private_path`` (PEM, 0600,
    never overwritten), its public half returned (its :meth:`OperatorKey.line` goes into the
    collector's operators file)."""
    keys.validate_id(operator, "operator")
    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())  # fmt: skip
    private_path.parent.mkdir(parents=True, exist_ok=True)
    # O_EXCL: an existing key is never replaced by accident; 0600 from the first byte
    fd = os.open(private_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    pub = key.public_key()
    return OperatorKey(operator, key_id_for(operator, pub), pub)


def load_private_key(path: Path) -> Ed25519PrivateKey:
    """An operator's private key file (PEM); ConfigError when unreadable or not Ed25519."""
    try:
        key = serialization.load_pem_private_key(Path(path).read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise ConfigError(f"{path}: cannot read the private key: {exc}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ConfigError(f"{path}: not an Ed25519 private key")
    return key


def parse_operator_keys(text: str, source: str = "<operators>") -> dict[str, OperatorKey]:
    """key_id -> OperatorKey of an operators file (``OPERATOR KEY_ID ed25519 BASE64`` lines,
    ``#`` comments); ConfigError naming the line on anything else."""
    out: dict[str, OperatorKey] = {}
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 4 or parts[2] != SIG_ALG:
            raise ConfigError(f"{source}:{n}: expected 'OPERATOR KEY_ID {SIG_ALG} BASE64'")
        operator, key_id, _, b64 = parts
        if not keys.is_valid_id(operator):
            raise ConfigError(f"{source}:{n}: invalid operator {operator!r}")
        try:
            pub = Ed25519PublicKey.from_public_bytes(base64.b64decode(b64, validate=True))
        except (binascii.Error, ValueError) as exc:
            raise ConfigError(f"{source}:{n}: bad public key: {exc}") from None
        if key_id in out:
            raise ConfigError(f"{source}:{n}: key id {key_id!r} given twice")
        out[key_id] = OperatorKey(operator, key_id, pub)
    return out


def load_operator_keys(path: str | Path) -> dict[str, OperatorKey]:
    """The operators file of ``[plc.commands] operators_file`` ("" = no operator)."""
    if not path:
        return {}
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the operators file: {exc}") from None
    return parse_operator_keys(text, str(path))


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

    # authentication: no state is touched before it passes
    def authenticate(self, cmd: MachineCommand, now_ns: int) -> Refusal | None:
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

    def variables_to_read(self, target: CommandTarget) -> tuple[str, ...]:
        return (target.variable, *INTERLOCK_VARIABLES)
