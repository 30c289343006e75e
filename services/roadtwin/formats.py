"""The offline file formats of DESIGN.md: anchors/body JSON, TDOA/fix/pose CSV.

Readers validate everything and raise InputError naming the file, line and column, so the CLI
can print one clear line and exit 2. Writers emit exactly the contract headers.

The CSV files are read and written with polars (imported here, when a file is read, never by the
CLI's parser): the columns are parsed as text and converted and checked column-wise. A file that
fails any check is read again row by row with the csv module, which names the first bad line
and column (and accepts what ``float()`` accepts, e.g. spaces around a number).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import InputError
from roadtwin.geometry.roadway import Roadway
from roadtwin.site_roadway import RoadwayError, check_anchors, parse_roadway

TDOA_COLUMNS = ("t", "tag", "anchor_a", "anchor_b", "tdoa_m")
FIX_COLUMNS = ("t", "tag", "x", "y", "z")
POSE_COLUMNS = ("t", "x", "y", "z", "heading_deg", "pitch_deg", "roll_deg")


@dataclass(frozen=True)
class AnchorSet:
    """Anchor ids and positions (metres) in one frame."""

    frame: str
    ids: tuple[str, ...]
    positions_m: NDArray[np.float64]  # (N, 3)
    #: The optional "roadway" object: every tag is inside it (anchors may then be coplanar).
    roadway: Roadway | None = None

    def index(self) -> dict[str, int]:
        return {a: i for i, a in enumerate(self.ids)}


@dataclass(frozen=True)
class TdoaTable:
    """TDOA rows as column arrays; anchors as indices into an AnchorSet."""

    t_s: NDArray[np.float64]
    tag: NDArray[np.str_]
    anchor_a: NDArray[np.int64]
    anchor_b: NDArray[np.int64]
    tdoa_m: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


@dataclass(frozen=True)
class FixTable:
    """Tag position estimates as column arrays; extra columns kept by name."""

    t_s: NDArray[np.float64]
    tag: NDArray[np.str_]
    pos_m: NDArray[np.float64]  # (K, 3)
    extra: dict[str, NDArray[np.float64]]

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


def _load_json(path: Path) -> object:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(str(path), f"cannot read: {exc.strerror or exc}") from None
    if not text.strip():
        raise InputError(str(path), "file is empty")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(str(path), f"not valid JSON (line {exc.lineno}: {exc.msg})") from None


def _vector3(value: object, where: str) -> list[float]:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise InputError(where, f"expected [x, y, z] in metres, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise InputError(where, f"expected finite numbers, got {value!r}")
        out.append(float(v))
    return out


def read_anchors(path: str | Path) -> AnchorSet:
    """ANCHORS.json: {"frame": "roadway", "anchors": [{"id": "A1", "position": [x, y, z]}, ...]},
    optionally "roadway": {"axis_m": [[x, y, z], ...], "width_m": W, "height_m": H} (every
    anchor within roadtwin.site_roadway.ANCHOR_MARGIN_M of it)."""
    path = Path(path)
    doc = _load_json(path)
    if not isinstance(doc, dict) or not isinstance(doc.get("anchors"), list):
        raise InputError(str(path), 'expected an object with an "anchors" list')
    frame = doc.get("frame", "roadway")
    if not isinstance(frame, str):
        raise InputError(str(path), '"frame" must be a string')
    ids: list[str] = []
    pos: list[list[float]] = []
    for k, item in enumerate(doc["anchors"]):
        where = f"{path}: anchors[{k}]"
        if not isinstance(item, dict) or "id" not in item or "position" not in item:
            raise InputError(where, 'expected {"id": ..., "position": [x, y, z]}')
        aid = item["id"]
        if not isinstance(aid, str | int) or str(aid) == "":
            raise InputError(where, f"bad anchor id {aid!r}")
        if str(aid) in ids:
            raise InputError(where, f"duplicate anchor id {aid!r}")
        ids.append(str(aid))
        pos.append(_vector3(item["position"], where))
    if len(ids) < 2:
        raise InputError(str(path), f"need at least 2 anchors, found {len(ids)}")
    positions = np.array(pos, dtype=float)
    roadway = None
    if doc.get("roadway") is not None:
        try:
            roadway = parse_roadway(doc["roadway"], "roadway")
            check_anchors(roadway, positions, [f"anchors[{k}].position" for k in range(len(ids))])
        except RoadwayError as exc:
            raise InputError(f"{path}: {exc.key}", exc.problem) from None
    return AnchorSet(frame=frame, ids=tuple(ids), positions_m=positions, roadway=roadway)


def read_body(path: str | Path) -> dict[str, NDArray[np.float64]]:
    """BODY.json: {"tags": {"E": [bx, by, bz], ...}} in the body frame (metres)."""
    path = Path(path)
    doc = _load_json(path)
    if not isinstance(doc, dict) or not isinstance(doc.get("tags"), dict):
        raise InputError(str(path), 'expected an object with a "tags" object')
    tags = {str(k): np.array(_vector3(v, f"{path}: tags.{k}")) for k, v in doc["tags"].items()}
    if len(tags) < 3:
        raise InputError(str(path), f"need at least 3 tags for a pose, found {len(tags)}")
    return tags


#: Optional numbers of BODY.json (DESIGN.md): crawler gauge and the origin's height over the floor.
BODY_OPTIONS = ("track_gauge_m", "origin_height_m")


def read_body_options(path: str | Path) -> dict[str, float]:
    """The optional "track_gauge_m" and "origin_height_m" of BODY.json (metres, > 0); absent
    keys are left out. A value that is not a positive number is an InputError naming the key."""
    path = Path(path)
    doc = _load_json(path)
    out: dict[str, float] = {}
    if not isinstance(doc, dict):
        return out
    for key in BODY_OPTIONS:
        if key not in doc:
            continue
        v = doc[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
            raise InputError(f"{path}: {key}", f"must be a positive number in metres, got {v!r}")
        out[key] = float(v)
    return out


def _open_csv(path: Path, required: Sequence[str]) -> tuple[list[str], Iterable[list[str]], object]:
    try:
        fh = open(path, newline="", encoding="utf-8")  # closed by the caller
    except OSError as exc:
        raise InputError(str(path), f"cannot read: {exc.strerror or exc}") from None
    reader = csv.reader(fh)
    header = next(reader, None)
    if header is None:
        fh.close()
        raise InputError(str(path), "file is empty (no header line)")
    header = [h.strip() for h in header]
    missing = [c for c in required if c not in header]
    if missing:
        fh.close()
        raise InputError(
            str(path), f"missing column(s) {', '.join(missing)}; header is {','.join(header)}"
        )
    return header, reader, fh


def _float(text: str, where: str, column: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(where, f"column {column}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise InputError(where, f"column {column}: non-finite value {text!r}")
    return v


def _polars_frame(path: Path, required: Sequence[str]) -> tuple[list[str], Any] | None:
    """The whole CSV as text columns (header stripped), or None when polars cannot parse it
    (the row-by-row reader then names the problem). The header is checked first, by the csv
    module, so its errors read as before."""
    header, _, fh = _open_csv(path, required)
    fh.close()  # type: ignore[attr-defined]
    if len(set(header)) != len(header):
        return None
    import polars as pl

    try:
        df = pl.read_csv(path, has_header=True, infer_schema=False, new_columns=header,
                         encoding="utf8")  # fmt: skip
    except Exception:
        return None
    return header, df


def _float_column(df: Any, name: str) -> NDArray[np.float64] | None:
    """A text column as finite floats, or None if any value is empty, not a number or not finite."""
    import polars as pl

    col = df.get_column(name).cast(pl.Float64, strict=False)
    if col.null_count():
        return None
    v = col.to_numpy()
    return v if np.all(np.isfinite(v)) else None


def _text_column(df: Any, name: str) -> NDArray[np.str_] | None:
    """A text column stripped, as a numpy string array, or None if any value is empty."""
    import polars as pl

    col = df.get_column(name).str.strip_chars()
    if col.null_count() or (col.str.len_bytes() == 0).any():
        return None
    # a few distinct ids (tags, anchors): numpy strings of those, indexed by each row's code
    # (converting every row's Python string costs ~5x more)
    names = col.unique()
    codes = col.cast(pl.Enum(names.to_list())).to_physical().to_numpy()
    return np.asarray(names.to_list(), dtype=str)[codes]


def read_tdoa_csv(path: str | Path, anchors: AnchorSet) -> TdoaTable:
    """TDOA.csv: t,tag,anchor_a,anchor_b,tdoa_m; tdoa_m = dist(tag, b) - dist(tag, a)."""
    path = Path(path)
    got = _polars_frame(path, TDOA_COLUMNS)
    if got is not None and got[1].height:
        import polars as pl

        df = got[1]
        index = anchors.index()
        t, d, tag = _float_column(df, "t"), _float_column(df, "tdoa_m"), _text_column(df, "tag")
        ids = []
        for name in ("anchor_a", "anchor_b"):
            col = df.get_column(name).str.strip_chars()
            ids.append(col.replace_strict(index, default=None, return_dtype=pl.Int64))
        if (t is not None and d is not None and tag is not None
                and not ids[0].null_count() and not ids[1].null_count()):  # fmt: skip
            ia, ib = ids[0].to_numpy(), ids[1].to_numpy()
            if not np.any(ia == ib):
                return TdoaTable(t_s=t, tag=tag, anchor_a=ia.astype(np.int64),
                                 anchor_b=ib.astype(np.int64), tdoa_m=d)  # fmt: skip
    return _read_tdoa_rows(path, anchors)


def _read_tdoa_rows(path: Path, anchors: AnchorSet) -> TdoaTable:
    """read_tdoa_csv row by row: names the first bad line and column."""
    header, rows, fh = _open_csv(path, TDOA_COLUMNS)
    col = {c: header.index(c) for c in TDOA_COLUMNS}
    index = anchors.index()
    t, tag, ia, ib, d = [], [], [], [], []
    try:
        for line_no, row in enumerate(rows, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            where = f"{path}:{line_no}"
            if len(row) < len(header):
                raise InputError(where, f"expected {len(header)} fields, found {len(row)}")
            a, b = row[col["anchor_a"]].strip(), row[col["anchor_b"]].strip()
            for name, aid in (("anchor_a", a), ("anchor_b", b)):
                if aid not in index:
                    raise InputError(where, f"column {name}: unknown anchor id {aid!r}")
            if a == b:
                raise InputError(where, f"anchor_a and anchor_b are the same anchor {a!r}")
            tag_id = row[col["tag"]].strip()
            if not tag_id:
                raise InputError(where, "column tag: empty tag id")
            t.append(_float(row[col["t"]], where, "t"))
            d.append(_float(row[col["tdoa_m"]], where, "tdoa_m"))
            tag.append(tag_id)
            ia.append(index[a])
            ib.append(index[b])
    finally:
        fh.close()  # type: ignore[attr-defined]
    if not t:
        raise InputError(str(path), "no data rows after the header")
    return TdoaTable(
        t_s=np.array(t),
        tag=np.array(tag),
        anchor_a=np.array(ia, dtype=np.int64),
        anchor_b=np.array(ib, dtype=np.int64),
        tdoa_m=np.array(d),
    )


def read_fixes_csv(path: str | Path) -> FixTable:
    """FIXES.csv: header starts t,tag,x,y,z; extra numeric columns are kept (text as NaN)."""
    path = Path(path)
    got = _polars_frame(path, FIX_COLUMNS)
    if got is not None and got[1].height:
        import polars as pl

        header, df = got
        t, tag = _float_column(df, "t"), _text_column(df, "tag")
        xyz = [_float_column(df, c) for c in ("x", "y", "z")]
        if t is not None and tag is not None and all(c is not None for c in xyz):
            extra = {
                c: df.get_column(c).cast(pl.Float64, strict=False).fill_null(math.nan).to_numpy()
                for c in header
                if c not in FIX_COLUMNS
            }
            return FixTable(t_s=t, tag=tag, pos_m=np.column_stack(xyz), extra=extra)  # type: ignore[arg-type]
    return _read_fixes_rows(path)


def _read_fixes_rows(path: Path) -> FixTable:
    """read_fixes_csv row by row: names the first bad line and column."""
    header, rows, fh = _open_csv(path, FIX_COLUMNS)
    col = {c: header.index(c) for c in header}
    extra_names = [c for c in header if c not in FIX_COLUMNS]
    t, tag, pos = [], [], []
    extra: dict[str, list[float]] = {c: [] for c in extra_names}
    try:
        for line_no, row in enumerate(rows, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            where = f"{path}:{line_no}"
            if len(row) < len(header):
                raise InputError(where, f"expected {len(header)} fields, found {len(row)}")
            tag_id = row[col["tag"]].strip()
            if not tag_id:
                raise InputError(where, "column tag: empty tag id")
            t.append(_float(row[col["t"]], where, "t"))
            tag.append(tag_id)
            pos.append([_float(row[col[c]], where, c) for c in ("x", "y", "z")])
            for c in extra_names:
                try:
                    extra[c].append(float(row[col[c]]))
                except ValueError:
                    extra[c].append(math.nan)  # a text column (solver name, flags) is not numeric
    finally:
        fh.close()  # type: ignore[attr-defined]
    if not t:
        raise InputError(str(path), "no data rows after the header")
    return FixTable(
        t_s=np.array(t),
        tag=np.array(tag),
        pos_m=np.array(pos, dtype=float).reshape(-1, 3),
        extra={c: np.array(v) for c, v in extra.items()},
    )


def _fmt(v: float) -> str:
    return f"{v:.6f}"


def _series(name: str, values: Sequence[object]) -> Any:
    """One column for polars: floats (written with 6 decimals), ints, or text."""
    import polars as pl

    if isinstance(values, np.ndarray):
        if values.dtype.kind == "f":
            return pl.Series(name, values, dtype=pl.Float64)
        if values.dtype.kind in "iu":
            return pl.Series(name, values, dtype=pl.Int64)
        return pl.Series(name, [str(v) for v in values.tolist()], dtype=pl.String)
    kinds = {type(v) for v in values}
    if kinds <= {float, np.float64, np.float32}:
        return pl.Series(name, values, dtype=pl.Float64)
    if kinds <= {int, np.int64, np.int32}:
        return pl.Series(name, values, dtype=pl.Int64)
    if kinds <= {str}:
        return pl.Series(name, values, dtype=pl.String)
    return None


def write_csv(path: str | Path, header: Sequence[str], columns: Sequence[Sequence[object]]) -> int:
    """Write equal-length columns under a header; floats with 6 decimals (micrometres/µs).

    Columns are lists or numpy arrays; one kind per column (floats, ints or text) goes through
    polars, a column mixing kinds is written by the csv module, value by value."""
    n = len(columns[0]) if columns else 0
    series = [_series(h, c) for h, c in zip(header, columns, strict=False)] if n else []
    if n and all(s is not None for s in series) and len(set(header)) == len(header):
        import polars as pl

        pl.DataFrame(series).write_csv(path, float_precision=6, line_terminator="\n")
        return n
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        for k in range(n):
            w.writerow(
                [_fmt(c[k]) if isinstance(c[k], float | np.floating) else c[k] for c in columns]
            )
    return n


def read_pose_csv(path: str | Path) -> dict[str, NDArray[np.float64]]:
    """POSE.csv (t,x,y,z,heading_deg,pitch_deg,roll_deg) as float columns."""
    path = Path(path)
    got = _polars_frame(path, POSE_COLUMNS)
    if got is not None:
        cols = {c: _float_column(got[1], c) for c in POSE_COLUMNS}
        if all(v is not None for v in cols.values()):
            return cols  # type: ignore[return-value]
    return _read_pose_rows(path)


def _read_pose_rows(path: Path) -> dict[str, NDArray[np.float64]]:
    """read_pose_csv row by row: names the first bad line and column."""
    header, rows, fh = _open_csv(path, POSE_COLUMNS)
    col = {c: header.index(c) for c in POSE_COLUMNS}
    out: dict[str, list[float]] = {c: [] for c in POSE_COLUMNS}
    try:
        for line_no, row in enumerate(rows, start=2):
            if not row:
                continue
            for c in POSE_COLUMNS:
                out[c].append(_float(row[col[c]], f"{path}:{line_no}", c))
    finally:
        fh.close()  # type: ignore[attr-defined]
    return {c: np.array(v) for c, v in out.items()}
