"""Finding and parsing the versioned SQL migrations of ``schemas/sql/<dialect>/NNNN_name.sql``.

Each dialect directory holds the same versions (``mysql/0001_init.sql`` and
``sqlite/0001_init.sql``); backends apply those not yet in their ``schema_migrations`` table,
in version order. Statements in a file are separated by a ``;`` that ends a line; ``--`` lines are
comments. (No procedural SQL in migrations, so this simple rule is enough.)
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from roadtwin.errors import ConfigError

#: schemas/sql of the source tree (services/roadtwin/twin_store/ -> repository root); in an
#: installed wheel, the copy setup.py puts into roadtwin/data/sql.
_SOURCE_ROOT = Path(__file__).resolve().parents[3] / "schemas" / "sql"
_PACKAGED_ROOT = Path(__file__).resolve().parents[1] / "data" / "sql"
DEFAULT_MIGRATIONS_ROOT = _SOURCE_ROOT if _SOURCE_ROOT.is_dir() else _PACKAGED_ROOT

_FILE_RE = re.compile(r"^(\d{4})_([a-z0-9_]+)\.sql$")


@dataclass(frozen=True)
class Migration:
    """One migration file: version number, name and its statements."""

    version: int
    name: str
    statements: tuple[str, ...]


def split_statements(text: str) -> tuple[str, ...]:
    """SQL statements of a migration file (comment lines dropped, split at ``;`` + newline)."""
    lines = [ln for ln in text.splitlines() if not ln.lstrip().startswith("--")]
    body = "\n".join(lines)
    parts = re.split(r";[ \t]*(?:\n|\Z)", body)
    return tuple(p.strip() for p in parts if p.strip())


def load_migrations(dialect: str, root: Path | None = None) -> list[Migration]:
    """Migrations of ``dialect`` ("mysql" | "sqlite") sorted by version; ConfigError if none."""
    directory = (root or DEFAULT_MIGRATIONS_ROOT) / dialect
    if not directory.is_dir():
        raise ConfigError(f"migrations directory {directory} does not exist")
    out: list[Migration] = []
    for path in sorted(directory.iterdir()):
        m = _FILE_RE.match(path.name)
        if not m:
            continue
        out.append(
            Migration(int(m.group(1)), m.group(2), split_statements(path.read_text("utf-8")))
        )
    versions = [m.version for m in out]
    if not out:
        raise ConfigError(f"no migrations (NNNN_name.sql) in {directory}")
    if len(set(versions)) != len(versions):
        raise ConfigError(f"duplicate migration versions in {directory}: {versions}")
    return out
