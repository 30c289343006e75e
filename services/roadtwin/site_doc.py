"""Check the site-file documentation (deploy/site.example.toml) against the config dataclasses.

The example documents every key of every section. A key shows its default (the dataclass
default of roadtwin.config), or a site value whose comment says ``default <value>``; a key whose
default is "" (paths, URLs, credentials: nothing to default to) may show any site value. So a
default changed in config.py fails the check until the example says the same::

    python -m roadtwin.site_doc --check deploy/site.example.toml
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from roadtwin import config
from roadtwin.bus.config import TlsConfig
from roadtwin.geometry.nlos_modes import NlosModeModel

#: Keys of a section that are not plain values (tables of their own, or read separately).
_NOT_KEYS = {"plc": ("machines", "sim", "nodes", "commands"), "locator": ("nlos",),
             "plc.commands": ("targets", "roles", "operators", "machines")}
#: Deprecated keys (still read, converted at load; the example documents their replacement).
_DEPRECATED = {"site": ("axis_start_m", "axis_end_m"),
               "dashboard": ("roadway_width_m", "roadway_height_m", "roadway_length_m")}
#: Keys without a default (the site must give them).
_REQUIRED = {"site": ("name",)}

_HEADER = re.compile(r"^\s*\[([A-Za-z0-9_.]+)\]\s*(#.*)?$")
_KEY = re.compile(r'^\s*("?[A-Za-z0-9_/]+"?)\s*=')


def sections() -> dict[str, tuple[Any, tuple[str, ...]]]:
    """TOML table -> (its defaults, the keys it documents); read from roadtwin.config now."""
    out: dict[str, tuple[Any, tuple[str, ...]]] = {}
    for table, cls in (
        ("site", config.SiteSection),
        ("ingest", config.IngestConfig),
        ("locator", config.LocatorConfig),
        ("pose", config.PoseConfig),
        ("store", config.StoreConfig),
        ("archive", config.ArchiveConfig),
        ("foxglove", config.FoxgloveConfig),
        ("plc", config.PlcConfig),
        ("plc.sim", config.PlcSimConfig),
        ("plc.commands", config.PlcCommandsConfig),
        ("shifts", config.ShiftsConfig),
        ("dashboard", config.DashboardConfig),
        ("bus.tls", TlsConfig),
    ):
        required = _REQUIRED.get(table, ())
        defaults = cls(**{k: "" for k in required})
        names = tuple(f.name for f in dataclasses.fields(cls)
                      if f.name not in _NOT_KEYS.get(table, ()) and f.name not in required
                      and f.name not in _DEPRECATED.get(table, ()))  # fmt: skip
        out[table] = (defaults, names)
    out["locator.nlos"] = (NlosModeModel(), config.NLOS_KEYS)
    return out


def _plain(value: Any) -> Any:
    """A default as TOML reads it back (tuples are arrays)."""
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def _literal(value: Any) -> str:
    """A value as TOML writes it (the form the example's 'default ...' notes use)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_literal(v) for v in value) + "]"
    return repr(value)


def _comments(text: str) -> dict[tuple[str, str], str]:
    """(table, key) -> the comment on the key's line."""
    out: dict[tuple[str, str], str] = {}
    table = ""
    for line in text.splitlines():
        if m := _HEADER.match(line):
            table = m.group(1)
            continue
        if m := _KEY.match(line):
            out[(table, m.group(1).strip('"'))] = line.split("#", 1)[1] if "#" in line else ""
    return out


def check_example(text: str) -> list[str]:
    """Every disagreement of the example with the config defaults, one line each."""
    data = tomllib.loads(text)
    notes = _comments(text)
    problems = []
    for table, (defaults, names) in sections().items():
        node: Any = data
        for part in table.split("."):
            node = node.get(part, {}) if isinstance(node, dict) else {}
        for name in names:
            key = f"{table}.{name}"
            if name not in node:
                problems.append(f"{key}: not documented (default {_literal(_plain(getattr(defaults, name)))})")
                continue
            default = _plain(getattr(defaults, name))
            value = node[name]
            if value == default or default == "":
                continue
            if f"default {_literal(default)}" not in notes.get((table, name), ""):
                problems.append(f"{key}: the example shows {_literal(value)}, the default is "
                                f"{_literal(default)} (say 'default {_literal(default)}' in its "
                                "comment if the site value is meant)")  # fmt: skip
    return problems


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m roadtwin.site_doc", description=__doc__)
    p.add_argument("--check", action="store_true", help="exit 1 when the example disagrees")
    p.add_argument("path", nargs="?", default="deploy/site.example.toml")
    args = p.parse_args(argv)
    problems = check_example(Path(args.path).read_text(encoding="utf-8"))
    for line in problems:
        print(f"{args.path}: {line}", file=sys.stderr)
    return 1 if problems and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
