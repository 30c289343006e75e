"""Generate the JSON Schemas of ``schemas/`` from the message dataclasses.

The schemas are derived from the field type hints and field metadata of
``roadtwin.messages`` (never hand-written), in JSON Schema draft 2020-12:

- ``$id`` is ``urn:roadtwin:schema:<SCHEMA_NAME>:v<SCHEMA_VERSION>``;
- every field is required and ``additionalProperties`` is false;
- the unit of a field (from its name suffix) is stated in its description and in the
  annotation ``x-unit``; ``x-roadtwin-key`` gives the key the message is published on.

Regenerate after changing a message::

    python -m roadtwin.schemas_gen            # writes schemas/*.schema.json
    python -m roadtwin.schemas_gen --check    # exit 1 if the committed files drift
"""

from __future__ import annotations

import argparse
import functools
import inspect
import json
import sys
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from roadtwin import keys
from roadtwin.messages import ALL_TYPES, FieldSpec, Message, message_fields

#: JSON Schema dialect of every generated file.
DIALECT = "https://json-schema.org/draft/2020-12/schema"

#: Pattern of an id field (a zenoh key chunk; see roadtwin.keys.FORBIDDEN_ID_CHARS).
ID_PATTERN = r"^[^/*$?#\s]+$"

#: Field-name suffix -> (unit symbol, unit in words); the longest matching suffix wins.
UNIT_SUFFIXES: tuple[tuple[str, str, str], ...] = (
    ("_m2", "m^2", "square metres"),
    ("_ns", "ns", "nanoseconds"),
    ("_ms", "ms", "milliseconds"),
    ("_deg", "deg", "degrees"),
    ("_s", "s", "seconds"),
    ("_m", "m", "metres"),
)

#: Default output folder: <repo>/schemas (this file is <repo>/services/roadtwin/schemas_gen.py).
DEFAULT_OUT_DIR = Path(__file__).resolve().parents[2] / "schemas"


def schema_id(msg_type: type[Message]) -> str:
    """``$id`` of a message schema, naming schema and version."""
    return f"urn:roadtwin:schema:{msg_type.SCHEMA_NAME}:v{msg_type.SCHEMA_VERSION}"


def schema_filename(msg_type: type[Message]) -> str:
    """``<ClassName>.schema.json``."""
    return f"{msg_type.__name__}.schema.json"


def unit_of(field_name: str) -> tuple[str, str] | None:
    """(symbol, words) of the unit a field name declares, or None."""
    for suffix, symbol, words in UNIT_SUFFIXES:
        if field_name.endswith(suffix):
            return symbol, words
    return None


_SCALAR_TYPES: dict[Any, str] = {float: "number", int: "integer", bool: "boolean", str: "string"}


def _type_schema(hint: Any, meta: Mapping[str, Any]) -> dict[str, Any]:
    """JSON Schema of one type hint (the subset roadtwin.messages supports)."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    out: dict[str, Any]
    if hint in _SCALAR_TYPES:
        out = {"type": _SCALAR_TYPES[hint]}
        if hint is str and meta.get("id"):
            out["minLength"] = 1
            out["pattern"] = ID_PATTERN
    elif origin is Literal:
        out = {"type": "string", "enum": list(args)}
    elif origin in (types.UnionType, typing.Union):
        names = [_SCALAR_TYPES[a] for a in args]
        if "number" in names and "integer" in names:  # "number" already admits integers
            names.remove("integer")
        out = {"type": names}
    elif origin is list:
        out = {"type": "array", "items": _type_schema(args[0], {"id": meta.get("id", False)})}
        if "min_items" in meta:
            out["minItems"] = meta["min_items"]
        if "max_items" in meta:
            out["maxItems"] = meta["max_items"]
    elif origin is dict:
        out = {
            "type": "object",
            "propertyNames": {"minLength": 1},
            "additionalProperties": _type_schema(args[1], {}),
        }
    else:
        raise TypeError(f"no JSON Schema mapping for {hint!r}")
    if "min_length" in meta:
        out["minLength"] = meta["min_length"]
    if "minimum" in meta:
        out["minimum"] = meta["minimum"]
    return out


def _field_schema(spec: FieldSpec) -> dict[str, Any]:
    description = spec.metadata["description"]
    unit = unit_of(spec.name)
    out: dict[str, Any] = {}
    if unit is not None:
        description = f"{description} Unit: {unit[1]} ({unit[0]})."
    out["description"] = description
    if unit is not None:
        out["x-unit"] = unit[0]
    out.update(_type_schema(spec.hint, spec.metadata))
    return out


def schema_for(msg_type: type[Message]) -> dict[str, Any]:
    """The JSON Schema (a dict) of one message class."""
    specs = message_fields(msg_type)
    key = f"{keys.ROOT}/<site>/" + keys.TEMPLATE_BY_KIND[msg_type.KEY_KIND].format(
        id="<id>", instance="<instance>"
    )
    return {
        "$schema": DIALECT,
        "$id": schema_id(msg_type),
        "title": msg_type.SCHEMA_NAME,
        "description": inspect.cleandoc(msg_type.__doc__ or msg_type.SCHEMA_NAME),
        "x-schema-version": msg_type.SCHEMA_VERSION,
        "x-roadtwin-key": key,
        "x-zenoh-encoding": f"application/json;{msg_type.SCHEMA_NAME}",
        "type": "object",
        "properties": {spec.name: _field_schema(spec) for spec in specs},
        "required": [spec.name for spec in specs],
        "additionalProperties": False,
    }


def render(schema: Mapping[str, Any]) -> str:
    """Canonical text of a schema file (2-space indent, trailing newline)."""
    return json.dumps(schema, indent=2, ensure_ascii=False) + "\n"


@functools.cache
def message_schema_bytes(msg_type: type[Message]) -> bytes:
    """The JSON Schema of a message class as stored in the MCAP Schema record (canonical text);
    the archive and the live Foxglove server both write it."""
    return render(schema_for(msg_type)).encode("utf-8")


def generate(msg_types: Sequence[type[Message]] = ALL_TYPES) -> dict[str, str]:
    """file name -> file text, for every message type."""
    return {schema_filename(t): render(schema_for(t)) for t in msg_types}


def write_schemas(out_dir: Path = DEFAULT_OUT_DIR) -> list[Path]:
    """Write every schema into ``out_dir``; returns the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in generate().items():
        path = out_dir / name
        path.write_text(text, encoding="utf-8")
        written.append(path)
    return written


def drift(out_dir: Path = DEFAULT_OUT_DIR) -> list[str]:
    """Names of schema files that are missing from ``out_dir`` or differ from the generated text."""
    stale = []
    for name, text in generate().items():
        path = out_dir / name
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            stale.append(name)
    return stale


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: write the schemas, or with --check report drift (exit 1)."""
    parser = argparse.ArgumentParser(prog="python -m roadtwin.schemas_gen", description=__doc__)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT_DIR, help="output folder")
    parser.add_argument("--check", action="store_true", help="only check for drift")
    args = parser.parse_args(argv)
    if args.check:
        stale = drift(args.out)
        for name in stale:
            print(f"stale: {args.out / name}", file=sys.stderr)
        return 1 if stale else 0
    for path in write_schemas(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
