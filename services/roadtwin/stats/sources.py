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
- ``command``: site, machine, command_id, t_ns, operator, target, outcome, outcome_t_ns,
  authenticated (1, 0, null; issue 22).
"""

from __future__ import annotations

import io
import json
import logging
import math
import sqlite3
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import TracebackType
from typing import Any

import polars as pl

from roadtwin.errors import InputError
from roadtwin.store.common import t_utc_text

_log = logging.getLogger(__name__)

#: Rows per Parquet part while copying a source (bounds the copy's memory).
BATCH_ROWS = 100_000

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
    # 1, 0 (forged or unsigned: counted apart, issue 22), null (not known)
    "authenticated": pl.Int64(),
}  # fmt: skip
#: The twin view's alarm events (alarm_event, migration 0009; not in an MCAP archive).
ALARM_SCHEMA: dict[str, pl.DataType] = {
    "site": pl.Utf8(), "machine": pl.Utf8(), "alarm": pl.Utf8(), "t_ns": pl.Int64(),
    "event": pl.Utf8(), "priority": pl.Utf8(), "operator": pl.Utf8(),
}  # fmt: skip
SCHEMAS = {"pose": POSE_SCHEMA, "fix": FIX_SCHEMA, "plc": PLC_SCHEMA, "command": COMMAND_SCHEMA,
           "alarm": ALARM_SCHEMA}  # fmt: skip
#: The alarm events' query (few rows: the row-by-row copy of :meth:`Source._copy_alarms`).
ALARM_SQL = ("SELECT site, machine, alarm, t_ns, event, priority, operator FROM alarm_event"
             " WHERE {where} ORDER BY t_ns")  # fmt: skip

#: No ORDER BY for the time series: every job sorts what it needs, and a sort of a week of
#: rows in the database (a filesort across day partitions) costs more than the copy.
_SQL = {
    "pose": "SELECT site, machine, t_ns, x_m, y_m, z_m, heading_deg, pitch_deg, roll_deg,"
    " fit_rms_m, quality, NULLIF(flags_json, '[]') AS flags FROM machine_pose WHERE {where}",
    "fix": "SELECT site, tag, t_ns, x_m, y_m, z_m, cov_xx_m2 + cov_yy_m2 + cov_zz_m2 AS cov_tr,"
    " n_anchors, residual_m, NULLIF(flags_json, '[]') AS flags FROM tag_fix WHERE {where}",
    "plc": "SELECT site, machine, t_ns, values_json, quality FROM plc_sample WHERE {where}",
    "command": "SELECT c.site, c.machine, c.command_id, c.t_ns, c.operator, c.target,"
    " r.status AS outcome, r.t_ns AS outcome_t_ns, c.authenticated FROM machine_command c"
    " LEFT JOIN command_result r ON r.command_id = c.command_id WHERE {where}"
    " ORDER BY c.t_ns, r.t_ns",
}


#: Archive schema of each frame kind (commands: see _mcap_commands).
_MCAP_SCHEMA = {
    "pose": "roadtwin.MachinePose", "fix": "roadtwin.TagFix", "plc": "roadtwin.PlcSample",
}  # fmt: skip
#: The message fields each frame kind decodes from an archived payload (the rest is skipped).
_JSON_SCHEMA: dict[str, dict[str, Any]] = {
    "pose": {
        "site": pl.Utf8(), "machine": pl.Utf8(), "t_ns": pl.Int64(), "x_m": pl.Float64(),
        "y_m": pl.Float64(), "z_m": pl.Float64(), "heading_deg": pl.Float64(),
        "pitch_deg": pl.Float64(), "roll_deg": pl.Float64(), "fit_rms_m": pl.Float64(),
        "quality": pl.Utf8(), "flags": pl.List(pl.Utf8()),
    },
    "fix": {
        "site": pl.Utf8(), "tag": pl.Utf8(), "t_ns": pl.Int64(), "x_m": pl.Float64(),
        "y_m": pl.Float64(), "z_m": pl.Float64(), "cov_m2": pl.List(pl.Float64()),
        "n_anchors": pl.Int64(), "residual_m": pl.Float64(), "flags": pl.List(pl.Utf8()),
    },
}  # fmt: skip
#: Types of each query's result columns, by position (the SQL text names them).
_RAW_TYPES: dict[str, list[pl.DataType]] = {
    "pose": list(POSE_SCHEMA.values()),
    "fix": [*list(FIX_SCHEMA.values())[:6], pl.Float64(), *list(FIX_SCHEMA.values())[7:]],
    "plc": [pl.Utf8(), pl.Utf8(), pl.Int64(), pl.Utf8(), pl.Utf8()],
    "command": list(COMMAND_SCHEMA.values()),
}


def _flags_text(col: str = "flags") -> pl.Expr:
    """A list of flag strings as compact JSON text, as json.dumps(separators=(",", ":"))."""
    f = pl.col(col).fill_null([])
    return (
        pl.when(f.list.len() == 0).then(pl.lit("[]"))
        .otherwise(pl.concat_str(pl.lit('["'), f.list.join('","'), pl.lit('"]')))
    ).alias(col)  # fmt: skip


def _columnar(kind: str, raw: pl.DataFrame) -> pl.DataFrame:
    """Frame of ``kind`` from a raw SQL batch (columns by position) without a row loop."""
    schema = SCHEMAS[kind]
    cols = raw.columns
    if kind == "fix":
        tr = pl.col(cols[6]).cast(pl.Float64)
        exprs = [
            *(pl.col(c) for c in cols[:6]),
            pl.when(tr >= 0).then(tr.sqrt()).otherwise(None).alias("sigma_m"),
            *(pl.col(c) for c in cols[7:]),
        ]
        raw = raw.select(exprs)
    elif kind == "command":  # no result yet: pending, or rejected when it did not authenticate
        unauth = pl.col(cols[8]).cast(pl.Int64) == 0
        raw = raw.with_columns(pl.col(cols[6]).cast(pl.Utf8).fill_null(
            pl.when(unauth).then(pl.lit("rejected")).otherwise(pl.lit("pending"))))
    if kind in ("pose", "fix"):  # flags NULL stands for "[]" (the query's NULLIF)
        raw = raw.with_columns(pl.col(raw.columns[-1]).cast(pl.Utf8).fill_null("[]"))
    raw.columns = list(schema)
    return raw.select(pl.col(c).cast(t) for c, t in schema.items())


#: The frame columns whose archived message field has another name (the rest: the same).
_MESSAGE_FIELD = {("fix", "sigma_m"): "cov_m2"}
#: Frame columns a window or entity filter of the decoded payloads reads (Source._keep_frame).
_FILTER_COLUMNS = ("site", "machine", "tag", "t_ns")


def _json_schema(kind: str, columns: frozenset[str] | None) -> dict[str, Any]:
    """The message fields to decode for the frame ``columns`` of ``kind`` (None: all)."""
    schema = _JSON_SCHEMA[kind]
    if columns is None:
        return schema
    fields = {_MESSAGE_FIELD.get((kind, c), c) for c in columns | set(_FILTER_COLUMNS)}
    return {k: t for k, t in schema.items() if k in fields}


def _from_messages(
    kind: str, d: pl.DataFrame, columns: frozenset[str] | None = None
) -> pl.DataFrame:
    """Frame of ``kind`` ("pose", "fix") from decoded archive payloads (see _msg_rows): all
    its columns, or ``columns`` of them (in the frame's order)."""
    names = [c for c in SCHEMAS[kind] if columns is None or c in columns]
    flags = [_flags_text()] if "flags" in names else []
    if kind == "pose":
        return d.with_columns(*flags).select(names)
    if "sigma_m" not in names:
        return d.with_columns(*flags).select(names)
    c = pl.col("cov_m2")
    tr = (
        c.list.get(0, null_on_oob=True)
        + c.list.get(3, null_on_oob=True)
        + c.list.get(5, null_on_oob=True)
    )
    return d.with_columns(
        pl.when(tr >= 0).then(tr.sqrt()).otherwise(None).alias("sigma_m"), *flags
    ).select(names)


def _cursor_batches(
    cur: sqlite3.Cursor, names: list[str], types: list[pl.DataType], n: int
) -> Iterator[pl.DataFrame]:
    """Result batches of a DB-API cursor as frames (columns by position)."""
    schema = dict(zip([f"c{i}" for i in range(len(names))], types, strict=True))
    while rows := cur.fetchmany(n):
        yield pl.DataFrame(rows, schema=schema, orient="row")


def _inline(sql: str, args: list[object]) -> str:
    """``sql`` with its %s marks replaced by literals (connectorx takes no parameters)."""
    from pymysql.converters import escape_string

    parts = sql.split("%s")
    if len(parts) != len(args) + 1:
        raise ValueError("placeholder count")
    out = [parts[0]]
    for a, rest in zip(args, parts[1:], strict=True):
        if isinstance(a, int) and not isinstance(a, bool):
            out.append(str(int(a)))
        else:
            out.append("'" + escape_string(str(a)) + "'")
        out.append(rest)
    return "".join(out)


def _mysql_batches(
    params: dict[str, object], sql: str, n: int, kind: str
) -> Iterator[pl.DataFrame]:
    """Result batches of a MySQL query through connectorx (Arrow, no Python per row)."""
    from urllib.parse import quote

    import connectorx as cx

    url = (
        f"mysql://{quote(str(params['user']), safe='')}:{quote(str(params['password']), safe='')}"
        f"@{params['host']}:{params['port']}/{params['database']}"
    )
    reader = cx.read_sql(url, sql, return_type="arrow_stream", batch_size=n,
                         pre_execution_query="SET time_zone = '+00:00'")  # fmt: skip
    types = _RAW_TYPES[kind]
    for rb in reader:
        df = pl.from_arrow(rb)
        assert isinstance(df, pl.DataFrame)
        df.columns = [f"c{i}" for i in range(df.width)]
        yield df.select(pl.col(c).cast(t) for c, t in zip(df.columns, types, strict=True))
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
        yield (*r[:6], sigma, *r[7:-1], r[-1] if r[-1] is not None else "[]")
    elif kind == "plc":
        yield from _plc_long(
            str(r[0]),
            str(r[1]),
            int(r[2]),
            json.loads(str(r[3])),
            str(r[4]),  # type: ignore[call-overload]
        )
    elif kind == "command":
        unauth = r[8] is not None and int(r[8]) == 0  # type: ignore[call-overload]
        outcome = r[6] if r[6] is not None else ("rejected" if unauth else "pending")
        yield (*r[:6], outcome, r[7], None if r[8] is None else int(r[8]))  # type: ignore[call-overload]
    else:  # pose: flags NULL stands for "[]" (the query's NULLIF)
        yield (*r[:-1], r[-1] if r[-1] is not None else "[]")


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
        #: The columns copied of each frame kind (None: all of them).
        self._copied: dict[str, frozenset[str] | None] = {}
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
        """Copy row tuples of ``kind`` in batches (the slow path: PLC values, TLS MySQL)."""
        schema = SCHEMAS[kind]
        batch: list[tuple[object, ...]] = []

        def frames() -> Iterator[pl.DataFrame]:
            for r in rows:
                batch.append(r)
                if len(batch) >= self.batch_rows:
                    yield pl.DataFrame(batch, schema=schema, orient="row")
                    batch.clear()
            if batch:
                yield pl.DataFrame(batch, schema=schema, orient="row")

        self._write_frames(kind, frames())

    def _write_frames(
        self, kind: str, frames: Iterable[pl.DataFrame], columns: frozenset[str] | None = None
    ) -> None:
        """Write frames of ``kind`` (columns and types of its schema, or ``columns`` of them)
        as Parquet parts."""
        schema = {c: t for c, t in SCHEMAS[kind].items() if columns is None or c in columns}
        folder = Path(self._tmp.name) / kind
        folder.mkdir(exist_ok=True)
        parts: list[Path] = []
        n = 0
        for df in frames:
            if df.height == 0 and parts:
                continue
            path = folder / f"part-{len(parts):06d}.parquet"
            df.write_parquet(path, compression="lz4")  # fast to write, read back once
            parts.append(path)
            n += df.height
        if not parts:
            path = folder / "part-000000.parquet"
            pl.DataFrame(schema=schema).write_parquet(path)
            parts.append(path)
        self._parts[kind] = parts
        self._copied[kind] = columns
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

    def _sql_frames(self, kind: str, batches: Iterable[pl.DataFrame]) -> Iterator[pl.DataFrame]:
        """Frames of ``kind`` from raw result batches of its query (columns by position)."""
        for raw in batches:
            if kind == "plc":
                yield pl.DataFrame(
                    [x for r in raw.iter_rows() for x in _db_row(kind, r)],
                    schema=SCHEMAS[kind], orient="row",
                )  # fmt: skip
            else:
                yield _columnar(kind, raw)

    def _copy_sql(self, kind: str) -> None:
        dialect = "mysql" if self.kind == "mysql" else "sqlite"
        where, args = self._where(kind, dialect)
        sql = _SQL[kind].format(where=where)
        if dialect == "sqlite":
            path = _sqlite_path(self.spec)
            conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
            try:
                cur = conn.execute(sql, args)
                names = [d[0] for d in cur.description]
                self._write_frames(kind, self._sql_frames(kind, _cursor_batches(
                    cur, names, _RAW_TYPES[kind], self.batch_rows)))  # fmt: skip
            finally:
                conn.close()
            return
        from roadtwin.store.common import parse_mysql_url

        params = parse_mysql_url(self.spec)
        if any(k.startswith("ssl") for k in params):
            self._copy_mysql_rows(kind, sql, args, params)  # connectorx: no TLS options
            return
        self._write_frames(kind, self._sql_frames(
            kind, _mysql_batches(params, _inline(sql, args), self.batch_rows, kind)))  # fmt: skip

    def _copy_mysql_rows(
        self, kind: str, sql: str, args: list[object], params: dict[str, object]
    ) -> None:
        """The row-by-row copy through pymysql, for a TLS URL."""
        import pymysql
        import pymysql.cursors

        conn = pymysql.connect(
            **params,  # type: ignore[arg-type]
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

    def _copy_mcap(self, kind: str, columns: frozenset[str] | None = None) -> None:
        if kind == "command":
            from roadtwin.archive_format.reader import ArchiveReader

            reader = ArchiveReader(Path(p) for p in self.spec.split(","))
            self._write_parts(kind, _mcap_commands(reader, self._keep_msg))
            return
        from roadtwin.archive_format.mcap_scan import ScanReport, scan_payloads
        from roadtwin.archive_format.reader import archive_files

        want = _MCAP_SCHEMA[kind]
        report = ScanReport()
        files = archive_files(Path(p) for p in self.spec.split(","))

        def frames() -> Iterator[pl.DataFrame]:
            if kind == "plc":  # a dict of mixed values per sample: one by one
                for _name, payloads in scan_payloads(files, [want], batch=self.batch_rows,
                                                     report=report):  # fmt: skip
                    yield self._plc_frame(payloads)
                return
            # a batch is decoded (polars: without the GIL) while the next one is scanned
            with ThreadPoolExecutor(max_workers=1) as pool:
                pending = None
                for _name, payloads in scan_payloads(files, [want], batch=self.batch_rows,
                                                     report=report):  # fmt: skip
                    job = pool.submit(self._json_frame, kind, b"\n".join(payloads), columns)
                    if pending is not None:
                        yield pending.result()
                    pending = job
                if pending is not None:
                    yield pending.result()

        self._write_frames(kind, frames(), columns if kind != "plc" else None)
        if report.damaged:
            _log.warning("archive: %s", report.summary())

    def _plc_frame(self, payloads: list[bytes]) -> pl.DataFrame:
        """The PLC frame (long form) of archived PlcSample payloads, in the window."""
        rows = []
        for p in payloads:
            d = json.loads(bytes(p))
            if self._keep_msg(d, "plc"):
                rows.extend(_msg_rows("plc", _MCAP_SCHEMA["plc"], d))
        return pl.DataFrame(rows, schema=SCHEMAS["plc"], orient="row")

    def _json_frame(
        self, kind: str, lines: bytes, columns: frozenset[str] | None = None
    ) -> pl.DataFrame:
        """Frame of ``kind`` ("pose", "fix") from archived payloads joined by newlines, in
        the window: all its columns, or ``columns`` (only their fields are decoded)."""
        d = pl.read_ndjson(io.BytesIO(lines), schema=_json_schema(kind, columns))
        return _from_messages(kind, self._keep_frame(d, kind), columns)

    def _keep_frame(self, d: pl.DataFrame, kind: str) -> pl.DataFrame:
        """``_keep_msg`` on a decoded frame."""
        cond = pl.lit(True)
        if self.t0_ns is not None:
            cond &= pl.col("t_ns") >= self.t0_ns
        if self.t1_ns is not None:
            cond &= pl.col("t_ns") < self.t1_ns
        if self.site is not None:
            cond &= pl.col("site") == self.site
        if self.machine is not None and kind != "fix":
            cond &= pl.col("machine") == self.machine
        return d.filter(cond)

    def _keep_msg(self, d: dict[str, object], kind: str) -> bool:
        t = int(d["t_ns"])  # type: ignore[call-overload]
        if self.t0_ns is not None and t < self.t0_ns:
            return False
        if self.t1_ns is not None and t >= self.t1_ns:
            return False
        if self.site is not None and d.get("site") != self.site:
            return False
        return not (self.machine is not None and kind != "fix" and d.get("machine") != self.machine)

    def scan(self, kind: str, columns: Sequence[str] | None = None) -> pl.LazyFrame:
        """Lazy frame of ``kind`` ("pose", "fix", "plc", "command", "alarm"), copied on first
        use: all its columns, or ``columns`` of them (a job that needs only these: from an
        archive, only their message fields are decoded; the values are the same)."""
        if kind not in SCHEMAS:
            raise InputError("stats source", f"unknown frame {kind!r}")
        want = None if columns is None else frozenset(columns)
        if want is not None and not want <= set(SCHEMAS[kind]):
            unknown = sorted(want - set(SCHEMAS[kind]))
            raise InputError("stats source", f"frame {kind!r} has no column {unknown}")
        copied = self._copied.get(kind, frozenset())
        if kind in self._parts and copied is not None and (want is None or not want <= copied):
            del self._parts[kind]  # copied for fewer columns: copied again, whole
            want = None
        if kind not in self._parts and kind == "alarm":
            self._copy_alarms()
        if kind not in self._parts:
            if self.kind == "mcap":  # only poses and fixes decode fewer fields
                self._copy_mcap(kind, want if kind in _JSON_SCHEMA else None)
            else:
                self._copy_sql(kind)
        lf = pl.scan_parquet(self._parts[kind])
        return lf if columns is None else lf.select(list(columns))


    def _copy_alarms(self) -> None:
        """The twin view's alarm events (a store's alarm_event; none in an archive, none in a
        store from before migration 0009)."""
        if self.kind == "mcap":
            self._write_parts("alarm", iter(()))
            return
        dialect = "mysql" if self.kind == "mysql" else "sqlite"
        where, args = self._where("alarm", dialect)
        sql = ALARM_SQL.format(where=where)
        rows: list[tuple[object, ...]] = []
        if dialect == "sqlite":
            conn = sqlite3.connect(f"file:{_sqlite_path(self.spec)}?mode=ro", uri=True)
            try:
                rows = conn.execute(sql, args).fetchall()
            except sqlite3.OperationalError as exc:
                if "no such table" not in str(exc):
                    raise
            finally:
                conn.close()
        else:
            import pymysql

            from roadtwin.store.common import parse_mysql_url

            conn_my = pymysql.connect(**parse_mysql_url(self.spec), charset="utf8mb4")  # type: ignore[arg-type]
            try:
                with conn_my.cursor() as cur:
                    try:
                        cur.execute(sql, args)
                        rows = list(cur.fetchall())
                    except pymysql.err.ProgrammingError as exc:
                        if exc.args[0] != 1146:  # ER_NO_SUCH_TABLE
                            raise
            finally:
                conn_my.close()
        self._write_parts("alarm", iter(rows))


def _mcap_commands(reader, keep) -> Iterator[tuple[object, ...]]:  # type: ignore[no-untyped-def]
    cmds: dict[str, list[object]] = {}
    results: dict[str, tuple[str, int]] = {}
    for m in reader:
        if m.schema_name == "roadtwin.MachineCommand":
            d = json.loads(m.payload)
            if keep(d, "command"):
                cmds[str(d["command_id"])] = [
                    d["site"], d["machine"], d["command_id"], d["t_ns"], d["operator"],
                    d["target"],
                    # unsigned: not authenticated (no keys here to check a signature)
                    None if (d.get("signature") or d.get("key_id")) else 0,
                ]  # fmt: skip
        elif m.schema_name == "roadtwin.CommandResult":
            d = json.loads(m.payload)
            results[str(d["command_id"])] = (str(d["status"]), int(d["t_ns"]))
    for cid, row in cmds.items():
        *head, auth = row
        status, t = results.get(cid, ("rejected" if auth == 0 else "pending", None))  # type: ignore[assignment]
        yield (*head, status, t, auth)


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
