"""The paper's Table 2 for any stored run: pose error against a reference, per axis.

Reference: the simulator's ``truth_pose.csv`` or an imported IMU / total-station CSV with its
own timestamps (header ``t`` in seconds, plus any of ``x,y,z`` (m) and ``heading_deg,
pitch_deg,roll_deg``; ``x_m`` etc. accepted; an optional ``group`` / ``station`` column names
the survey point). ``t`` is seconds after ``epoch_ns`` (0: Unix seconds).

Alignment by time: each pose at time t is compared with the reference linearly interpolated
at t between its neighbours t_a <= t <= t_b (an exact match needs no neighbour),
    r(t) = r_a + w (r_b - r_a),  w = (t - t_a) / (t_b - t_a),
only when t_b - t_a <= max_ref_gap_s; angles interpolate along the short way round.
Errors e = pose - reference; angle errors wrapped to [-180, 180) deg.

Per axis (x, y, z, heading, pitch, roll) and for the 3-D position ("xyz", e = |p - r|):
    max_abs = max |e|, mean_abs = mean |e|, bias = mean e, rmse = sqrt(mean e^2),
    p95_abs = 95th percentile of |e| (linear interpolation between order statistics).
"""

from __future__ import annotations

import io
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import polars as pl

from roadtwin.errors import InputError

AXES = ("x", "y", "z", "heading", "pitch", "roll")
POS_AXES = ("x", "y", "z")
ANGLE_AXES = ("heading", "pitch", "roll")
#: Pose column of each axis.
POSE_COL = {
    "x": "x_m", "y": "y_m", "z": "z_m",
    "heading": "heading_deg", "pitch": "pitch_deg", "roll": "roll_deg",
}  # fmt: skip
#: A reference sample this close to a pose (ns) is an exact match (no interpolation).
EXACT_NS = 1_000
#: Largest interval between the two reference samples a pose is interpolated between (s).
from roadtwin.stats.defaults import MAX_REF_GAP_S  # noqa: E402 (the CLI parser's default too)

#: Poses aligned per piece by :func:`align_chunked` (bounds the memory of a long run).
CHUNK_ROWS = 125_000
#: Bytes of a reference CSV parsed at a time (bounds the memory of a week's reference).
CSV_BLOCK_BYTES = 16 * 2**20
#: A station is a run of reference samples without motion at least this long (s); as
#: ``roadtwin evaluate`` (roadtwin.evaluate.STATION_MIN_S).
STATION_MIN_S = 3.0


def read_reference(
    path: str | Path, epoch_ns: int = 0, spill_dir: str | Path | None = None
) -> pl.LazyFrame:
    """Reference CSV -> lazy frame t_ns, ref_<axis>... and group (null when absent), in time
    order. ``spill_dir``: the CSV is parsed once into Parquet there (and read from it)."""
    lf = pl.scan_csv(path, infer_schema_length=1000)
    cols = lf.collect_schema().names()
    if "t" not in cols:
        raise InputError(str(path), "reference CSV needs a 't' column (seconds)")
    exprs = [(pl.col("t").cast(pl.Float64) * 1e9).round().cast(pl.Int64).alias("t_rel_ns")]
    found = []
    for axis in AXES:
        for name in (POSE_COL[axis], axis):
            if name in cols:
                exprs.append(pl.col(name).cast(pl.Float64).alias(f"ref_{axis}"))
                found.append(axis)
                break
    if not found:
        raise InputError(
            str(path), "reference CSV has none of x,y,z,heading_deg,pitch_deg,roll_deg"
        )
    gcol = next((g for g in ("group", "station", "point") if g in cols), None)
    exprs.append(
        pl.col(gcol).cast(pl.Utf8).alias("group") if gcol else pl.lit(None, pl.Utf8).alias("group")
    )

    def shaped(raw: pl.LazyFrame) -> pl.LazyFrame:
        t_ns = (pl.col("t_rel_ns") + epoch_ns).alias("t_ns")
        return raw.select(exprs).with_columns(t_ns).drop("t_rel_ns")

    out = shaped(lf)
    if spill_dir is None:
        return out.sort("t_ns")
    # Parsed once, block by block; a reference written in time order (the usual case) is not
    # sorted again: sorting a week of 10 Hz samples would hold all of it in memory.
    spilled = _spill_reference(Path(path), lf.collect_schema(), shaped, Path(spill_dir))
    return out.sort("t_ns") if spilled is None else spilled


def _spill_reference(
    path: Path, schema: pl.Schema, shaped: Callable[[pl.LazyFrame], pl.LazyFrame], folder: Path
) -> pl.LazyFrame | None:
    """The reference CSV parsed block by block, ``shaped`` and written as Parquet parts in
    ``folder``; sorted into one part when it is not in time order. None: no rows."""
    parts: list[Path] = []
    in_order, last = True, None
    for block in _csv_blocks(path, schema):
        df = shaped(block.lazy()).collect()
        if df.height == 0:
            continue
        t = df["t_ns"]
        in_order &= not (t.diff() < 0).any() and (last is None or not t[0] < last)
        last = t[-1]
        parts.append(folder / f"reference-{len(parts):06d}.parquet")
        df.write_parquet(parts[-1], compression="lz4")
    if not parts:
        return None
    if not in_order:
        ref_path = folder / "reference-sorted.parquet"
        pl.read_parquet(parts).sort("t_ns").write_parquet(ref_path, compression="lz4")
        return pl.scan_parquet(ref_path)
    return pl.scan_parquet(parts)


def _csv_blocks(path: Path, schema: pl.Schema) -> Iterator[pl.DataFrame]:
    """A CSV file in blocks of whole lines (about :data:`CSV_BLOCK_BYTES` each), each parsed by
    polars with ``schema`` (the one inferred for the whole file): the same rows as one read,
    without mapping the whole file into memory."""
    with open(path, "rb") as fh:
        header = fh.readline()
        rest = b""
        while block := fh.read(CSV_BLOCK_BYTES):
            block = rest + block
            cut = block.rfind(b"\n") + 1
            rest = block[cut:]  # the last line, maybe not complete yet
            if cut:
                yield pl.read_csv(io.BytesIO(header + block[:cut]), schema=schema)
        if rest.strip():
            yield pl.read_csv(io.BytesIO(header + rest), schema=schema)


def _wrap(e: pl.Expr) -> pl.Expr:
    """Angle difference wrapped to [-180, 180) deg."""
    return (e + 180.0) % 360.0 - 180.0


def align(
    pose: pl.LazyFrame, ref: pl.LazyFrame, max_ref_gap_s: float = MAX_REF_GAP_S
) -> pl.LazyFrame:
    """Poses with the reference interpolated at their times and errors ``e_<axis>``.

    Axes missing from the reference are left out. Poses outside the reference or in a gap
    of it wider than ``max_ref_gap_s`` are dropped.
    """
    ref_axes = [
        c.removeprefix("ref_") for c in ref.collect_schema().names() if c.startswith("ref_")
    ]
    r = ref.with_columns(pl.col("t_ns").alias("t_ref_ns"))
    p = pose.sort("t_ns")
    a = p.join_asof(r, on="t_ns", strategy="backward")
    b = p.select("t_ns").join_asof(r, on="t_ns", strategy="forward")
    b = b.rename({c: f"{c}_b" for c in b.collect_schema().names() if c != "t_ns"})
    # join_asof keeps the left order: the two frames line up row by row.
    j = pl.concat([a, b.drop("t_ns")], how="horizontal")
    span = (pl.col("t_ref_ns_b") - pl.col("t_ref_ns")).cast(pl.Float64)
    exact_a = (pl.col("t_ns") - pl.col("t_ref_ns")).abs() <= EXACT_NS
    exact_b = (pl.col("t_ref_ns_b") - pl.col("t_ns")).abs() <= EXACT_NS
    w = (
        pl.when(exact_a).then(0.0)
        .when(exact_b).then(1.0)
        .otherwise((pl.col("t_ns") - pl.col("t_ref_ns")).cast(pl.Float64) / span)
    )  # fmt: skip
    ok = (
        exact_a.fill_null(False)
        | exact_b.fill_null(False)
        | (
            pl.col("t_ref_ns").is_not_null()
            & pl.col("t_ref_ns_b").is_not_null()
            & (span <= max_ref_gap_s * 1e9)
        )
    )
    out = j.with_columns(w.alias("_w")).filter(ok)
    exprs = []
    for axis in ref_axes:
        ra, rb = pl.col(f"ref_{axis}"), pl.col(f"ref_{axis}_b")
        if axis in ANGLE_AXES:
            d = pl.when(pl.col("_w") == 0.0).then(0.0).otherwise(_wrap(rb - ra))
            rv = ra + pl.col("_w") * d
            exprs.append(_wrap(pl.col(POSE_COL[axis]) - rv).alias(f"e_{axis}"))
        else:
            rv = pl.when(pl.col("_w") == 0.0).then(ra).otherwise(ra + pl.col("_w") * (rb - ra))
            exprs.append((pl.col(POSE_COL[axis]) - rv).alias(f"e_{axis}"))
        exprs.append(rv.alias(f"r_{axis}"))
    grp = pl.when(pl.col("_w") <= 0.5).then(pl.col("group")).otherwise(pl.col("group_b"))
    out = out.with_columns(*exprs, grp.alias("group"))
    if all(a in ref_axes for a in POS_AXES):
        out = out.with_columns(
            (pl.col("e_x") ** 2 + pl.col("e_y") ** 2 + pl.col("e_z") ** 2).sqrt().alias("e_xyz")
        )
    keep = ["site", "machine", "t_ns", "quality", "group"]
    keep += [c for c in out.collect_schema().names() if c.startswith(("e_", "r_"))]
    keep += [POSE_COL[a] for a in AXES]
    return out.select(keep)


def align_chunked(
    pose: pl.LazyFrame, ref: pl.LazyFrame, max_ref_gap_s: float, spill_dir: Path,
    chunk_rows: int | None = None,
) -> pl.LazyFrame:  # fmt: skip
    """:func:`align` piece by piece in time, written to Parquet in ``spill_dir``: the same rows.

    The poses are cut into runs of ``chunk_rows`` by time; each run is aligned against the
    slice of the reference from the last sample at or before its first pose to the first
    sample at or after its last one (every asof neighbour a pose of the run can have), so no
    more than one run and its slice are ever in memory. The parts are in time order.
    """
    chunk_rows = chunk_rows or CHUNK_ROWS
    ref_path = spill_dir / "reference.parquet"
    ref.sink_parquet(ref_path, compression="lz4")
    rt = pl.scan_parquet(ref_path).select("t_ns").collect()["t_ns"].to_numpy()
    if rt.size > 1 and bool(np.any(np.diff(rt) < 0)):
        pl.read_parquet(ref_path).sort("t_ns").write_parquet(ref_path)
        rt = np.sort(rt)
    pt = pose.select(pl.col("t_ns").sort()).collect(engine="streaming")["t_ns"].to_numpy()
    pieces = _pieces(pt, rt, chunk_rows)
    del pt, rt  # a week's times: 96 MB not needed while the pieces are aligned
    folder = spill_dir / "aligned"
    folder.mkdir(exist_ok=True)
    parts: list[Path] = []
    ref_lf = pl.scan_parquet(ref_path)
    for k, (a, b, lo, hi) in enumerate(pieces):
        cond = pl.col("t_ns") >= a
        if b is not None:
            cond &= pl.col("t_ns") < b
        chunk = pose.filter(cond).collect(engine="streaming").lazy()
        piece = align(chunk, ref_lf.slice(lo, max(hi - lo + 1, 0)), max_ref_gap_s)
        path = folder / f"part-{k:06d}.parquet"
        piece.collect().write_parquet(path, compression="lz4")
        parts.append(path)
    if not parts:
        path = folder / "part-000000.parquet"
        align(pose, ref_lf, max_ref_gap_s).collect().write_parquet(path)
        parts.append(path)
    return pl.scan_parquet(parts)


def _pieces(
    pt: np.ndarray, rt: np.ndarray, chunk_rows: int
) -> list[tuple[int, int | None, int, int]]:
    """The pieces of :func:`align_chunked` from the sorted pose and reference times: (first
    pose time, the next piece's first time or None, first and last reference row)."""
    starts = np.unique(pt[::chunk_rows]) if pt.size else np.zeros(0, np.int64)
    out = []
    for k, a in enumerate(starts):
        b = starts[k + 1] if k + 1 < len(starts) else None
        last = pt[np.searchsorted(pt, b, "left") - 1] if b is not None else pt[-1]
        lo = min(np.searchsorted(rt, a, "right") - 1, np.searchsorted(rt, a, "left"))
        hi = max(np.searchsorted(rt, last, "left"), np.searchsorted(rt, last, "right") - 1)
        out.append((int(a), None if b is None else int(b), max(int(lo), 0),
                    min(int(hi), rt.size - 1)))  # fmt: skip
    return out


def error_stats(aligned: pl.LazyFrame, by: str | None = None) -> pl.DataFrame:
    """Tidy table: [group,] axis, n, max_abs, mean_abs, bias, rmse, p95_abs."""
    names = aligned.collect_schema().names()
    axes = [a for a in (*AXES, "xyz") if f"e_{a}" in names]
    frames = []
    for axis in axes:
        e = pl.col(f"e_{axis}")
        aggs = [
            e.count().alias("n"),
            e.abs().max().alias("max_abs"),
            e.abs().mean().alias("mean_abs"),
            e.mean().alias("bias"),
            (e**2).mean().sqrt().alias("rmse"),
            e.abs().quantile(0.95, "linear").alias("p95_abs"),
        ]
        lf = aligned.filter(e.is_not_null())
        if by is None:
            df = lf.select(aggs).with_columns(pl.lit("all").alias("group"))
        else:
            df = lf.filter(pl.col(by).is_not_null()).group_by(by).agg(aggs).rename({by: "group"})
        # one axis at a time: the quantile holds its column in memory (48 MB a week)
        frames.append(df.with_columns(pl.lit(axis).alias("axis")).collect(engine="streaming"))
    out = pl.concat(frames, how="diagonal")
    return out.select("group", "axis", "n", "max_abs", "mean_abs", "bias", "rmse", "p95_abs").sort(
        ["group", "axis"], maintain_order=True
    )


def station_groups(ref: pl.LazyFrame, min_s: float = STATION_MIN_S) -> pl.LazyFrame:
    """Reference with ``group`` = "S<k>" for the samples of its k-th stop (a run of samples
    without motion lasting >= min_s), "S<k>@end" marking the run's last sample (the epoch
    ``roadtwin evaluate`` scores a station at), null while moving."""
    df = ref.select("t_ns", *[f"ref_{a}" for a in POS_AXES]).collect()
    t = df["t_ns"].to_numpy()
    pos = np.stack([df[f"ref_{a}"].to_numpy() for a in POS_AXES], axis=1)
    moving = np.r_[True, np.any(np.abs(np.diff(pos, axis=0)) > 1e-9, axis=1)]
    run_start = np.maximum.accumulate(np.where(moving, np.arange(t.size), 0))
    last = np.r_[moving[1:], True]
    long_enough = (t - t[run_start]) / 1e9 >= min_s
    ends = np.flatnonzero(last & long_enough)
    labels = np.full(t.size, None, dtype=object)
    for k, e in enumerate(ends, 1):
        labels[run_start[e] : e] = f"S{k}"
        labels[e] = f"S{k}@end"
    g = pl.Series("group", labels.tolist(), dtype=pl.Utf8)
    return ref.collect().with_columns(g).lazy()


def table2(
    pose: pl.LazyFrame,
    ref: pl.LazyFrame,
    *,
    group: str = "all",
    skip_s: float = 0.0,
    good_only: bool = False,
    max_ref_gap_s: float = MAX_REF_GAP_S,
    spill_dir: str | Path | None = None,
) -> tuple[pl.DataFrame, pl.LazyFrame]:
    """(error table, aligned frame). ``group``: "all", "station" (stops of the reference, plus
    "stations@end": every stop at its last sample) or "reference" (the reference's group
    column). ``skip_s``: seconds after the first pose left out (filter convergence).
    ``spill_dir``: the alignment runs piece by piece (:func:`align_chunked`) into Parquet
    there, and the statistics read it back: memory stays bounded for a week of poses."""
    if good_only:
        pose = pose.filter(pl.col("quality") == "ok")
    if skip_s > 0 and spill_dir is not None:  # the first pose of all, not of a piece
        first = pose.select(pl.col("t_ns").min()).collect(engine="streaming").item()
        if first is not None:
            pose = pose.filter(pl.col("t_ns") >= first + int(skip_s * 1e9))
    elif skip_s > 0:
        pose = pose.filter(pl.col("t_ns") >= pl.col("t_ns").min() + int(skip_s * 1e9))
    if group == "station":
        ref = station_groups(ref)
    if spill_dir is not None:
        aligned = align_chunked(pose, ref, max_ref_gap_s, Path(spill_dir))
    else:
        aligned = align(pose, ref, max_ref_gap_s)
    overall = error_stats(aligned)
    if group == "all":
        return overall, aligned
    per = error_stats(aligned.with_columns(pl.col("group").str.replace("@end", "")), by="group")
    parts = [overall, per]
    if group == "station":
        ends = aligned.filter(pl.col("group").str.ends_with("@end")).with_columns(
            pl.lit("stations@end").alias("group")
        )
        parts.append(error_stats(ends, by="group"))
    return pl.concat(parts), aligned
