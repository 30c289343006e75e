"""How a MachineCommand is signed and verified: the canonical encoding, key ids, the
operators' keys file. A neutral module (no service): plc-collector checks commands with it
(:mod:`roadtwin.plc.commands` re-exports it), the operator's tools and the twin view sign
with it, twin-store marks which stored commands authenticated (issue 22).

The canonical encoding (:func:`canonical_bytes`) is what the operator signs: a domain line,
then one ``name:len:utf8-text\\n`` record per field in :data:`SIGNED_FIELDS` order. Numbers
are written in one way whatever their JSON type (40, 40.0 -> ``num:40``; 0.5 -> ``num:0.5``,
Python's shortest round-trip repr), booleans ``bool:true``; a change to any field, the value
type included, breaks the signature (docs/commands.md).
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from roadtwin import keys
from roadtwin.errors import ConfigError
from roadtwin.messages import MachineCommand
from roadtwin.security.passwords import write_secret
from roadtwin.security.pki import key_pem

SIG_ALG = "ed25519"
#: First line of the signed bytes: a signature over a command cannot pass for anything else.
DOMAIN = b"roadtwin.MachineCommand.v2\n"
#: Every field but the signature, in the signed order.
SIGNED_FIELDS = ("site", "machine", "command_id", "t_ns", "operator", "target", "value",
                 "reason", "key_id", "sig_alg")  # fmt: skip
#: Integers up to this are exact as floats: 40.0 and 40 encode alike below it.
_EXACT_INT = 2**53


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
    # exclusive: an existing key is never replaced by accident
    write_secret(private_path, key_pem(key), exclusive=True)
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
