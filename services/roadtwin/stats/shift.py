"""Shift report and positioning health (lazy polars plans over the frames of sources.py).

Shift report, for one machine over one shift [t0, t1):
- pose availability = sum of the intervals dt_i = t_{i+1} - t_i that start at a pose of
  quality "ok" and are not gaps (dt_i <= pose_gap_s), over the shift's length; gaps are the
  intervals between two poses longer than pose_gap_s (before the first and after the last
  pose of the shift there is no data: counted in time_unknown_s, not as a gap);
- distance advanced = s(last pose) - s(first pose) along the planned axis,
  s = (x - a_x) u_x + (y - a_y) u_y, or the chainage along the site's roadway centreline
  where it has one (geometry.roadway.station: exact on a bent axis); path length = sum of plan-view steps of the windows below;
- moving / stopped: the pose is averaged over windows of ``window_s`` (jitter of a 10 Hz pose
  averages down by sqrt(n)); a window whose mean moved more than ``moving_mps * window_s``
  from the previous window's is moving, else stopped; windows without poses are unknown;
- time cutting: intervals between samples of the PLC variable ``cutting_var`` whose value is
  above ``cutting_above`` (booleans are 1/0), each interval capped at ``plc_gap_s``;
- alarms: PLC variables whose name contains alarm / estop / emergency / fault: rising edges
  (0 -> non-zero) and time active;
- PLC outages (issue 22): a sample of quality "bad" after one that was not starts an outage,
  the next "good" sample ends it (or the shift's end): ``plc_outages`` and ``plc_outage_s``;
- commands: count per outcome; the unauthenticated (forged, unsigned) counted apart;
- the twin view's alarms (alarm_event): raised per priority, acknowledged, shelved.

Positioning health, per tag: fixes, fixes per second (n / span, and the 5th percentile of the
per-second counts), anchors heard (mean, min), share of fixes flagged NLOS, the filter's own
spread (median sqrt(trace cov)), and the noise estimated from the data: for a slowly moving
tag the second difference d2 = x_{i+1} - 2 x_i + x_{i-1} removes the motion and
var(d2) = 6 sigma^2, so sigma_axis = sqrt(mean(d2^2) / 6) (robust form: 1.4826 MAD / sqrt 6).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import polars as pl

from roadtwin.geometry.roadway import Roadway, station

#: Averaging window of the moving / stopped classification (s).
WINDOW_S = 5.0
#: A window mean moving faster than this is "moving" (m/s); a roadheader trams at < 0.1 m/s.
MOVING_MPS = 0.01
#: Largest interval between PLC samples counted as continuous (s).
PLC_GAP_S = 5.0
#: Default PLC variable and threshold of "cutting" (issue 12: cutting motor current).
from roadtwin.stats.defaults import CUTTING_ABOVE, CUTTING_VAR  # noqa: E402 (the parser's too)

#: PLC variable names containing one of these are alarms.
ALARM_WORDS = ("alarm", "estop", "emergency", "fault")
NS = 1_000_000_000


@dataclass(frozen=True)
class Axis:
    """Planned axis: origin (x0, y0), plan-view unit vector (ux, uy); or the site's roadway
    (its centreline's chainage is then the distance along the axis)."""

    x0: float = 0.0
    y0: float = 0.0
    ux: float = 1.0
    uy: float = 0.0
    roadway: Roadway | None = None


def _along(axis: Axis) -> pl.Expr:
    road = axis.roadway
    if road is not None:
        def chainage(xy: pl.Series) -> pl.Series:
            pts = np.column_stack([xy.struct.field("x_m").to_numpy(),
                                   xy.struct.field("y_m").to_numpy(), np.zeros(len(xy))])
            return pl.Series(station(road, pts).chainage_m if len(xy) else np.zeros(0))

        return pl.struct("x_m", "y_m").map_batches(chainage, return_dtype=pl.Float64)
    return (pl.col("x_m") - axis.x0) * axis.ux + (pl.col("y_m") - axis.y0) * axis.uy


def shift_pose_summary(
    pose: pl.LazyFrame, t0_ns: int, t1_ns: int, axis: Axis, pose_gap_s: float,
    window_s: float = WINDOW_S, moving_mps: float = MOVING_MPS,
) -> dict[str, float | int | None]:  # fmt: skip
    """Pose figures of one machine's shift (see the module docstring)."""
    p = pose.filter((pl.col("t_ns") >= t0_ns) & (pl.col("t_ns") < t1_ns)).sort("t_ns")
    gap_ns = int(pose_gap_s * NS)
    iv = p.with_columns(
        (pl.col("t_ns").shift(-1) - pl.col("t_ns")).alias("dt_ns"),
        _along(axis).alias("s_m"),
    )
    agg = iv.select(
        pl.len().alias("poses"),
        pl.col("dt_ns").filter((pl.col("dt_ns") <= gap_ns) & (pl.col("quality") == "ok")).sum()
        .alias("good_ns"),
        pl.col("dt_ns").filter(pl.col("dt_ns") > gap_ns).count().alias("gaps"),
        pl.col("dt_ns").filter(pl.col("dt_ns") > gap_ns).max().alias("longest_gap_ns"),
        pl.col("s_m").first().alias("s_first"),
        pl.col("s_m").last().alias("s_last"),
    ).collect(engine="streaming")  # fmt: skip
    row = agg.row(0, named=True)
    w_ns = int(window_s * NS)
    win = (
        p.with_columns(((pl.col("t_ns") - t0_ns) // w_ns).alias("w"))
        .group_by("w")
        .agg(pl.col("x_m").mean(), pl.col("y_m").mean())
        .sort("w")
        .with_columns(
            ((pl.col("x_m").diff() ** 2 + pl.col("y_m").diff() ** 2).sqrt()).alias("step_m"),
            (pl.col("w").diff() == 1).alias("adjacent"),
        )
        .collect(engine="streaming")
    )
    steps = win.filter(pl.col("adjacent"))
    moving = steps.filter(pl.col("step_m") > moving_mps * window_s)
    duration_s = (t1_ns - t0_ns) / NS
    n = int(row["poses"])
    return {
        "shift_s": duration_s,
        "poses": n,
        "pose_availability": (row["good_ns"] or 0) / NS / duration_s if duration_s else None,
        "gaps": int(row["gaps"] or 0),
        "longest_gap_s": (row["longest_gap_ns"] or 0) / NS,
        "distance_advanced_m": (row["s_last"] - row["s_first"]) if n else None,
        "path_length_m": float(moving["step_m"].sum()) if n else None,
        "time_moving_s": moving.height * window_s,
        "time_stopped_s": (steps.height - moving.height) * window_s,
        "time_unknown_s": max(duration_s - steps.height * window_s, 0.0),
    }


def shift_plc_summary(
    plc: pl.LazyFrame, t0_ns: int, t1_ns: int, cutting_var: str = CUTTING_VAR,
    cutting_above: float = CUTTING_ABOVE, plc_gap_s: float = PLC_GAP_S,
) -> tuple[dict[str, float | int], pl.DataFrame]:  # fmt: skip
    """(time cutting and alarm totals, per-alarm table name / rising_edges / active_s)."""
    gap_ns = int(plc_gap_s * NS)
    p = (
        plc.filter((pl.col("t_ns") >= t0_ns) & (pl.col("t_ns") < t1_ns))
        .sort("name", "t_ns")
        .with_columns(
            (pl.col("t_ns").shift(-1).over("name").fill_null(t1_ns) - pl.col("t_ns"))
            .clip(upper_bound=gap_ns)
            .alias("dt_ns")
        )
    )
    cut = (
        p.filter((pl.col("name") == cutting_var) & (pl.col("num_value") > cutting_above))
        .select(pl.col("dt_ns").sum())
        .collect(engine="streaming")
        .item()
    )
    alarm = pl.any_horizontal(
        [pl.col("name").str.to_lowercase().str.contains(w) for w in ALARM_WORDS]
    )
    on = pl.col("num_value").fill_null(0.0) != 0.0
    alarms = (
        p.filter(alarm)
        .with_columns(on.alias("on"))
        .with_columns(
            (pl.col("on") & ~pl.col("on").shift(1).over("name").fill_null(False)).alias("rise")
        )
        .group_by("name")
        .agg(
            pl.col("rise").sum().alias("rising_edges"),
            (pl.col("dt_ns").filter(pl.col("on")).sum() / NS).alias("active_s"),
        )
        .sort("name")
        .collect(engine="streaming")
    )
    totals = {
        "time_cutting_s": (cut or 0) / NS,
        "alarm_events": int(alarms["rising_edges"].sum()) if alarms.height else 0,
        **plc_outages(p, t1_ns),
    }
    return totals, alarms


def plc_outages(plc: pl.LazyFrame, t1_ns: int) -> dict[str, float | int]:
    """``plc_outages`` (count) and ``plc_outage_s`` (total) of the samples in ``plc``: from a
    "bad" sample after one that was not, to the next "good" one (or ``t1_ns``)."""
    q = (
        plc.group_by("t_ns").agg(pl.col("quality").first()).sort("t_ns")
        .with_columns(bad=pl.col("quality") == "bad",
                      next_good=pl.when(pl.col("quality") == "good").then(pl.col("t_ns"))
                      .backward_fill())
        .filter(pl.col("bad") & ~pl.col("bad").shift(1).fill_null(False))
        .select(pl.len().alias("n"),
                ((pl.col("next_good").fill_null(t1_ns) - pl.col("t_ns")).sum() / NS).alias("s"))
        .collect(engine="streaming")
    )  # fmt: skip
    return {"plc_outages": int(q["n"].item()), "plc_outage_s": float(q["s"].item() or 0.0)}


def shift_commands(command: pl.LazyFrame, t0_ns: int, t1_ns: int) -> dict[str, int]:
    c = (
        command.filter((pl.col("t_ns") >= t0_ns) & (pl.col("t_ns") < t1_ns))
        .group_by("command_id")
        # the first result decides a command id; a later one answers a replay ("rejected")
        .agg(pl.col("outcome").sort_by(pl.col("outcome_t_ns").fill_null(2**63 - 1)).first(),
             pl.col("authenticated").first())
        .collect()
    )
    # forged and unsigned commands (authenticated = 0) are counted apart (issue 22)
    unauth = c.filter(pl.col("authenticated") == 0) if c.height else c
    c = c.filter(pl.col("authenticated").is_null() | (pl.col("authenticated") != 0))
    out = {"commands": c.height, "commands_unauthenticated": unauth.height}
    for k in ("executed", "rejected", "failed", "pending"):
        out[f"commands_{k}"] = c.filter(pl.col("outcome") == k).height
    return out


def shift_alarms(alarm: pl.LazyFrame, t0_ns: int, t1_ns: int) -> dict[str, int]:
    """The twin view's alarm events in [t0, t1): raised (per priority), acked, shelved."""
    a = (
        alarm.filter((pl.col("t_ns") >= t0_ns) & (pl.col("t_ns") < t1_ns))
        .group_by("event", "priority")
        .len()
        .collect()
    )

    def n(event: str, priority: str | None = None) -> int:
        hit = a.filter(pl.col("event") == event)
        if priority is not None:
            hit = hit.filter(pl.col("priority") == priority)
        return int(hit["len"].sum()) if hit.height else 0

    out = {"alarms_raised": n("raise")}
    for p in ("high", "medium", "low"):
        out[f"alarms_raised_{p}"] = n("raise", p)
    out["alarms_acked"] = n("ack")
    out["alarms_shelved"] = n("shelve")
    return out


def positioning_health(fix: pl.LazyFrame) -> pl.DataFrame:
    """Per-tag health table (see the module docstring)."""
    f = fix.sort("tag", "t_ns")
    d2 = [
        (pl.col(c).shift(-1) - 2 * pl.col(c) + pl.col(c).shift(1)).over("tag").alias(f"d2_{c}")
        for c in ("x_m", "y_m", "z_m")
    ]
    per_s = (
        f.with_columns((pl.col("t_ns") // NS).alias("sec"))
        .group_by("tag", "sec")
        .len()
        .group_by("tag")
        .agg(pl.col("len").quantile(0.05, "lower").alias("fixes_per_s_p05"))
    )
    main = (
        f.with_columns(d2)
        .group_by("tag")
        .agg(
            pl.len().alias("fixes"),
            ((pl.col("t_ns").max() - pl.col("t_ns").min()) / NS).alias("span_s"),
            pl.col("n_anchors").mean().alias("anchors_mean"),
            pl.col("n_anchors").min().alias("anchors_min"),
            pl.col("flags").str.contains("nlos").mean().alias("nlos_share"),
            pl.col("sigma_m").median().alias("filter_sigma_m"),
            pl.col("residual_m").median().alias("residual_median_m"),
            *[
                ((pl.col(f"d2_{c}") ** 2).mean() / 6).sqrt().alias(f"noise_{c[0]}_m")
                for c in ("x_m", "y_m", "z_m")
            ],
            *[
                (
                    1.4826
                    * (pl.col(f"d2_{c}") - pl.col(f"d2_{c}").median()).abs().median()
                    / math.sqrt(6)
                ).alias(f"noise_robust_{c[0]}_m")
                for c in ("x_m", "y_m", "z_m")
            ],
        )
    )
    out = main.join(per_s, on="tag", how="left").with_columns(
        (pl.col("fixes") / pl.col("span_s")).alias("fixes_per_s")
    )
    return out.sort("tag").collect(engine="streaming")
