"""Where the stats read from: the twin store (MySQL, SQLite) or MCAP archives, as lazy frames.

Every source is copied once, in bounded batches, into Parquet parts in a scratch folder, and
then read with ``polars.scan_parquet``: the jobs are lazy polars plans over those parts, so a
month of data never has to fit in memory (memory ~ one batch while copying, then what the
streaming engine needs). Only the columns the jobs use are copied, and only the requested time
window (``t0_ns <= t_ns < t1_ns``; for MySQL the filter is on ``t_utc`` too, which prunes the
day partitions).

Source strings: ``mysql://user:pass@host:port/db``, ``sqlite:PATH`` or a path ending in
``.sqlite``/``.sqlite3``/``.db``, or ``.mcap`` files / folders of rotated archives.

Frames (column names and types are the same whatever the source):

- ``pose``: site, machine, t_ns (Int64), x_m, y_m, z_m, heading_deg, pitch_deg, roll_deg,
  fit_rms_m (Float64, null = n/a), quality (Utf8), flags (Utf8, JSON list).
- ``fix``: site, tag, t_ns, x_m, y_m, z_m, sigma_m (sqrt of the covariance trace), n_anchors,
  residual_m, flags.
- ``plc``: site, machine, t_ns, name, num_value (Float64; booleans 1/0), text_value, quality;
  a sample without values (a PLC outage) is one row named NO_VALUES.
- ``command``: site, machine, command_id, t_ns, operator, target, outcome, outcome_t_ns.
"""

from __future__ import annotations

import json
import logging
import math
import sqlite3
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from types import TracebackType

import polars as pl

from roadtwin.errors import InputError
from roadtwin.twin_store.rows import t_utc_text

_log = logging.getLogger(__name__)

#: Rows per Parquet part while copying a source (bounds the copy's memory).
BATCH_ROWS = 200_000

POSE_SCHEMA: dict[str, pl.DataType] = {
    "site": pl.Utf8(), "machine": pl.Utf8(), "t_ns": pl.Int64(), "x_m": pl.Float64(),
    "y_m": pl.Float64(), "z_m": pl.Float64(), "heading_deg": pl.Float64(),
    "pitch_deg": pl.Float64(), "roll_deg": pl.Float64(), "fit_rms_m": pl.Float64(),
    "quality": pl.Utf8(), "flags": pl.Utf8(),
}  # fmt: skip
FIX_SCHEMA: dict[str, pl.DataType] = {
    "site": pl.Utf8(), "tag": pl.Utf8(), "t_ns": pl.Int64(), "x_m": pl.Float64(),
    "y_m": pl.Float64(), "z_m": pl.Float64(), "sigma_m": pl.Float64(),
    "n_anchors": pl.Int64(), "residual_m": pl.Float64(), "flags": pl.Utf8(),
}  # fmt: skip
PLC_SCHEMA: dict[str, pl.DataType] = {
    "site": pl.Utf8(), "machine": pl.Utf8(), "t_ns": pl.Int64(), "name": pl.Utf8(),
    "num_value": pl.Float64(), "text_value": pl.Utf8(), "quality": pl.Utf8(),
}  # fmt: skip
COMMAND_SCHEMA: dict[str, pl.DataType] = {
    "site": pl.Utf8(), "machine": pl.Utf8(), "command_id": pl.Utf8(), "t_ns": pl.Int64(),
    "operator": pl.Utf8(), "target": pl.Utf8(), "outcome": pl.Utf8(),
    "outcome_t_ns": pl.Int64(),
}  # fmt: skip
SCHEMAS = {"pose": POSE_SCHEMA, "fix": FIX_SCHEMA, "plc": PLC_SCHEMA, "command": COMMAND_SCHEMA}

_SQL = {
    "pose": "SELECT site, machine, t_ns, x_m, y_m, z_m, heading_deg, pitch_deg, roll_deg,"
    " fit_rms_m, quality, flags_json FROM machine_pose WHERE {where} ORDER BY machine, t_ns",
    "fix": "SELECT site, tag, t_ns, x_m, y_m, z_m, cov_xx_m2 + cov_yy_m2 + cov_zz_m2,"
    " n_anchors, residual_m, flags_json FROM tag_fix WHERE {where} ORDER BY tag, t_ns",
    "plc": "SELECT site, machine, t_ns, values_json, quality FROM plc_sample WHERE {where}"
    " ORDER BY machine, t_ns",
    "command": "SELECT c.site, c.machine, c.command_id, c.t_ns, c.operator, c.target,"
    " r.status, r.t_ns FROM machine_command c LEFT JOIN command_result r"
    " ON r.command_id = c.command_id WHERE {where} ORDER BY c.t_ns, r.t_ns",
}


#: The name of the row a PLC sample without values gives (an outage: the collector could not
#: reach the PLC, issue 22), so the outage stays in the long form.
NO_VALUES = "(no values)"


def _plc_long(site: str, machine: str, t_ns: int, values: dict[str, object], quality: str):
    if not values:
        yield (site, machine, t_ns, NO_VALUES, None, None, quality)
    for name, v in values.items():
        if isinstance(v, bool):
            yield (site, machine, t_ns, name, 1.0 if v else 0.0, None, quality)
        elif isinstance(v, int | float):
            yield (site, machine, t_ns, name, float(v), None, quality)
        else:
            yield (site, machine, t_ns, name, None, str(v), quality)


def _db_row(kind: str, r: Sequence[object]) -> Iterator[tuple[object, ...]]:
    """Rows of ``kind``'s frame from one row of its SQL query."""
    if kind == "fix":
        tr = r[6]
        sigma = math.sqrt(float(tr)) if tr is not None and float(tr) >= 0 else None  # type: ignore[arg-type]
        yield (*r[:6], sigma, *r[7:])
    elif kind == "plc":
        yield from _plc_long(
            str(r[0]),
            str(r[1]),
            int(r[2]),
            json.loads(str(r[3])),
            str(r[4]),  # type: ignore[call-overload]
        )
    elif kind == "command":
        yield (*r[:6], r[6] if r[6] is not None else "pending", r[7])
    else:
        yield tuple(r)


def _msg_rows(kind: str, schema_name: str, d: dict[str, object]) -> Iterator[tuple[object, ...]]:
    """Rows of ``kind``'s frame from one decoded archive message (JSON dict)."""
    if kind == "pose" and schema_name == "roadtwin.MachinePose":
        fr = d.get("fit_rms_m")
        yield (
            d["site"], d["machine"], d["t_ns"], d["x_m"], d["y_m"], d["z_m"], d["heading_deg"],
            d["pitch_deg"], d["roll_deg"],
            float(fr) if isinstance(fr, int | float) and math.isfinite(fr) else None,  # type: ignore[arg-type]
            d["quality"], json.dumps(d.get("flags", []), separators=(",", ":")),
        )  # fmt: skip
    elif kind == "fix" and schema_name == "roadtwin.TagFix":
        cov = d.get("cov_m2") or [math.nan] * 6
        tr = float(cov[0]) + float(cov[3]) + float(cov[5])  # type: ignore[index, arg-type]
        res = d.get("residual_m")
        yield (
            d["site"], d["tag"], d["t_ns"], d["x_m"], d["y_m"], d["z_m"],
            math.sqrt(tr) if math.isfinite(tr) and tr >= 0 else None, d["n_anchors"],
            float(res) if isinstance(res, int | float) and math.isfinite(res) else None,  # type: ignore[arg-type]
            json.dumps(d.get("flags", []), separators=(",", ":")),
        )  # fmt: skip
    elif kind == "plc" and schema_name == "roadtwin.PlcSample":
        yield from _plc_long(
            str(d["site"]),
            str(d["machine"]),
            int(d["t_ns"]),
            dict(d["values"]),
            str(d["quality"]),  # type: ignore[call-overload, arg-type]
        )


class Source:
    """A data source copied into Parquet parts on demand; ``scan(kind)`` is a LazyFrame.

    Use as a context manager (the scratch folder is removed on exit). ``site`` / ``machine``
    restrict every frame; ``t0_ns``/``t1_ns`` bound the time window.
    """

    def __init__(
        self,
        spec: str,
        *,
        site: str | None = None,
        machine: str | None = None,
        t0_ns: int | None = None,
        t1_ns: int | None = None,
        batch_rows: int = BATCH_ROWS,
        scratch_dir: str | Path | None = None,
    ) -> None:
        self.spec = spec
        self.site, self.machine = site, machine
        self.t0_ns, self.t1_ns = t0_ns, t1_ns
        self.batch_rows = batch_rows
        self._tmp = tempfile.TemporaryDirectory(prefix="roadtwin-stats-", dir=scratch_dir)
        self._parts: dict[str, list[Path]] = {}
        self.kind = _kind_of(spec)
        #: Rows copied per frame kind.
        self.rows: dict[str, int] = {}

    def __enter__(self) -> Source:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        self._tmp.cleanup()

    @property
    def scratch(self) -> Path:
        """The scratch folder (removed on close): jobs may spill intermediate frames here."""
        return Path(self._tmp.name)

    # -- copying -------------------------------------------------------------------------------

    def _write_parts(self, kind: str, rows: Iterable[tuple[object, ...]]) -> None:
        schema = SCHEMAS[kind]
        folder = Path(self._tmp.name) / kind
        folder.mkdir(exist_ok=True)
        parts: list[Path] = []
        batch: list[tuple[object, ...]] = []
        n = 0

        def flush() -> None:
            df = pl.DataFrame(batch, schema=schema, orient="row")
            path = folder / f"part-{len(parts):06d}.parquet"
            df.write_parquet(path)
            parts.append(path)
            batch.clear()

        for r in rows:
            batch.append(r)
            n += 1
            if len(batch) >= self.batch_rows:
                flush()
        if batch or not parts:
            flush()
        self._parts[kind] = parts
        self.rows[kind] = n

    def _where(self, kind: str, dialect: str) -> tuple[str, list[object]]:
        mark = "%s" if dialect == "mysql" else "?"
        p = "c." if kind == "command" else ""
        conds, args = ["1 = 1"], []
        entity = "tag" if kind == "fix" else "machine"
        if self.site is not None:
            conds.append(f"{p}site = {mark}")
            args.append(self.site)
        if self.machine is not None and entity == "machine":
            conds.append(f"{p}machine = {mark}")
            args.append(self.machine)
        if self.t0_ns is not None:
            conds.append(f"{p}t_ns >= {mark}")
            args.append(self.t0_ns)
            if kind != "command":  # t_utc: prunes MySQL day partitions
                conds.append(f"t_utc >= {mark}")
                args.append(t_utc_text(self.t0_ns))
        if self.t1_ns is not None:
            conds.append(f"{p}t_ns < {mark}")
            args.append(self.t1_ns)
            if kind != "command":
                conds.append(f"t_utc <= {mark}")
                args.append(t_utc_text(self.t1_ns))
        return " AND ".join(conds), args

    def _copy_sql(self, kind: str) -> None:
        dialect = "mysql" if self.kind == "mysql" else "sqlite"
        where, args = self._where(kind, dialect)
        sql = _SQL[kind].format(where=where)
        if dialect == "sqlite":
            path = _sqlite_path(self.spec)
            conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
            try:
                cur = conn.execute(sql, args)
                self._write_parts(kind, (x for r in cur for x in _db_row(kind, r)))
            finally:
                conn.close()
            return
        import pymysql
        import pymysql.cursors

        from roadtwin.twin_store.backend import parse_mysql_url

        conn = pymysql.connect(
            **parse_mysql_url(self.spec),  # type: ignore[arg-type]
            charset="utf8mb4",
            cursorclass=pymysql.cursors.SSCursor,
            init_command="SET time_zone = '+00:00'",
        )
        try:
            with conn.cursor() as cur:
                cur.execute(sql, args)
                self._write_parts(kind, (x for r in cur for x in _db_row(kind, r)))
        finally:
            conn.close()

    def _copy_mcap(self, kind: str) -> None:
        from roadtwin.archive.reader import ArchiveReader

        names = {
            "pose": "roadtwin.MachinePose", "fix": "roadtwin.TagFix", "plc": "roadtwin.PlcSample",
        }  # fmt: skip
        if kind == "command":
            self._write_parts(kind, _mcap_commands(self.spec, self._keep_msg))
            return
        want = names[kind]
        reader = ArchiveReader(Path(p) for p in self.spec.split(","))

        def rows() -> Iterator[tuple[object, ...]]:
            for m in reader:
                if m.schema_name != want:
                    continue
                d = json.loads(m.payload)
                if self._keep_msg(d, kind):
                    yield from _msg_rows(kind, want, d)

        self._write_parts(kind, rows())
        if reader.report.damaged:
            _log.warning("archive: %s", reader.report.summary())

    def _keep_msg(self, d: dict[str, object], kind: str) -> bool:
        t = int(d["t_ns"])  # type: ignore[call-overload]
        if self.t0_ns is not None and t < self.t0_ns:
            return False
        if self.t1_ns is not None and t >= self.t1_ns:
            return False
        if self.site is not None and d.get("site") != self.site:
            return False
        return not (self.machine is not None and kind != "fix" and d.get("machine") != self.machine)

    def scan(self, kind: str) -> pl.LazyFrame:
        """Lazy frame of ``kind`` ("pose", "fix", "plc", "command"), copied on first use."""
        if kind not in SCHEMAS:
            raise InputError("stats source", f"unknown frame {kind!r}")
        if kind not in self._parts:
            if self.kind == "mcap":
                self._copy_mcap(kind)
            else:
                self._copy_sql(kind)
        return pl.scan_parquet(self._parts[kind])


def _mcap_commands(spec: str, keep) -> Iterator[tuple[object, ...]]:  # type: ignore[no-untyped-def]
    from roadtwin.archive.reader import ArchiveReader

    cmds: dict[str, list[object]] = {}
    results: dict[str, tuple[str, int]] = {}
    for m in ArchiveReader(Path(p) for p in spec.split(",")):
        if m.schema_name == "roadtwin.MachineCommand":
            d = json.loads(m.payload)
            if keep(d, "command"):
                cmds[str(d["command_id"])] = [
                    d["site"], d["machine"], d["command_id"], d["t_ns"], d["operator"],
                    d["target"],
                ]  # fmt: skip
        elif m.schema_name == "roadtwin.CommandResult":
            d = json.loads(m.payload)
            results[str(d["command_id"])] = (str(d["status"]), int(d["t_ns"]))
    for cid, row in cmds.items():
        status, t = results.get(cid, ("pending", None))  # type: ignore[assignment]
        yield (*row, status, t)


def _kind_of(spec: str) -> str:
    if spec.startswith(("mysql://", "mariadb://", "mysql+pymysql://")):
        return "mysql"
    if spec.startswith("sqlite:") or spec.endswith((".sqlite", ".sqlite3", ".db")):
        return "sqlite"
    paths = [Path(p) for p in spec.split(",")]
    if all(p.suffix == ".mcap" or p.is_dir() for p in paths):
        return "mcap"
    raise InputError(
        "--source", f"{spec!r}: expected mysql://..., sqlite:PATH / *.sqlite3, or .mcap files"
    )


def _sqlite_path(spec: str) -> str:
    path = spec.removeprefix("sqlite:")
    if not Path(path).is_file():
        raise InputError("--source", f"no SQLite file {path!r}")
    return path
