"""Message -> database row mapping (pure: no I/O, no clock).

A message is recognised by its ``SCHEMA_NAME`` (``"roadtwin.TagFix"``) or, failing that, its class
name, and read by attribute; so this module needs only the field names of messages_spec, not the
classes. Every value is checked here, before it reaches a database: a bad message raises
:class:`~roadtwin.errors.InputError` (the store counts it as rejected), it never becomes a poison
row that fails a whole batch again and again.

``TdoaFrame`` is not stored (:data:`NOT_STORED`): raw blinks are the highest-rate stream (tags x
blink rate) and are kept losslessly in the MCAP archive; MySQL holds the derived series that
dashboards query.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from roadtwin.errors import InputError
from roadtwin.store.common import t_utc_text

#: Widest id the schema stores (VARCHAR(64) in schemas/sql/mysql/0001_init.sql).
ID_MAX_CHARS = 64
#: Short enumerations and names (solver, filter, quality, status): VARCHAR(16..32).
NAME_MAX_CHARS = 16
LABEL_MAX_CHARS = 32
TARGET_MAX_CHARS = 128
#: A bus key expression (bus_gap.key_expr: VARCHAR(255)).
KEY_MAX_CHARS = 255
#: Free text and JSON lists kept in VARCHAR(1024).
TEXT_MAX_CHARS = 1024
#: JSON dicts kept in TEXT (65 535 bytes; 4 bytes per utf8mb4 char worst case).
BLOB_MAX_CHARS = 16_000
#: Largest t_ns accepted: year 2262 (int64 ns overflow), as a sanity bound.
T_NS_MAX = 2**63 - 1

@dataclass(frozen=True)
class TableSpec:
    """A table the store writes: column order, key columns and its conflict policy.

    ``policy`` is ``"ignore"`` (a row with an existing key is a duplicate; time series and audit)
    or ``"latest"`` (replace the row when the new ``t_ns`` is not older; health).
    """

    name: str
    columns: tuple[str, ...]
    key: tuple[str, ...]
    policy: str = "ignore"


#: machine_pose's uncertainty columns (migration 0006), in MachinePose v2's order.
POSE_SIGMA_COLUMNS = ("sigma_x_m", "sigma_y_m", "sigma_z_m",
                      "sigma_heading_deg", "sigma_pitch_deg", "sigma_roll_deg")  # fmt: skip

TABLES: dict[str, TableSpec] = {
    t.name: t
    for t in (
        TableSpec(
            "tag_fix",
            (
                "site", "tag", "t_ns", "t_utc", "seq", "x_m", "y_m", "z_m",
                "cov_xx_m2", "cov_xy_m2", "cov_xz_m2", "cov_yy_m2", "cov_yz_m2", "cov_zz_m2",
                "solver", "filter_name", "n_anchors", "residual_m", "flags_json",
            ),
            ("site", "tag", "t_ns"),
        ),
        TableSpec(
            "machine_pose",
            (
                "site", "machine", "t_ns", "t_utc", "x_m", "y_m", "z_m",
                "heading_deg", "pitch_deg", "roll_deg", "fit_rms_m", "tags_json", "quality",
                "flags_json", *POSE_SIGMA_COLUMNS, "inputs_json",
            ),
            ("site", "machine", "t_ns"),
        ),
        TableSpec(
            "plc_sample",
            ("site", "machine", "t_ns", "t_utc", "values_json", "quality", "flags_json"),
            ("site", "machine", "t_ns"),
        ),
        TableSpec(
            "machine_command",
            (
                "command_id", "site", "machine", "t_ns", "t_utc", "operator", "target",
                "value_json", "reason", "authenticated", "outcome",
            ),
            ("command_id",),
        ),
        TableSpec(
            "command_result",
            ("command_id", "t_ns", "site", "machine", "t_utc", "status", "message", "check_name"),
            ("command_id", "t_ns"),
        ),
        TableSpec(
            "bus_gap",
            ("site", "service", "instance", "key_expr", "t_ns", "t_utc", "samples"),
            ("site", "service", "instance", "key_expr", "t_ns"),
        ),
        TableSpec(
            "health",
            (
                "site", "service", "instance", "t_ns", "t_utc", "status", "uptime_s",
                "counters_json",
            ),
            ("site", "service", "instance"),
            policy="latest",
        ),
    )
}  # fmt: skip

#: Tables partitioned by day on t_ns in MySQL (retention applies to them only).
TIME_SERIES_TABLES = ("tag_fix", "machine_pose", "plc_sample")

#: Message types deliberately not stored (see the module docstring).
NOT_STORED = frozenset({"TdoaFrame"})

Row = dict[str, object]


def type_name(msg: object) -> str:
    """``"TagFix"`` for a roadtwin.TagFix message (schema name, else class name)."""
    schema = getattr(type(msg), "SCHEMA_NAME", None)
    if isinstance(schema, str) and schema:
        return schema.rsplit(".", 1)[-1]
    return type(msg).__name__


def _get(msg: object, field: str, what: str) -> object:
    if not hasattr(msg, field):
        raise InputError(what, f"missing field {field!r}")
    return getattr(msg, field)


def _text(msg: object, field: str, what: str, max_chars: int, *, empty_ok: bool = False) -> str:
    v = _get(msg, field, what)
    if not isinstance(v, str):
        raise InputError(f"{what}.{field}", f"expected a string, got {type(v).__name__}")
    if not v and not empty_ok:
        raise InputError(f"{what}.{field}", "is empty")
    if len(v) > max_chars:
        raise InputError(f"{what}.{field}", f"longer than {max_chars} characters")
    return v


def _int(msg: object, field: str, what: str, lo: int = 0, hi: int = T_NS_MAX) -> int:
    v = _get(msg, field, what)
    if isinstance(v, bool) or not isinstance(v, int):
        raise InputError(f"{what}.{field}", f"expected an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise InputError(f"{what}.{field}", f"{v} outside [{lo}, {hi}]")
    return v


def _finite(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(where, f"expected a number, got {type(value).__name__}")
    f = float(value)
    if not math.isfinite(f):
        raise InputError(where, f"non-finite value {f!r}")
    return f


def _float(msg: object, field: str, what: str) -> float:
    """A required measurement: must be finite."""
    return _finite(_get(msg, field, what), f"{what}.{field}")


def _quality_float(value: object, where: str) -> float | None:
    """A quality figure (residual, covariance): NaN/inf mean "not available" and become NULL."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(where, f"expected a number, got {type(value).__name__}")
    f = float(value)
    return f if math.isfinite(f) else None


def _json(value: object, where: str, max_chars: int) -> str:
    # Compact, key-sorted JSON: a replayed message gives byte-identical text.
    try:
        text = json.dumps(value, separators=(",", ":"), sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise InputError(where, f"not JSON-serialisable: {exc}") from None
    if len(text) > max_chars:
        raise InputError(where, f"JSON longer than {max_chars} characters")
    return text


def _str_list(msg: object, field: str, what: str) -> str:
    v = _get(msg, field, what)
    if not isinstance(v, list | tuple) or not all(isinstance(s, str) for s in v):
        raise InputError(f"{what}.{field}", "expected a list of strings")
    return _json(list(v), f"{what}.{field}", TEXT_MAX_CHARS)


def _head(msg: object, what: str, entity: str) -> Row:
    """site, <entity>, t_ns, t_utc: the common identity of a time-stamped message."""
    t_ns = _int(msg, "t_ns", what)
    return {
        "site": _text(msg, "site", what, ID_MAX_CHARS),
        entity: _text(msg, entity, what, ID_MAX_CHARS),
        "t_ns": t_ns,
        "t_utc": t_utc_text(t_ns),
    }


def _tag_fix(msg: object) -> Row:
    what = "TagFix"
    row = _head(msg, what, "tag")
    row["seq"] = _int(msg, "seq", what, lo=-(2**63), hi=2**63 - 1)
    for f in ("x_m", "y_m", "z_m"):
        row[f] = _float(msg, f, what)
    cov = _get(msg, "cov_m2", what)
    if not isinstance(cov, list | tuple) or len(cov) != 6:
        raise InputError(f"{what}.cov_m2", "expected 6 numbers (xx, xy, xz, yy, yz, zz)")
    for name, v in zip(("xx", "xy", "xz", "yy", "yz", "zz"), cov, strict=True):
        row[f"cov_{name}_m2"] = _quality_float(v, f"{what}.cov_m2")
    row["solver"] = _text(msg, "solver", what, LABEL_MAX_CHARS, empty_ok=True)
    row["filter_name"] = _text(msg, "filter", what, LABEL_MAX_CHARS, empty_ok=True)
    row["n_anchors"] = _int(msg, "n_anchors", what, hi=2**31 - 1)
    row["residual_m"] = _quality_float(_get(msg, "residual_m", what), f"{what}.residual_m")
    row["flags_json"] = _str_list(msg, "flags", what)
    return row


def _machine_pose(msg: object) -> Row:
    what = "MachinePose"
    row = _head(msg, what, "machine")
    for f in ("x_m", "y_m", "z_m", "heading_deg", "pitch_deg", "roll_deg"):
        row[f] = _float(msg, f, what)
    row["fit_rms_m"] = _quality_float(_get(msg, "fit_rms_m", what), f"{what}.fit_rms_m")
    row["tags_json"] = _str_list(msg, "tags", what)
    row["quality"] = _text(msg, "quality", what, NAME_MAX_CHARS)
    row["flags_json"] = _str_list(msg, "flags", what)
    # v2: the 1-sigma of (x, y, z) and (heading, pitch, roll); NULL when not known
    sigmas = [*(getattr(msg, "sigma_m", None) or [None] * 3),
              *(getattr(msg, "sigma_deg", None) or [None] * 3)]  # fmt: skip
    for col, v in zip(POSE_SIGMA_COLUMNS, sigmas, strict=True):
        row[col] = None if v is None else _quality_float(v, f"{what}.{col}")
    # v3: the inputs of the pose filter (migration 0010); NULL for older poses
    inputs = getattr(msg, "inputs", None)
    row["inputs_json"] = _str_list(msg, "inputs", what) if inputs is not None else None
    return row


def _plc_sample(msg: object) -> Row:
    what = "PlcSample"
    row = _head(msg, what, "machine")
    values = _get(msg, "values", what)
    if not isinstance(values, Mapping) or not all(isinstance(k, str) for k in values):
        raise InputError(f"{what}.values", "expected a dict with string keys")
    for k, v in values.items():
        if isinstance(v, float) and not math.isfinite(v):
            raise InputError(f"{what}.values.{k}", f"non-finite value {v!r}")
        if not isinstance(v, bool | int | float | str):
            raise InputError(f"{what}.values.{k}", f"unsupported type {type(v).__name__}")
    row["values_json"] = _json(dict(values), f"{what}.values", BLOB_MAX_CHARS)
    row["quality"] = _text(msg, "quality", what, LABEL_MAX_CHARS)
    row["flags_json"] = _str_list(msg, "flags", what)
    return row


def _machine_command(msg: object) -> Row:
    what = "MachineCommand"
    head = _head(msg, what, "machine")
    return {
        "command_id": _text(msg, "command_id", what, ID_MAX_CHARS),
        **head,
        "operator": _text(msg, "operator", what, ID_MAX_CHARS),
        "target": _text(msg, "target", what, TARGET_MAX_CHARS),
        "value_json": _json(_get(msg, "value", what), f"{what}.value", TEXT_MAX_CHARS),
        "reason": _text(msg, "reason", what, TEXT_MAX_CHARS, empty_ok=True),
        **command_authentication(msg),
    }


#: Checks a MachineCommand's signature with the operators' keys: True / False, or None when
#: it cannot tell (twin-store's, from [plc.commands] operators_file).
CommandVerifier = Callable[[object], "bool | None"]


def command_authentication(msg: object, verifier: CommandVerifier | None = None) -> Row:
    """``authenticated`` (1, 0, None = not known) and ``outcome`` of a MachineCommand as the
    store can tell: unsigned is 0; a signature is checked by ``verifier`` when there is one.
    A command that does not authenticate is always refused by plc-collector: 'rejected'."""
    signed = bool(getattr(msg, "signature", "") or getattr(msg, "key_id", ""))
    ok: bool | None = False
    if signed:
        ok = verifier(msg) if verifier is not None else None
    if ok is None:
        return {"authenticated": None, "outcome": None}
    return {"authenticated": int(ok), "outcome": None if ok else "rejected"}


def _command_result(msg: object) -> Row:
    what = "CommandResult"
    head = _head(msg, what, "machine")
    return {
        "command_id": _text(msg, "command_id", what, ID_MAX_CHARS),
        **head,
        "status": _text(msg, "status", what, NAME_MAX_CHARS),
        "message": _text(msg, "message", what, TEXT_MAX_CHARS, empty_ok=True),
        "check_name": str(getattr(msg, "check", "") or "")[:ID_MAX_CHARS],
    }


def _health(msg: object) -> Row:
    what = "Health"
    t_ns = _int(msg, "t_ns", what)
    counters = _get(msg, "counters", what)
    if not isinstance(counters, Mapping):
        raise InputError(f"{what}.counters", "expected a dict")
    return {
        "site": _text(msg, "site", what, ID_MAX_CHARS),
        "service": _text(msg, "service", what, ID_MAX_CHARS),
        "instance": _text(msg, "instance", what, ID_MAX_CHARS),
        "t_ns": t_ns,
        "t_utc": t_utc_text(t_ns),
        "status": _text(msg, "status", what, LABEL_MAX_CHARS),
        "uptime_s": _float(msg, "uptime_s", what),
        "counters_json": _json(dict(counters), f"{what}.counters", BLOB_MAX_CHARS),
    }


def _bus_gap(msg: object) -> Row:
    what = "BusGap"
    t_ns = _int(msg, "t_ns", what)
    return {
        "site": _text(msg, "site", what, ID_MAX_CHARS),
        "service": _text(msg, "service", what, ID_MAX_CHARS),
        "instance": _text(msg, "instance", what, ID_MAX_CHARS),
        "key_expr": _text(msg, "key_expr", what, KEY_MAX_CHARS),
        "t_ns": t_ns,
        "t_utc": t_utc_text(t_ns),
        "samples": _int(msg, "samples", what, 1),
    }


_MAPPERS = {
    "TagFix": ("tag_fix", _tag_fix),
    "MachinePose": ("machine_pose", _machine_pose),
    "PlcSample": ("plc_sample", _plc_sample),
    "MachineCommand": ("machine_command", _machine_command),
    "CommandResult": ("command_result", _command_result),
    "Health": ("health", _health),
    "BusGap": ("bus_gap", _bus_gap),
}


def to_row(msg: object, command_verifier: CommandVerifier | None = None) -> tuple[str, Row] | None:
    """``(table, row)`` of a message; ``None`` for a type in :data:`NOT_STORED`.

    Raises InputError for an unknown type or a bad field value. ``row`` has exactly the columns
    of ``TABLES[table].columns``. command_verifier: checks a MachineCommand's signature
    (:func:`command_authentication`).
    """
    name = type_name(msg)
    if name in NOT_STORED:
        return None
    if name not in _MAPPERS:
        raise InputError("message", f"type {name!r} is not stored by the twin store")
    table, mapper = _MAPPERS[name]
    row = mapper(msg)
    if command_verifier is not None and table == "machine_command":
        row.update(command_authentication(msg, command_verifier))
    return table, row
