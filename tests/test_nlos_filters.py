"""The NLOS bar on whole simulated sites: the MCKF (tightly coupled, per-anchor kernel) against
the plain Kalman filter on the same TDOA data, through `locate_table` as `roadtwin locate` runs.

Measured (seeds 1-5, see tests/bench/bench_nlos.py for the full table): roadway NLOS MCKF/KF
0.43-0.59; indoor hall with obstacles 0.68-0.73; line of sight equal. Where the geometry has no
redundancy (4 anchors) a biased anchor cannot be out-voted and the MCKF does not win; that case
is reported by the benchmark, not hidden here.
"""

from __future__ import annotations

import numpy as np

from roadtwin.evaluate import ROADHEADER_ACCEL_PSD, anchor_set, tdoa_table
from roadtwin.locator.batch import LocateOptions, locate_table
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.files import build_scenario
from roadtwin.sim.generate import Simulation, simulate, sync_frames

SETTLE_S = 2.0


def rmse(sim: Simulation, filt: str, accel_psd: float | None) -> float:
    rows = sync_frames(sim.records)
    fixes = locate_table(tdoa_table(rows), anchor_set(sim),
                         LocateOptions(filter=filt, sigma_toa_m=0.05, accel_psd=accel_psd))  # fmt: skip
    rec = sim.records
    key = {
        (n, t): i
        for i, (n, t) in enumerate(zip(np.asarray(rec.tag_ids)[rec.tag], rec.t_s, strict=True))
    }
    keep = fixes.t_s >= SETTLE_S
    idx = np.array([key[(n, t)] for n, t in zip(fixes.tag[keep], fixes.t_s[keep], strict=True)])
    err = fixes.pos_m[keep] - sim.truth.tag_pos_m[idx]
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def test_roadway_nlos_mckf_clearly_below_kf() -> None:
    sim = simulate(build_scenario("roadway"), 60.0, 2, ChannelConfig())
    kf = rmse(sim, "kf", ROADHEADER_ACCEL_PSD)
    mc = rmse(sim, "mckf", ROADHEADER_ACCEL_PSD)
    assert mc < 0.7 * kf, (mc, kf)  # measured 0.36 m against 0.83 m


def test_cluttered_hall_obstacles_mckf_clearly_below_kf() -> None:
    obstacles_only = ChannelConfig(mean_clear_s=1e9, mean_obstructed_s=1e-9)
    sim = simulate(build_scenario("indoor"), 40.0, 1, obstacles_only)
    kf = rmse(sim, "kf", None)
    mc = rmse(sim, "mckf", None)
    assert mc < 0.8 * kf, (mc, kf)  # measured 0.15 m against 0.22 m


def test_line_of_sight_mckf_as_good_as_kf() -> None:
    sim = simulate(build_scenario("paper_lab"), 30.0, 3, ChannelConfig.los())
    kf = rmse(sim, "kf", ROADHEADER_ACCEL_PSD)
    mc = rmse(sim, "mckf", ROADHEADER_ACCEL_PSD)
    assert mc < 1.1 * kf, (mc, kf)
