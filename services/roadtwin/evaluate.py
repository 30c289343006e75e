"""Accuracy report: the paper's Table 2 experiment in simulation (`roadtwin evaluate`).

For every solver (chan / taylor / chan-taylor) x filter (none / kf / mckf), in line of sight and
with the NLOS channel, it simulates the site, locates every tag, fits the machine pose and prints
per-axis tag position errors, machine position and angle errors, and the snapshot RMSE against
the Cramér-Rao lower bound of the geometry at the true positions.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from roadtwin.config import ROADHEADER
from roadtwin.formats import AnchorSet, FixTable, TdoaTable
from roadtwin.geometry.crlb import crlb_covariance
from roadtwin.locator.batch import FILTERS, SOLVERS, Fixes, LocateOptions, locate_table
from roadtwin.pose_fusion.batch import poses_from_fixes
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.files import build_scenario
from roadtwin.sim.generate import Simulation, TdoaRows, simulate, sync_frames
from roadtwin.sim.site import PAPER_ROADWAY

if TYPE_CHECKING:
    from roadtwin.geometry.machine_filter import FilterParams

FloatArray = NDArray[np.float64]

#: Filters need a moment to converge from their first fix; errors are scored after this (s).
SETTLE_S = 2.0
#: The paper lab as a roadway for the machine pose filter (the default site's): the room's
#: floor (z = 0) along x, 3 m wide and high; the machine centre stands 0.7 m over it
#: (sim.site.PAPER_CENTRE_YZ_M).
LAB_ROADWAY = PAPER_ROADWAY
LAB_ORIGIN_HEIGHT_M = 0.7
#: The filters run with the roadheader preset (roadtwin.config.ROADHEADER): process noise
#: (white-acceleration PSD, m^2/s^3) and velocity std of a new or restarted track (m/s).
ROADHEADER_ACCEL_PSD = ROADHEADER.accel_psd_m2ps3
ROADHEADER_SPEED_SIGMA_MPS = ROADHEADER.speed_sigma_mps
#: The paper samples its stop stations (Table 1-2): a station is a run of truth poses that
#: did not move for at least this long; it is scored at the run's last epoch (s).
STATION_MIN_S = 3.0


@dataclass(frozen=True)
class Score:
    """Errors of one run. Position errors in metres, angles in degrees."""

    solver: str
    filter: str
    channel: str
    tag_rmse_xyz_m: FloatArray  # (3,)
    tag_rmse_m: float
    crlb_rmse_m: float
    machine_max_abs_xyz_m: FloatArray  # (3,)
    machine_rmse_m: float
    angle_max_abs_deg: FloatArray  # (3,) heading, pitch, roll
    angle_rmse_deg: FloatArray  # (3,)
    n_fixes: int
    station_max_abs_xyz_m: FloatArray  # (3,) machine position at the stop stations
    station_angle_max_abs_deg: FloatArray  # (3,)


def anchor_set(sim: Simulation) -> AnchorSet:
    sc = sim.scenario
    return AnchorSet(frame=sc.frame, ids=sc.anchor_ids, positions_m=sc.anchor_positions,
                     roadway=sc.roadway)


def tdoa_table(rows: TdoaRows) -> TdoaTable:
    return TdoaTable(
        t_s=rows.t_s,
        tag=np.asarray(rows.tag_ids)[rows.tag],
        anchor_a=rows.anchor_a.astype(np.int64),
        anchor_b=rows.anchor_b.astype(np.int64),
        tdoa_m=rows.tdoa_m,
    )


def tag_truth(sim: Simulation) -> dict[tuple[str, float], FloatArray]:
    rec = sim.records
    names = np.asarray(rec.tag_ids)[rec.tag]
    return {(n, t): p for n, t, p in zip(names, rec.t_s, sim.truth.tag_pos_m, strict=True)}


def crlb_of_truth(sim: Simulation, sigma_toa_m: float) -> float:
    """sqrt(mean trace CRLB) over the blinks heard by >= 4 anchors (reference = first heard)."""
    rec = sim.records
    pos = sim.scenario.anchor_positions
    total, count = 0.0, 0
    for m in np.unique(rec.heard.sum(axis=1)):
        if m < 4:
            continue
        sel = np.flatnonzero(rec.heard.sum(axis=1) == m)
        order = np.argsort(~rec.heard[sel], axis=1, kind="stable")[:, :m]  # heard anchors first
        anchors = pos[order]
        cov = crlb_covariance(sim.truth.tag_pos_m[sel], anchors, sigma_toa_m)
        tr = np.trace(cov, axis1=-2, axis2=-1)
        total += float(np.sum(tr[np.isfinite(tr)]))
        count += int(np.count_nonzero(np.isfinite(tr)))
    return float(np.sqrt(total / max(count, 1)))


def score_run(
    sim: Simulation, fixes: Fixes, solver: str, filt: str, channel: str, crlb_m: float
) -> Score:
    truth = tag_truth(sim)
    keep = fixes.t_s >= SETTLE_S
    err = np.array(
        [fixes.pos_m[k] - truth[(fixes.tag[k], fixes.t_s[k])] for k in np.flatnonzero(keep)]
    ).reshape(-1, 3)
    tag_rmse_xyz = np.sqrt(np.mean(err**2, axis=0))
    machine = sim.scenario.machines[0]
    body = {k: np.asarray(v, dtype=float) for k, v in machine.tags.items()}
    table = poses_from_fixes(
        FixTable(fixes.t_s, fixes.tag, fixes.pos_m, {}), body, method="rigid", max_gap_s=0.5
    )
    t_true = sim.truth.pose_t_s[machine.id]
    idx = np.searchsorted(t_true, table.t_s)
    idx = np.clip(idx, 0, t_true.size - 1)
    ok = (np.abs(t_true[idx] - table.t_s) < 1e-9) & (table.t_s >= SETTLE_S)
    dpos = table.fit.t[ok] - sim.truth.pose_pos_m[machine.id][idx[ok]]
    ang = np.stack([table.fit.heading_deg, table.fit.pitch_deg, table.fit.roll_deg], axis=1)
    dang = ang[ok] - sim.truth.pose_angles_deg[machine.id][idx[ok]]
    dang = (dang + 180.0) % 360.0 - 180.0
    st = stations(t_true, sim.truth.pose_pos_m[machine.id])
    at = np.isin(idx[ok], st)
    nan3 = np.full(3, np.nan)
    st_pos = np.max(np.abs(dpos[at]), axis=0) if np.any(at) else nan3
    st_ang = np.max(np.abs(dang[at]), axis=0) if np.any(at) else nan3
    return Score(
        solver=solver,
        filter=filt,
        channel=channel,
        tag_rmse_xyz_m=tag_rmse_xyz,
        tag_rmse_m=float(np.sqrt(np.sum(tag_rmse_xyz**2))),
        crlb_rmse_m=crlb_m,
        machine_max_abs_xyz_m=np.max(np.abs(dpos), axis=0),
        machine_rmse_m=float(np.sqrt(np.mean(np.sum(dpos**2, axis=1)))),
        angle_max_abs_deg=np.max(np.abs(dang), axis=0),
        angle_rmse_deg=np.sqrt(np.mean(dang**2, axis=0)),
        n_fixes=int(keep.sum()),
        station_max_abs_xyz_m=st_pos,
        station_angle_max_abs_deg=st_ang,
    )


def stations(t_s: FloatArray, pos_m: FloatArray) -> NDArray[np.int_]:
    """Indices of the last epoch of every run of >= STATION_MIN_S without motion."""
    moving = np.r_[True, np.any(np.abs(np.diff(pos_m, axis=0)) > 1e-9, axis=1)]
    run_start = np.maximum.accumulate(np.where(moving, np.arange(t_s.size), 0))
    last = np.r_[moving[1:], True]  # the epoch before motion resumes (or the end)
    long_enough = t_s - t_s[run_start] >= STATION_MIN_S
    return np.flatnonzero(last & long_enough)


def run_matrix(
    scenario: str = "paper-lab", duration_s: float | None = None, seed: int = 7,
    sigma_toa_m: float = ChannelConfig.sigma_toa_m, solvers: tuple[str, ...] = SOLVERS,
    filters: tuple[str, ...] = FILTERS,
) -> list[Score]:  # fmt: skip
    sc = build_scenario(scenario.replace("-", "_"))
    scores = []
    for channel, cfg in (
        ("LOS", ChannelConfig.los(sigma_toa_m)),
        ("NLOS", ChannelConfig(sigma_toa_m=sigma_toa_m)),
    ):
        sim = simulate(sc, duration_s, seed, cfg)
        table = tdoa_table(sync_frames(sim.records))
        crlb_m = crlb_of_truth(sim, sigma_toa_m)
        for solver in solvers:
            for filt in filters:
                scores.append(score_simulation(sim, solver, filt, channel, sigma_toa_m,
                                               crlb_m, table))  # fmt: skip
    return scores


def score_simulation(
    sim: Simulation, solver: str, filt: str, channel: str = "",
    sigma_toa_m: float = ChannelConfig.sigma_toa_m, crlb_m: float = float("nan"),
    table: TdoaTable | None = None,
) -> Score:  # fmt: skip
    """One cell of the report: ``sim``'s frames located by ``solver`` x ``filt`` (roadheader
    process noise), the machine fitted, scored against the truth. The long-run test scores
    each lap of the live chain against this on the same simulated data."""
    opts = LocateOptions(
        solver=solver,
        filter=filt,
        sigma_toa_m=sigma_toa_m,
        accel_psd_m2ps3=ROADHEADER_ACCEL_PSD,
        speed_sigma_mps=ROADHEADER_SPEED_SIGMA_MPS,
    )
    if table is None:
        table = tdoa_table(sync_frames(sim.records))
    fixes = locate_table(table, anchor_set(sim), opts)
    return score_run(sim, fixes, solver, filt, channel, crlb_m)


def format_table(scores: list[Score]) -> str:
    head = (
        f"{'channel':7} {'solver':11} {'filter':6} | {'tag RMSE x/y/z (cm)':>20} {'RMSE':>6} "
        f"{'CRLB':>6} {'ratio':>5} | {'machine max |err| x/y/z (cm)':>28} | "
        f"{'angle max |err| h/p/r (deg)':>27} {'angle RMSE h/p/r':>17} | "
        f"{'stations: max |err| x/y/z cm':>28} {'h/p/r deg':>17}"
    )
    lines = [head, "-" * len(head)]
    for s in scores:
        lines.append(
            f"{s.channel:7} {s.solver:11} {s.filter:6} | "
            f"{'/'.join(f'{100 * v:5.2f}' for v in s.tag_rmse_xyz_m):>20} "
            f"{100 * s.tag_rmse_m:6.2f} {100 * s.crlb_rmse_m:6.2f} "
            f"{s.tag_rmse_m / s.crlb_rmse_m:5.2f} | "
            f"{'/'.join(f'{100 * v:6.2f}' for v in s.machine_max_abs_xyz_m):>28} | "
            f"{'/'.join(f'{v:5.2f}' for v in s.angle_max_abs_deg):>27} "
            f"{'/'.join(f'{v:4.2f}' for v in s.angle_rmse_deg):>17} | "
            f"{'/'.join(f'{100 * v:5.2f}' for v in s.station_max_abs_xyz_m):>28} "
            f"{'/'.join(f'{v:5.2f}' for v in s.station_angle_max_abs_deg):>17}"
        )
    return "\n".join(lines)


def run_report(scenario: str = "paper-lab", duration_s: float | None = None, seed: int = 7,
               sigma_toa_m: float = ChannelConfig.sigma_toa_m) -> str:  # fmt: skip
    scores = run_matrix(scenario, duration_s, seed, sigma_toa_m)
    fscores = []
    if scenario.replace("-", "_") == "paper_lab":
        sc = build_scenario("paper_lab")
        for channel, cfg in (("LOS", ChannelConfig.los(sigma_toa_m)),
                             ("NLOS", ChannelConfig(sigma_toa_m=sigma_toa_m))):  # fmt: skip
            sim = simulate(sc, duration_s, seed, cfg)
            table = tdoa_table(sync_frames(sim.records))
            for plc in (True, False):
                fscores.append(score_filter(
                    sim, f"{channel} {'with' if plc else 'without'} the PLC", plc, sigma_toa_m,
                    LAB_ROADWAY, LAB_ORIGIN_HEIGHT_M, table))  # fmt: skip
    ratio = {}
    for ch in ("NLOS",):
        kf = next(s for s in scores if s.channel == ch and s.solver == "chan-taylor"
                  and s.filter == "kf")  # fmt: skip
        mc = next(s for s in scores if s.channel == ch and s.solver == "chan-taylor"
                  and s.filter == "mckf")  # fmt: skip
        ratio[ch] = mc.tag_rmse_m / kf.tag_rmse_m
    return (
        f"scenario {scenario}, seed {seed}, TOA sigma {100 * sigma_toa_m:.1f} cm; errors after "
        f"{SETTLE_S:.0f} s; CRLB = sqrt(mean trace) of the snapshot bound at the true positions; "
        f"filters with roadheader process noise q = {ROADHEADER_ACCEL_PSD} m^2/s^3; stations = "
        f"the end of each stop of >= {STATION_MIN_S:.0f} s (the paper's Table 2 points)\n"
        + format_table(scores)
        + f"\nNLOS, C-T: MCKF / KF tag RMSE = {ratio['NLOS']:.2f}"
        + ("\n\nthe machine pose filter (geometry.machine_filter) straight from the TDOAs, on "
           "the lab's floor, with and without the simulated PLC (inclinometer, track speeds):\n"
           + format_filter_table(fscores) if fscores else "")
    )


# --------------------------------------------------------------------------------------------
# The machine pose filter (issue 20): the same simulation, the pose straight from the TDOAs.


@dataclass(frozen=True)
class FilterScore:
    """Errors of the machine pose filter on one simulation (metres, degrees)."""

    label: str
    n: int
    pos_max_m: float
    pos_rmse_m: float
    z_rmse_m: float
    angle_rmse_deg: FloatArray  # (3,) heading, pitch, roll
    angle_max_abs_deg: FloatArray  # (3,)
    covered_2sigma: float  # share of |error| <= 2 sigma over the six components
    ok_share: float  # share of poses of quality "ok"


def simulated_plc_rows(sim: Simulation):  # -> PlcRows
    """The simulated machine's PLC (inclinometer with bias and noise, track speeds)."""
    from roadtwin.pose_fusion.filter_batch import PlcRows
    from roadtwin.sim.files import simulated_plc

    t, wd = simulated_plc(sim.scenario.machines[0], sim.duration_s, sim.seed)
    names = list(wd)
    return PlcRows(t, [{n: float(wd[n][i]) for n in names} for i in range(t.size)])


def score_filter(
    sim: Simulation, label: str, plc: bool, sigma_toa_m: float, roadway=None,
    origin_height_m: float | None = None, table: TdoaTable | None = None,
    params: FilterParams | None = None,
) -> FilterScore:  # fmt: skip
    """The machine pose filter on ``sim``'s frames (with the simulated PLC when ``plc``),
    scored against the truth after SETTLE_S. params: the filter's tuning (its defaults when
    None), with sigma_toa_m set to ``sigma_toa_m``."""
    from roadtwin.geometry.machine_filter import FilterParams
    from roadtwin.pose_fusion.filter_batch import filter_poses
    from roadtwin.sim.machine_dynamics import DEFAULT_PARAMS

    machine = sim.scenario.machines[0]
    body = {k: np.asarray(v, dtype=float) for k, v in machine.tags.items()}
    if table is None:
        table = tdoa_table(sync_frames(sim.records))
    out = filter_poses(table, anchor_set(sim), body, simulated_plc_rows(sim) if plc else None,
                       roadway, origin_height_m, DEFAULT_PARAMS.track_gauge_m,
                       replace(params or FilterParams(), sigma_toa_m=sigma_toa_m))
    tt = sim.truth.pose_t_s[machine.id]
    idx = np.clip(np.searchsorted(tt, out.t_s - 1e-9), 0, tt.size - 1)
    ok = (np.abs(tt[idx] - out.t_s) < 1e-6) & (out.t_s >= SETTLE_S)
    dp = out.pos_m[ok] - sim.truth.pose_pos_m[machine.id][idx[ok]]
    da = (out.angles_deg[ok] - sim.truth.pose_angles_deg[machine.id][idx[ok]] + 180.0) % 360.0 - 180.0
    en = np.linalg.norm(dp, axis=1)
    cov = np.mean(np.concatenate([np.abs(dp) <= 2 * out.sigma_m[ok],
                                  np.abs(da) <= 2 * out.sigma_deg[ok]], axis=1))  # fmt: skip
    q = np.array(out.quality)[ok]
    return FilterScore(label, int(ok.sum()), float(en.max()), float(np.sqrt(np.mean(en**2))),
                       float(np.sqrt(np.mean(dp[:, 2] ** 2))), np.sqrt(np.mean(da**2, axis=0)),
                       np.max(np.abs(da), axis=0), float(cov), float(np.mean(q == "ok")))  # fmt: skip


def format_filter_table(scores: list[FilterScore]) -> str:
    head = (f"{'machine pose filter':28} | {'n':>5} {'pos max':>8} {'RMSE':>6} {'z RMSE':>7} (cm) | "
            f"{'angle RMSE h/p/r':>17} {'max |err| h/p/r':>18} (deg) | {'<=2 sigma':>9} {'ok':>5}")
    lines = [head, "-" * len(head)]
    for s in scores:
        lines.append(
            f"{s.label:28} | {s.n:5d} {100 * s.pos_max_m:8.2f} {100 * s.pos_rmse_m:6.2f} "
            f"{100 * s.z_rmse_m:7.2f}      | {'/'.join(f'{v:5.2f}' for v in s.angle_rmse_deg):>17} "
            f"{'/'.join(f'{v:5.2f}' for v in s.angle_max_abs_deg):>18}       | "
            f"{s.covered_2sigma:9.2f} {s.ok_share:5.2f}")
    return "\n".join(lines)
