"""The NLOS bar on whole simulated sites: the MCKF chain against the plain Kalman filter on the
same TDOA data, through `locate_table` as `roadtwin locate` runs.

On synchronous frames the MCKF chain runs the NLOS mode bank (roadtwin.geometry.nlos_modes:
per-link clear/obstructed hypotheses with link bias states), which also wins where no anchor
can be out-voted (4 anchors); on asynchronous pairs the motion-compensated MC-EKF windows.
Measured MCKF/KF (seeds 1-3, tests/bench/bench_nlos.py): roadway NLOS 0.07-0.11; indoor hall
with obstacles 0.33-0.34, with obstacles and Markov episodes 0.29-0.33; paper lab (4 anchors)
NLOS 0.12-0.16; hall as asynchronous ring pairs 0.66-0.83; line of sight equal.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from roadtwin.evaluate import ROADHEADER_ACCEL_PSD, anchor_set, tdoa_table
from roadtwin.locator.batch import LocateOptions, locate_table
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.files import build_scenario
from roadtwin.sim.generate import Simulation, async_pairs, simulate, sync_frames

SETTLE_S = 2.0


def rmse(
    sim: Simulation, filt: str, accel_psd: float | None, mode: str = "sync",
    sigma_toa_m: float | None = 0.05,
) -> float:  # fmt: skip
    rows = sync_frames(sim.records) if mode == "sync" else async_pairs(sim.records)
    opts = LocateOptions(filter=filt, sigma_toa_m=sigma_toa_m, accel_psd_m2ps3=accel_psd,
                         mode=mode)  # fmt: skip
    fixes = locate_table(tdoa_table(rows), anchor_set(sim), opts)
    rec = sim.records
    keep = fixes.t_s >= SETTLE_S
    # every fix is at a blink instant of its tag (async: a window's last pair)
    names = np.asarray(rec.tag_ids)[rec.tag]
    err = []
    for tag in np.unique(fixes.tag[keep]):
        own = np.flatnonzero(names == tag)
        sel = keep & (fixes.tag == tag)
        i = own[np.searchsorted(rec.t_s[own], fixes.t_s[sel])]
        assert np.array_equal(rec.t_s[i], fixes.t_s[sel])
        err.append(fixes.pos_m[sel] - sim.truth.tag_pos_m[i])
    e = np.concatenate(err)
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


OBSTACLES_ONLY = ChannelConfig(mean_clear_s=1e9, mean_obstructed_s=1e-9)


@pytest.mark.parametrize(
    ("site", "duration_s", "seed", "channel", "accel_psd", "bound"),
    [
        # measured MCKF / KF: 0.08 / 0.82 m
        ("roadway", 60.0, 2, ChannelConfig(), ROADHEADER_ACCEL_PSD, 0.3),
        # cluttered hall, obstacles only: 0.07 / 0.22 m
        ("indoor", 40.0, 1, OBSTACLES_ONLY, None, 0.5),
        # ... with the Markov episodes on top: 0.16 / 0.50 m
        ("indoor", 40.0, 3, ChannelConfig(), None, 0.5),
        # 4 anchors, 3 TDOAs for 3 unknowns: only the link model tells a bias from motion;
        # 0.07 / 0.54 m
        ("paper_lab", None, 2, ChannelConfig(), ROADHEADER_ACCEL_PSD, 0.3),
    ],
    ids=["roadway", "hall-obstacles", "hall-obstacles-markov", "paper-lab-4-anchors"],
)
def test_nlos_mckf_clearly_below_kf(
    site: str, duration_s: float | None, seed: int, channel: ChannelConfig,
    accel_psd: float | None, bound: float,
) -> None:  # fmt: skip
    sim = simulate(build_scenario(site), duration_s, seed, channel)
    kf = rmse(sim, "kf", accel_psd)
    mc = rmse(sim, "mckf", accel_psd)
    assert mc < bound * kf, (mc, kf)


def test_line_of_sight_mckf_as_good_as_kf() -> None:
    sim = simulate(build_scenario("paper_lab"), 30.0, 3, ChannelConfig.los())
    kf = rmse(sim, "kf", ROADHEADER_ACCEL_PSD)
    mc = rmse(sim, "mckf", ROADHEADER_ACCEL_PSD)
    assert mc < 1.1 * kf, (mc, kf)


def test_cluttered_hall_async_ring_pairs_mckf_clearly_below_kf() -> None:
    # one anchor pair per blink, in ring order (TDOA2/TDOA3 style): the joint, motion-compensated
    # window update lets the kernel out-vote an obstructed anchor's two pairs
    sim = simulate(build_scenario("indoor"), 40.0, 3, OBSTACLES_ONLY)
    kf = rmse(sim, "kf", None, "async")
    mc = rmse(sim, "mckf", None, "async")
    assert mc < 0.8 * kf, (mc, kf)  # measured 0.27 m against 0.41 m


def test_async_ring_pairs_line_of_sight_a_few_cm_with_estimated_noise() -> None:
    # no sigma_toa given: the locator estimates the TOA noise (true 0.05 m) from the data
    hall = dataclasses.replace(build_scenario("indoor"), obstacles=())
    sim = simulate(hall, 30.0, 4, ChannelConfig.los())
    kf = rmse(sim, "kf", None, "async", None)
    mc = rmse(sim, "mckf", None, "async", None)
    assert mc < 0.07 and kf < 0.07, (mc, kf)  # measured 0.049 / 0.047 m
    assert mc < 1.1 * kf, (mc, kf)
