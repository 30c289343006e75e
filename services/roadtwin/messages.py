"""Every message that travels on the roadtwin bus, as frozen, validated dataclasses.

These classes are the single source of the wire format: ``schemas/<Name>.schema.json`` are
generated from them (``python -m roadtwin.schemas_gen``) and a test fails when they drift.

Conventions
-----------
- Units are in field names: ``*_m`` metres, ``*_m2`` square metres, ``*_deg`` degrees,
  ``*_s`` seconds, ``*_ns`` nanoseconds.
- ``t_ns`` is the source timestamp: the time of the measurement at its source (the blink for
  UWB, the PLC sample time, ...), integer nanoseconds since the Unix epoch, UTC.
- Positions are in the site frame (``[site] frame`` of the site file, "roadway" by default).
- Construction validates every field (type, finiteness, ids, ranges, cross-field rules) and
  raises :class:`roadtwin.errors.InputError` naming ``<schema>.<field>``; numpy scalars and
  arrays are accepted and normalised to plain Python values, so ``to_json`` never fails.
- ``from_json`` is strict: missing, extra or duplicate fields, a wrong JSON type, NaN/Infinity
  or an integer field given as a float are InputErrors. This is how services reject payloads.
- Fields are keyword-only: ``TagFix(site="lab", tag="E", ...)``.
- Lists inside a message are plain lists (the dataclass is frozen, its lists are not: do not
  mutate them; ``to_dict`` returns copies).
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, Self, TypeVar

from roadtwin import keys
from roadtwin.errors import InputError

M = TypeVar("M", bound="Message")

#: Metadata keys a field may carry (read by the validator here and by schemas_gen):
#:   description (str, required), id (bool: a key-chunk id, see keys.validate_id),
#:   minimum (number), min_items / max_items (int), min_length (int).
_META_KEYS = frozenset({"description", "id", "minimum", "min_items", "max_items", "min_length"})

#: Description shared by every ``t_ns`` field.
T_NS_DESCRIPTION = (
    "Source timestamp: time of the measurement at its source, integer nanoseconds since "
    "the Unix epoch (UTC)."
)

Quality = Literal["ok", "degraded", "bad"]
CommandStatus = Literal["executed", "rejected", "failed"]
HealthStatus = Literal["starting", "ok", "degraded", "failed", "stopping"]
PlcValue = float | int | bool | str
CommandValue = float | int | bool


def _f(description: str, *, default_factory: Callable[[], Any] | None = None, **meta: Any) -> Any:
    """A dataclass field carrying its description and validation constraints as metadata."""
    unknown = set(meta) - _META_KEYS
    if unknown:  # a typo in a constraint name must not silently disable it
        raise TypeError(f"unknown field metadata {sorted(unknown)}")
    md = {"description": description, **meta}
    if default_factory is None:
        return field(metadata=md)
    return field(metadata=md, default_factory=default_factory)


def _id(description: str) -> Any:
    """A field holding an id that is also a key chunk (site, tag, machine, anchor...)."""
    return _f(description, id=True)


def _t_ns() -> Any:
    return _f(T_NS_DESCRIPTION, minimum=0)


# --------------------------------------------------------------------------------------------
# Field checkers, built once per class from its type hints.

Checker = Callable[[Any, str], Any]


def _type_name(value: object) -> str:
    return type(value).__name__


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _is_int(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _check_float(value: Any, where: str) -> float:
    if not _is_real(value):
        raise InputError(where, f"expected a number, got {_type_name(value)}")
    out = float(value)
    if not math.isfinite(out):
        raise InputError(where, f"expected a finite number, got {out!r}")
    return out


def _check_int(value: Any, where: str) -> int:
    if not _is_int(value):
        raise InputError(where, f"expected an integer, got {_type_name(value)}")
    return int(value)


def _check_bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise InputError(where, f"expected a boolean, got {_type_name(value)}")
    return value


def _check_str(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise InputError(where, f"expected a string, got {_type_name(value)}")
    return value


_SCALAR_CHECKERS: dict[Any, Checker] = {
    float: _check_float,
    int: _check_int,
    bool: _check_bool,
    str: _check_str,
}


def _union_checker(members: tuple[Any, ...]) -> Checker:
    """Checker of a union of scalars that keeps the JSON type: bool stays bool, int stays int."""
    allowed = set(members)
    if not allowed <= set(_SCALAR_CHECKERS):
        raise TypeError(f"unsupported union {members}")
    names = "/".join(sorted(t.__name__ for t in allowed))

    def check(value: Any, where: str) -> Any:
        if isinstance(value, bool):
            if bool in allowed:
                return value
        elif _is_int(value):
            if int in allowed:
                return int(value)
            if float in allowed:
                return _check_float(value, where)
        elif _is_real(value):
            if float in allowed:
                return _check_float(value, where)
        elif isinstance(value, str) and str in allowed:
            return value
        raise InputError(where, f"expected {names}, got {_type_name(value)}")

    return check


def _literal_checker(options: tuple[Any, ...]) -> Checker:
    def check(value: Any, where: str) -> Any:
        if not isinstance(value, str) or value not in options:
            shown = value if isinstance(value, str) else _type_name(value)
            raise InputError(where, f"expected one of {', '.join(options)}, got {shown!r}")
        return value

    return check


def _as_list(value: Any, where: str) -> list[Any]:
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        value = value.tolist()  # numpy arrays from the numerical code
    if not isinstance(value, (list, tuple)):
        raise InputError(where, f"expected an array, got {_type_name(value)}")
    return list(value)


def _checker_for(hint: Any, meta: Mapping[str, Any]) -> Checker:
    """Build the checker of one field from its type hint and metadata."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    base: Checker
    if hint in _SCALAR_CHECKERS:
        base = _SCALAR_CHECKERS[hint]
    elif origin is Literal:
        base = _literal_checker(args)
    elif origin in (types.UnionType, typing.Union):
        base = _union_checker(args)
    elif origin is list:
        item = _checker_for(args[0], {"id": meta.get("id", False)})
        min_items, max_items = meta.get("min_items"), meta.get("max_items")

        def base(value: Any, where: str) -> list[Any]:
            items = _as_list(value, where)
            if min_items is not None and len(items) < min_items:
                raise InputError(where, f"expected at least {min_items} items, got {len(items)}")
            if max_items is not None and len(items) > max_items:
                raise InputError(where, f"expected at most {max_items} items, got {len(items)}")
            return [item(x, f"{where}[{i}]") for i, x in enumerate(items)]

    elif origin is dict:
        if args[0] is not str:
            raise TypeError(f"dict keys must be str, got {hint}")
        value_check = _checker_for(args[1], {})

        def base(value: Any, where: str) -> dict[str, Any]:
            if not isinstance(value, Mapping):
                raise InputError(where, f"expected an object, got {_type_name(value)}")
            out: dict[str, Any] = {}
            for k, v in value.items():
                if not isinstance(k, str) or not k:
                    raise InputError(where, f"keys must be non-empty strings, got {k!r}")
                out[k] = value_check(v, f"{where}.{k}")
            return out

    else:
        raise TypeError(f"unsupported field type {hint!r}")

    is_id = bool(meta.get("id")) and hint is str
    minimum = meta.get("minimum")
    min_length = meta.get("min_length")
    if not (is_id or minimum is not None or min_length is not None):
        return base

    def constrained(value: Any, where: str) -> Any:
        out = base(value, where)
        if is_id:
            keys.validate_id(out, where)
        if min_length is not None and len(out) < min_length:
            raise InputError(where, f"expected at least {min_length} characters")
        if minimum is not None and out < minimum:
            raise InputError(where, f"expected >= {minimum}, got {out!r}")
        return out

    return constrained


@dataclass(frozen=True)
class FieldSpec:
    """One message field as schemas_gen and the validator see it."""

    name: str
    hint: Any
    metadata: Mapping[str, Any]


_SPECS: dict[type, tuple[FieldSpec, ...]] = {}
_CHECKERS: dict[type, tuple[tuple[str, Checker], ...]] = {}


def message_fields(cls: type[Message]) -> tuple[FieldSpec, ...]:
    """The fields of a message class, in declaration (and wire) order, with resolved hints."""
    specs = _SPECS.get(cls)
    if specs is None:
        hints = typing.get_type_hints(cls)
        specs = tuple(FieldSpec(f.name, hints[f.name], f.metadata) for f in dataclasses.fields(cls))
        _SPECS[cls] = specs
    return specs


def _checkers(cls: type[Message]) -> tuple[tuple[str, Checker], ...]:
    checks = _CHECKERS.get(cls)
    if checks is None:
        checks = tuple((s.name, _checker_for(s.hint, s.metadata)) for s in message_fields(cls))
        _CHECKERS[cls] = checks
    return checks


# --------------------------------------------------------------------------------------------
# Base class and registry.


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a finite number")


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate field {k!r}")
        out[k] = v
    return out


class Message:
    """Base of every bus message. Subclasses are frozen, slotted, keyword-only dataclasses."""

    __slots__ = ()

    #: Schema name, also the schema part of the zenoh encoding ("application/json;<name>").
    SCHEMA_NAME: ClassVar[str]
    #: Incremented on any change of fields, types or constraints.
    SCHEMA_VERSION: ClassVar[int]
    #: Key kind (roadtwin.keys.KINDS) the message is published on.
    KEY_KIND: ClassVar[str]

    def __post_init__(self) -> None:
        name = type(self).SCHEMA_NAME
        for fname, check in _checkers(type(self)):
            value = check(getattr(self, fname), f"{name}.{fname}")
            object.__setattr__(self, fname, value)
        self._check()

    def _check(self) -> None:
        """Cross-field rules of a message (override); raise InputError."""

    def _key_ids(self) -> tuple[str, str]:
        """(id, instance) of the message's key; override where the id field is not obvious."""
        raise NotImplementedError

    def key(self) -> str:
        """The zenoh key this message belongs on, e.g. ``roadtwin/lab/tag/E/fix``."""
        ident, instance = self._key_ids()
        return keys.key_for(self.KEY_KIND, getattr(self, "site"), ident, instance)  # noqa: B009

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict, fields in declaration order (lists and dicts are copies)."""
        out: dict[str, Any] = {}
        for spec in message_fields(type(self)):
            value = getattr(self, spec.name)
            if isinstance(value, list):
                value = list(value)
            elif isinstance(value, dict):
                value = dict(value)
            out[spec.name] = value
        return out

    def to_json(self) -> bytes:
        """Compact UTF-8 JSON, the bus payload."""
        return json.dumps(
            self.to_dict(), separators=(",", ":"), ensure_ascii=False, allow_nan=False
        ).encode("utf-8")

    @classmethod
    def from_dict(cls, data: Any) -> Self:
        """Build from a decoded JSON object; strict (see the module docstring)."""
        name = cls.SCHEMA_NAME
        if not isinstance(data, Mapping):
            raise InputError(name, f"expected a JSON object, got {_type_name(data)}")
        expected = [s.name for s in message_fields(cls)]
        missing = [f for f in expected if f not in data]
        if missing:
            raise InputError(name, f"missing field(s) {', '.join(missing)}")
        extra = sorted(set(data) - set(expected))
        if extra:
            raise InputError(name, f"unknown field(s) {', '.join(map(str, extra))}")
        return cls(**{f: data[f] for f in expected})

    @classmethod
    def from_json(cls, payload: bytes | bytearray | memoryview | str) -> Self:
        """Decode and validate a bus payload; InputError on anything but a valid message."""
        return cls.from_dict(_parse_json(cls.SCHEMA_NAME, payload))

    @classmethod
    def from_json_version(
        cls, payload: bytes | bytearray | memoryview | str, version: int | None
    ) -> Self:
        """Decode a payload written with ``version`` of this schema (an archive's channel says
        which; None: the current one). An older version is upgraded first: every field added
        since with a default gets it (MachineCommand v1: unsigned; CommandResult v1: no check;
        PlcSample v1: no flags), then it is validated as strictly as :meth:`from_json`. No
        field has been removed or changed meaning yet; such a change needs its own step."""
        if version is None or version >= cls.SCHEMA_VERSION:
            return cls.from_json(payload)
        data = _parse_json(cls.SCHEMA_NAME, payload)
        if isinstance(data, dict):
            for f in dataclasses.fields(cls):
                if f.name not in data and f.default_factory is not dataclasses.MISSING:
                    data[f.name] = f.default_factory()
        return cls.from_dict(data)


def _parse_json(name: str, payload: bytes | bytearray | memoryview | str) -> Any:
    """The JSON value of a payload: UTF-8, no NaN / Infinity, no duplicate keys."""
    try:
        text = payload if isinstance(payload, str) else bytes(payload).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(name, f"payload is not UTF-8: {exc}") from None
    try:
        return json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_no_duplicate_keys)
    except ValueError as exc:  # JSONDecodeError is a ValueError, as are our hooks'
        raise InputError(name, f"payload is not valid JSON: {exc}") from None


#: Schema name -> message class.
REGISTRY: dict[str, type[Message]] = {}


def _message(cls: type[M]) -> type[M]:
    """Make ``cls`` a frozen keyword-only dataclass and register it."""
    out = dataclass(frozen=True, slots=True, kw_only=True)(cls)
    if out.SCHEMA_NAME in REGISTRY:
        raise TypeError(f"duplicate schema name {out.SCHEMA_NAME}")
    if keys.SCHEMA_BY_KIND.get(out.KEY_KIND) != out.SCHEMA_NAME:
        raise TypeError(f"{out.SCHEMA_NAME}: key kind {out.KEY_KIND!r} disagrees with keys.py")
    REGISTRY[out.SCHEMA_NAME] = out
    return out


def message_type(schema_name: str) -> type[Message]:
    """Class of a schema name; InputError if unknown."""
    try:
        return REGISTRY[schema_name]
    except KeyError:
        raise InputError("schema", f"unknown message schema {schema_name!r}") from None


def decode(
    schema_name: str, payload: bytes | bytearray | memoryview | str, version: int | None = None
) -> Message:
    """Decode a payload of the named schema (what a generic subscriber does); ``version``: the
    schema version it was written with, when known (archives), see
    :meth:`Message.from_json_version`."""
    return message_type(schema_name).from_json_version(payload, version)


# --------------------------------------------------------------------------------------------
# The messages.


@_message
class TdoaFrame(Message):
    """One blink of one tag as heard by the anchors: range differences to a reference anchor.

    tdoa_m[i] = dist(tag, anchor_b[i]) - dist(tag, anchor_a) (paper eq. 1). A synchronous frame
    lists every other anchor in anchor_b; an asynchronous pair is a frame with one anchor_b.
    anchor_b and tdoa_m have the same length, anchor_a is not in anchor_b, anchor_b has no
    repeats, and rx_count >= 1 + len(anchor_b).
    """

    SCHEMA_NAME: ClassVar[str] = "roadtwin.TdoaFrame"
    SCHEMA_VERSION: ClassVar[int] = 1
    KEY_KIND: ClassVar[str] = keys.KIND_TDOA

    site: str = _id("Site name.")
    tag: str = _id("Tag id.")
    seq: int = _f("Blink sequence number of the tag (wraps as the tag's counter does).", minimum=0)
    t_ns: int = _t_ns()
    anchor_a: str = _id("Reference anchor id.")
    anchor_b: list[str] = _f("Anchor id of each range difference.", id=True, min_items=1)
    tdoa_m: list[float] = _f(
        "Range differences dist(tag, anchor_b[i]) - dist(tag, anchor_a).", min_items=1
    )
    rx_count: int = _f("Number of anchors that heard the blink.", minimum=1)
    source: str = _f("Producer of the frame, e.g. uwb-ingest or sim.", min_length=1)

    def _check(self) -> None:
        name = self.SCHEMA_NAME
        if len(self.anchor_b) != len(self.tdoa_m):
            raise InputError(
                f"{name}.tdoa_m",
                f"has {len(self.tdoa_m)} values for {len(self.anchor_b)} anchors in anchor_b",
            )
        if self.anchor_a in self.anchor_b:
            raise InputError(f"{name}.anchor_b", f"contains the reference anchor {self.anchor_a}")
        if len(set(self.anchor_b)) != len(self.anchor_b):
            raise InputError(f"{name}.anchor_b", "contains an anchor twice")
        if self.rx_count < len(self.anchor_b) + 1:
            raise InputError(
                f"{name}.rx_count",
                f"{self.rx_count} anchors heard but {len(self.anchor_b) + 1} are used",
            )

    def _key_ids(self) -> tuple[str, str]:
        return self.tag, ""


@_message
class TagFix(Message):
    """Position estimate of one tag (locator output), in the site frame.

    cov_m2 is the upper triangle of the 3x3 position covariance, row by row:
    [xx, xy, xz, yy, yz, zz]; its diagonal is non-negative.
    """

    SCHEMA_NAME: ClassVar[str] = "roadtwin.TagFix"
    SCHEMA_VERSION: ClassVar[int] = 1
    KEY_KIND: ClassVar[str] = keys.KIND_FIX

    site: str = _id("Site name.")
    tag: str = _id("Tag id.")
    seq: int = _f("Blink sequence number of the TdoaFrame this fix comes from.", minimum=0)
    t_ns: int = _t_ns()
    x_m: float = _f("Position x in the site frame.")
    y_m: float = _f("Position y in the site frame.")
    z_m: float = _f("Position z in the site frame.")
    cov_m2: list[float] = _f(
        "Position covariance, upper triangle row by row: xx, xy, xz, yy, yz, zz.",
        min_items=6,
        max_items=6,
    )
    solver: str = _f("Snapshot solver used, e.g. chan, taylor, chan-taylor.", min_length=1)
    filter: str = _f("Filter used, e.g. none, kf, mckf.", min_length=1)
    n_anchors: int = _f("Number of anchors used in the fix.", minimum=0)
    residual_m: float = _f("RMS of the TDOA residuals at the estimate.", minimum=0)
    flags: list[str] = _f(
        "Diagnostic flags, e.g. nlos_suspected, gated, no_converge.", default_factory=list
    )

    def _check(self) -> None:
        for i, axis in ((0, "xx"), (3, "yy"), (5, "zz")):
            if self.cov_m2[i] < 0:
                raise InputError(f"{self.SCHEMA_NAME}.cov_m2[{i}]", f"variance {axis} is negative")

    def _key_ids(self) -> tuple[str, str]:
        return self.tag, ""


@_message
class MachinePose(Message):
    """Pose of a machine (pose-fusion output): body-frame origin in the site frame and angles.

    World-from-body rotation R = Rz(heading) * Ry(-pitch) * Rx(roll): heading counter-clockwise
    from +x seen from above, pitch positive nose up, roll positive about +x.

    v2 adds the uncertainty: sigma_m (x, y, z) and sigma_deg (heading, pitch, roll), 1-sigma,
    propagated from the tags' fix covariances through the rigid fit
    (:func:`roadtwin.geometry.pose.pose_covariance`); empty when not known (v1, or a fit
    whose information is singular).

    v3 adds inputs: what the pose was computed from (``uwb``, ``floor``, ``roadway``,
    ``inclinometer``, ``odometry``, ``standstill_plc``, ``standstill_detected``; the machine
    pose filter, :mod:`roadtwin.geometry.machine_filter`); empty for a rigid fit or v1-v2.
    """

    SCHEMA_NAME: ClassVar[str] = "roadtwin.MachinePose"
    SCHEMA_VERSION: ClassVar[int] = 3
    KEY_KIND: ClassVar[str] = keys.KIND_POSE

    site: str = _id("Site name.")
    machine: str = _id("Machine id.")
    t_ns: int = _t_ns()
    x_m: float = _f("Machine centre x in the site frame.")
    y_m: float = _f("Machine centre y in the site frame.")
    z_m: float = _f("Machine centre z in the site frame.")
    heading_deg: float = _f("Heading, counter-clockwise from +x seen from above.")
    pitch_deg: float = _f("Pitch, positive nose up.")
    roll_deg: float = _f("Roll, positive about the body +x axis.")
    fit_rms_m: float = _f("RMS distance between measured and fitted tag positions.", minimum=0)
    tags: list[str] = _f("Tag ids used in the fit.", id=True)
    quality: Quality = _f("Overall quality of the pose.")
    flags: list[str] = _f(
        "Diagnostic flags, e.g. stale_tag, ill_conditioned.", default_factory=list
    )
    sigma_m: list[float] = _f(
        "1-sigma of x, y, z (m) from the tags' covariances through the fit; empty: not known.",
        max_items=3,
        default_factory=list,
    )
    sigma_deg: list[float] = _f(
        "1-sigma of heading, pitch, roll (deg), likewise; empty: not known.",
        max_items=3,
        default_factory=list,
    )
    inputs: list[str] = _f(
        "Inputs the pose used: uwb, floor, roadway, inclinometer, odometry, standstill_plc, "
        "standstill_detected; empty: the tags' fixes only (rigid fit).",
        id=True,
        default_factory=list,
    )

    def _check(self) -> None:
        for name in ("sigma_m", "sigma_deg"):
            values = getattr(self, name)
            if len(values) not in (0, 3):
                raise InputError(f"{self.SCHEMA_NAME}.{name}", "expected 3 values or none")
            if any(v < 0 for v in values):
                raise InputError(f"{self.SCHEMA_NAME}.{name}", "a standard deviation is negative")

    def _key_ids(self) -> tuple[str, str]:
        return self.machine, ""


@_message
class PlcSample(Message):
    """Working data of a machine read from its PLC (plc-collector output).

    t_ns is the OPC UA SourceTimestamp of the values that changed; values holds the latest value
    of every mapped variable. quality is the worst OPC UA status severity over the variables
    (good, uncertain, bad); flags name every variable that is not good
    (``<severity>:<name>:<StatusCodeName>``) and the gap before the first sample after a lost
    connection (``gap_ms:<ms>``).
    """

    SCHEMA_NAME: ClassVar[str] = "roadtwin.PlcSample"
    SCHEMA_VERSION: ClassVar[int] = 2
    KEY_KIND: ClassVar[str] = keys.KIND_PLC

    site: str = _id("Site name.")
    machine: str = _id("Machine id.")
    t_ns: int = _t_ns()
    values: dict[str, PlcValue] = _f(
        "PLC variable name -> value; units are in the variable names (e.g. cutter_current_a)."
    )
    quality: str = _f("Quality of the sample as reported by OPC UA, e.g. good, uncertain, bad.")
    flags: list[str] = _f(
        "Diagnostic flags, e.g. bad:methane_pct:BadSensorFailure, gap_ms:5200.",
        default_factory=list,
    )

    def _key_ids(self) -> tuple[str, str]:
        return self.machine, ""


@_message
class MachineCommand(Message):
    """A request to write one PLC variable, issued by an operator; audited by plc-collector.

    The credential (v2): ``signature`` is the operator's Ed25519 signature (``sig_alg``
    "ed25519", base64) over the canonical encoding of every other field
    (:func:`roadtwin.commands.signing.canonical_bytes`), made with the private key ``key_id``
    names; plc-collector holds the operators' public keys. An unsigned command has empty
    key_id, sig_alg and signature, and is refused.
    """

    SCHEMA_NAME: ClassVar[str] = "roadtwin.MachineCommand"
    SCHEMA_VERSION: ClassVar[int] = 2
    KEY_KIND: ClassVar[str] = keys.KIND_CMD

    site: str = _id("Site name.")
    machine: str = _id("Machine id.")
    command_id: str = _id("Unique command id (e.g. a UUID); the CommandResult repeats it.")
    t_ns: int = _t_ns()
    operator: str = _f(
        "Operator who issued the command (authorised by plc-collector).", min_length=1
    )
    target: str = _f("PLC variable to write.", min_length=1)
    value: CommandValue = _f("Value to write.")
    reason: str = _f("Free-text reason, kept in the audit log.")
    key_id: str = _f("Id of the operator's signing key (empty: unsigned).", default_factory=str)
    sig_alg: str = _f("Signature algorithm: ed25519 (empty: unsigned).", default_factory=str)
    signature: str = _f(
        "Base64 signature over the canonical encoding of all other fields (empty: unsigned).",
        default_factory=str,
    )

    def _key_ids(self) -> tuple[str, str]:
        return self.machine, ""


@_message
class CommandResult(Message):
    """Outcome of a MachineCommand: executed (message gives the value read back), rejected
    (``check`` names the check that refused it) or failed (the OPC UA status)."""

    SCHEMA_NAME: ClassVar[str] = "roadtwin.CommandResult"
    SCHEMA_VERSION: ClassVar[int] = 2
    KEY_KIND: ClassVar[str] = keys.KIND_CMD_RESULT

    site: str = _id("Site name.")
    machine: str = _id("Machine id.")
    command_id: str = _id("Id of the MachineCommand this answers.")
    t_ns: int = _t_ns()
    status: CommandStatus = _f("executed, rejected (not authorised / out of limits) or failed.")
    message: str = _f("Human-readable detail.")
    check: str = _f(
        "The check that refused the command (e.g. bad_signature, out_of_range, "
        "interlock_methane), plc_write when the write failed; empty when executed.",
        default_factory=str,
    )

    def _key_ids(self) -> tuple[str, str]:
        return self.machine, ""


@_message
class Health(Message):
    """Periodic heartbeat of a service instance, with its counters."""

    SCHEMA_NAME: ClassVar[str] = "roadtwin.Health"
    SCHEMA_VERSION: ClassVar[int] = 1
    KEY_KIND: ClassVar[str] = keys.KIND_HEALTH

    site: str = _id("Site name.")
    service: str = _id("Service name, e.g. locator.")
    instance: str = _id("Instance name of the service (e.g. host or tag it serves).")
    t_ns: int = _t_ns()
    status: HealthStatus = _f("Lifecycle status of the instance.")
    uptime_s: float = _f("Time since the instance started.", minimum=0)
    counters: dict[str, int] = _f("Monotonic counters of the instance (name -> count).")
    reason: str = _f(
        "Why the status is not ok, when the service knows (e.g. overloaded: work was shed, "
        "the counter lag_ms says how far behind); empty otherwise.",
        default_factory=str,
    )

    def _key_ids(self) -> tuple[str, str]:
        return self.service, self.instance


#: Every message class, in pipeline order.
ALL_TYPES: tuple[type[Message], ...] = tuple(REGISTRY.values())

#: Timestamp of the examples: 2025-12-13 10:00:00.123456789 UTC (beyond 2**53 on purpose).
EXAMPLE_T_NS = 1_765_620_000_123_456_789


def examples() -> dict[type[Message], Message]:
    """One valid, non-trivial instance of every message type (for docs, tests and tools)."""
    return {
        TdoaFrame: TdoaFrame(
            site="lab",
            tag="E",
            seq=41,
            t_ns=EXAMPLE_T_NS,
            anchor_a="A",
            anchor_b=["B", "C", "D"],
            tdoa_m=[0.25, -1.5, 2.0625],
            rx_count=4,
            source="uwb-ingest",
        ),
        TagFix: TagFix(
            site="lab",
            tag="E",
            seq=41,
            t_ns=EXAMPLE_T_NS,
            x_m=1.25,
            y_m=2.5,
            z_m=0.35,
            cov_m2=[1e-4, 1e-6, 0.0, 2e-4, -1e-6, 9e-4],
            solver="chan-taylor",
            filter="mckf",
            n_anchors=4,
            residual_m=0.012,
            flags=["nlos_suspected"],
        ),
        MachinePose: MachinePose(
            site="lab",
            machine="RH1",
            t_ns=EXAMPLE_T_NS,
            x_m=2.0,
            y_m=1.5,
            z_m=0.0,
            heading_deg=12.5,
            pitch_deg=-1.25,
            roll_deg=0.5,
            fit_rms_m=0.02,
            tags=["E", "F", "G"],
            quality="ok",
            sigma_m=[0.021, 0.024, 0.018],
            sigma_deg=[0.9, 1.1, 1.6],
        ),
        PlcSample: PlcSample(
            site="lab",
            machine="RH1",
            t_ns=EXAMPLE_T_NS,
            values={"cutter_current_a": 101.5, "mode": 2, "running": True, "state": "cutting"},
            quality="uncertain",
            flags=["uncertain:methane_pct:UncertainLastUsableValue"],
        ),
        MachineCommand: MachineCommand(
            site="lab",
            machine="RH1",
            command_id="0f8e2c4a-1b7d-4c55-9d2e-6a1b2c3d4e5f",
            t_ns=EXAMPLE_T_NS,
            operator="zhang.wei",
            target="cutter_speed_setpoint_rpm",
            value=42.0,
            reason="test cut",
            key_id="zhang.wei-3f2a9c1b",
            sig_alg="ed25519",
            signature="q83vEjRWeJq83vEjRWeJq83vEjRWeJq83vEjRWeJq83vEjRWeJq83vEjRWeJq83vEjRWeJq83vEjRWeJq83vEg==",
        ),
        CommandResult: CommandResult(
            site="lab",
            machine="RH1",
            command_id="0f8e2c4a-1b7d-4c55-9d2e-6a1b2c3d4e5f",
            t_ns=EXAMPLE_T_NS,
            status="rejected",
            message="out_of_range: 42.0 above the maximum 40.0",
            check="out_of_range",
        ),
        Health: Health(
            site="lab",
            service="locator",
            instance="E",
            t_ns=EXAMPLE_T_NS,
            status="ok",
            uptime_s=12.5,
            counters={"frames_in": 120, "fixes_out": 118},
        ),
    }
