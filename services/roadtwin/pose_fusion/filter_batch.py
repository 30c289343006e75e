"""Offline machine pose filter: the body tags' TDOA rows (+ PLC rows) -> poses.

`roadtwin pose --body BODY.json --anchors ANCHORS.json --tdoa TDOA.csv [--plc PLC.csv]`.
The rows of the body's tags are grouped into frames (one blink of one tag against its
reference anchor; an asynchronous pair is a frame of two anchors, `roadtwin.tdoa_frames.group_frames`),
the frames into epochs (the body tags' frames within EPOCH_WINDOW_S of the first, each tag
once), and epochs and PLC samples are fed to `geometry.machine_filter.MachinePoseFilter` in
time order; every epoch gives one pose row. PLC samples are screened first
(`geometry.plc_screen.PlcScreen`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import InputError
from roadtwin.formats import AnchorSet, TdoaTable
from roadtwin.geometry.machine_filter import FilterParams, MachinePoseFilter, UwbFrames, UwbResult
from roadtwin.geometry.plc_screen import PlcScreen
from roadtwin.geometry.roadway import Roadway
from roadtwin.tdoa_frames import group_frames

FloatArray = NDArray[np.float64]

#: Frames of the body tags this close in time (s) after an epoch's first form the epoch.
EPOCH_WINDOW_S = 0.05

#: Pose quality bounds (docs/quality.md): "ok" needs 1-sigma within these ...
SIGMA_OK_M = 0.05
SIGMA_OK_DEG = 1.0
#: ... "bad" beyond these (or an epoch that contradicts the filter for longer than 1 s).
SIGMA_BAD_M = 0.15
SIGMA_BAD_DEG = 5.0


@dataclass
class PlcRows:
    """PLC.csv long form, grouped into samples: t_s (S,), values [{name: value}]."""

    t_s: FloatArray
    values: list[dict[str, float]]


@dataclass
class FilterPoseTable:
    """Poses of the filter, one per epoch; sigma (N, 3) m and deg; inputs and flags per row."""

    t_s: FloatArray
    pos_m: FloatArray
    angles_deg: FloatArray
    sigma_m: FloatArray
    sigma_deg: FloatArray
    bias_deg: FloatArray
    quality: list[str]
    inputs: list[list[str]]
    flags: list[list[str]]
    counters: dict[str, int] = field(default_factory=dict)


#: A tilt within this of the roadway's max_tilt_deg (deg) is held there by the constraint (M3),
#: not by the data: flag ``tilt_limit`` (live lab: 11 deg for 3 s at a start, sigma 0.6 deg,
#: "ok", against a level machine).
TILT_LIMIT_MARGIN_DEG = 0.5


def uwb_flags(r: UwbResult, filt: MachinePoseFilter) -> list[str]:
    """The flags of a pose from its UWB epoch: ``uwb_contradicts``, ``reinit``,
    ``outside_roadway`` when a body tag is outside the roadway by more than
    outside_restart_m (the state is wrong; the filter restarts at the next epoch), and
    ``tilt_limit`` when the pitch or roll is at the roadway's tilt limit."""
    out = [f for f, on in (("uwb_contradicts", r.contradicts), ("reinit", r.reinit)) if on]
    if filt.outside_m() > filt.params.outside_restart_m:
        out.append("outside_roadway")
    if filt.tilt_margin_deg() < TILT_LIMIT_MARGIN_DEG:
        out.append("tilt_limit")
    return out


def quality_of(sigma_m: FloatArray, sigma_deg: FloatArray, flags: list[str]) -> str:
    """ok / degraded / bad of a filter pose (docs/quality.md)."""
    sm, sd = float(np.max(sigma_m)), float(np.max(sigma_deg))
    if not (np.isfinite(sm) and np.isfinite(sd)) or sm > SIGMA_BAD_M or sd > SIGMA_BAD_DEG:
        return "bad"
    if "outside_roadway" in flags:
        return "bad"
    if "uwb_contradicts" in flags and "uwb_silent" in flags:
        return "bad"
    if sm > SIGMA_OK_M or sd > SIGMA_OK_DEG or any(
            f in flags for f in ("uwb_contradicts", "reinit", "tilt_limit")) or any(
            f.startswith("stale_tag") for f in flags):  # fmt: skip
        return "degraded"
    return "ok"


def read_plc_csv(path: str | Path) -> PlcRows:
    """PLC.csv `t,name,value` (long form); rows of one t form one sample. Non-numeric values
    are kept as NaN (the screen refuses them)."""
    import csv

    p = Path(path)
    try:
        fh = open(p, newline="", encoding="utf-8")
    except OSError as exc:
        raise InputError(str(p), f"cannot read: {exc.strerror or exc}") from None
    with fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader, [])]
        for c in ("t", "name", "value"):
            if c not in header:
                raise InputError(str(p), f"missing column {c}; header is {','.join(header)}")
        it, iname, ival = header.index("t"), header.index("name"), header.index("value")
        samples: dict[float, dict[str, float]] = {}
        for n, row in enumerate(reader, start=2):
            if not row:
                continue
            try:
                t = float(row[it])
            except (ValueError, IndexError):
                raise InputError(f"{p}:{n}", "column t: not a number") from None
            try:
                v = float(row[ival])
            except (ValueError, IndexError):
                v = float("nan")
            samples.setdefault(t, {})[row[iname].strip()] = v
    ts = sorted(samples)
    return PlcRows(np.array(ts, dtype=float), [samples[t] for t in ts])


def _epochs(table: TdoaTable, anchors: AnchorSet, tags: list[str]) -> list[UwbFrames]:
    """The body tags' frames grouped into epochs (module docstring)."""
    index = {t: i for i, t in enumerate(tags)}
    mine = np.isin(table.tag, tags)
    if not np.any(mine):
        raise InputError("tdoa", f"no TDOA rows of the body's tags {', '.join(tags)}")
    sub = TdoaTable(table.t_s[mine], table.tag[mine], table.anchor_a[mine],
                    table.anchor_b[mine], table.tdoa_m[mine])  # fmt: skip
    tag_idx = np.array([index[t] for t in sub.tag], dtype=np.int64)
    fr, _, _ = group_frames(tag_idx, sub, anchors)
    order = np.argsort(fr.t_s, kind="stable")
    out: list[UwbFrames] = []
    start = 0
    while start < order.size:
        t0 = fr.t_s[order[start]]
        seen: set[int] = set()
        end = start
        while end < order.size:
            f = order[end]
            if fr.t_s[f] - t0 > EPOCH_WINDOW_S or int(fr.tag[f]) in seen:
                break
            seen.add(int(fr.tag[f]))
            end += 1
        sel = order[start:end]
        out.append(UwbFrames(fr.tag[sel].astype(np.int_), fr.t_s[sel], fr.anchors[sel],
                             fr.d[sel], fr.valid[sel]))  # fmt: skip
        start = end
    return out


def filter_poses(
    table: TdoaTable,
    anchors: AnchorSet,
    body: Mapping[str, FloatArray],
    plc: PlcRows | None = None,
    roadway: Roadway | None = None,
    origin_height_m: float | None = None,
    track_gauge_m: float | None = None,
    params: FilterParams | None = None,
) -> FilterPoseTable:
    """Run the machine filter over a TDOA table (and PLC samples): one pose per epoch."""
    tags = list(body)
    layout = np.stack([np.asarray(body[t], dtype=float) for t in tags])
    filt = MachinePoseFilter(layout, params or FilterParams(), roadway, origin_height_m,
                             track_gauge_m)  # fmt: skip
    epochs = _epochs(table, anchors, tags)
    screen = PlcScreen()
    plc_t = plc.t_s if plc is not None else np.zeros(0)
    j = 0
    rows_t, rows_p, rows_a, rows_sm, rows_sd, rows_b = [], [], [], [], [], []
    quality, inputs, flags_all = [], [], []
    plc_flags: list[str] = []
    for ep in epochs:
        t = float(np.max(ep.t_s))
        while j < plc_t.size and plc_t[j] <= t:
            assert plc is not None
            res = screen.take(float(plc_t[j]), plc.values[j])
            plc_flags += [f for f in res.flags if f not in plc_flags]
            if res.inclinometer is not None and not filt.update_inclinometer(
                    float(plc_t[j]), *res.inclinometer):  # fmt: skip
                if "inclinometer_rejected" not in plc_flags:
                    plc_flags.append("inclinometer_rejected")
            if res.tracks is not None and not filt.update_odometry(float(plc_t[j]),
                                                                   *res.tracks):  # fmt: skip
                if "odometry_rejected" not in plc_flags:
                    plc_flags.append("odometry_rejected")
            j += 1
        r = filt.update_uwb(t, ep)
        if not filt.initialised:
            continue
        flags = list(plc_flags)
        plc_flags = []
        for g in ("inclinometer", "tracks"):
            if screen.stale(g, t):
                flags.append(f"plc_stale:{g}")
        odo = screen.seen("tracks") and not screen.stale("tracks", t)
        if not odo and filt.standstill_detected(t):
            filt.update_standstill(t, detected=True)
        flags += uwb_flags(r, filt)
        missing = sorted(set(range(len(tags))) - {int(k) for k in ep.tag})
        flags += [f"stale_tag:{tags[k]}" for k in missing]
        est = filt.pose()
        rows_t.append(t)
        rows_p.append(est.p)
        rows_a.append([est.heading_deg, est.pitch_deg, est.roll_deg])
        rows_sm.append(est.sigma_m)
        rows_sd.append(est.sigma_deg)
        rows_b.append(est.bias_deg)
        quality.append(quality_of(est.sigma_m, est.sigma_deg, flags))
        inputs.append(est.inputs)
        flags_all.append(flags)
    counters = dict(filt.counters)
    counters.update({f"gate_{k}": v for k, v in filt.gate.totals().items()})
    counters.update({f"plc_{k}" if not k.startswith("plc") else k: v
                     for k, v in screen.counters.items()})  # fmt: skip

    def arr(a: list, w: int) -> FloatArray:
        return np.array(a, dtype=float).reshape(-1, w)

    return FilterPoseTable(np.array(rows_t, dtype=float), arr(rows_p, 3), arr(rows_a, 3),
                           arr(rows_sm, 3), arr(rows_sd, 3), arr(rows_b, 2), quality, inputs,
                           flags_all, counters)  # fmt: skip


#: POSE.csv columns of the filter: the contract's seven, then quality, sigmas, inputs, flags.
FILTER_POSE_COLUMNS = (
    "t", "x", "y", "z", "heading_deg", "pitch_deg", "roll_deg", "quality",
    "sigma_x_m", "sigma_y_m", "sigma_z_m", "sigma_heading_deg", "sigma_pitch_deg",
    "sigma_roll_deg", "inputs", "flags",
)  # fmt: skip


def filter_pose_files(
    body_path: Path, anchors_path: Path, tdoa_path: Path, output_path: Path,
    plc_path: Path | None = None, sigma_toa_m: float | None = None,
) -> tuple[FilterPoseTable, int]:  # fmt: skip
    """POSE.csv from BODY.json, ANCHORS.json (its roadway where given), TDOA.csv (and PLC.csv):
    the machine filter. Returns (the poses, rows written)."""
    from roadtwin.formats import (
        read_anchors,
        read_body,
        read_body_options,
        read_tdoa_csv,
        write_csv,
    )

    body = read_body(body_path)
    opts = read_body_options(body_path)
    anchors = read_anchors(anchors_path)
    table = read_tdoa_csv(tdoa_path, anchors)
    plc = read_plc_csv(plc_path) if plc_path is not None else None
    params = FilterParams() if sigma_toa_m is None else FilterParams(sigma_toa_m=sigma_toa_m)
    out = filter_poses(table, anchors, body, plc, anchors.roadway, opts.get("origin_height_m"),
                       opts.get("track_gauge_m"), params)  # fmt: skip
    cols: list[list[object]] = [out.t_s.tolist()]
    cols += [out.pos_m[:, i].tolist() for i in range(3)]
    cols += [out.angles_deg[:, i].tolist() for i in range(3)]
    cols.append(list(out.quality))
    cols += [out.sigma_m[:, i].tolist() for i in range(3)]
    cols += [out.sigma_deg[:, i].tolist() for i in range(3)]
    cols.append([";".join(i) for i in out.inputs])
    cols.append([";".join(f) for f in out.flags])
    return out, write_csv(output_path, FILTER_POSE_COLUMNS, cols)
