"""NLOS accuracy: KF against MCKF on the same simulated TDOA data, over several seeds.

Run:  python tests/bench/bench_nlos.py [--seeds 1,2,3]
For each site and channel it prints the tag position RMSE of the plain Kalman filter and of the
MCKF (both as `roadtwin locate` runs them, default options but the machine: q = 0.002 and a
speed sigma of 0.2 m/s for the roadheader sites, the defaults for the flying tag of `indoor`), the MCKF/KF ratio per seed
and the median ratio. The simulated TOA noise is given to the locator, or with --auto-sigma
estimated by it from the data (as `roadtwin locate` does without --sigma-toa). No assertions: tests/test_nlos_filters.py holds the bar.

Sites: roadway (21 anchors), indoor (8 anchors, 4 obstacles; channel "obstacles" = obstacles
only, "NLOS" = obstacles plus the Markov episodes), paper-lab (4 anchors), and the indoor hall
as an asynchronous ring-pair stream.
"""

from __future__ import annotations

import argparse

import numpy as np

from roadtwin.evaluate import (
    ROADHEADER_ACCEL_PSD,
    ROADHEADER_SPEED_SIGMA_MPS,
    anchor_set,
    tdoa_table,
)
from roadtwin.locator.batch import LocateOptions, locate_table
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.files import build_scenario
from roadtwin.sim.generate import Simulation, async_pairs, simulate, sync_frames

SETTLE_S = 2.0
OBSTACLES_ONLY = ChannelConfig(mean_clear_s=1e9, mean_obstructed_s=1e-9)
CASES = (  # site, channel name, channel, duration (s), mode, process noise
    ("roadway", "NLOS", ChannelConfig(), 60.0, "sync", ROADHEADER_ACCEL_PSD),
    ("indoor", "obstacles", OBSTACLES_ONLY, 40.0, "sync", None),
    ("indoor", "NLOS", ChannelConfig(), 40.0, "sync", None),
    ("paper_lab", "NLOS", ChannelConfig(), None, "sync", ROADHEADER_ACCEL_PSD),
    ("indoor", "obstacles", OBSTACLES_ONLY, 40.0, "async", None),
)


def rmse(sim: Simulation, fixes_t: np.ndarray, tags: np.ndarray, pos: np.ndarray) -> float:
    rec = sim.records
    names = np.asarray(rec.tag_ids)[rec.tag]
    errs = []
    for tag in np.unique(tags):
        sel = (tags == tag) & (fixes_t >= SETTLE_S)
        own = names == tag
        truth = np.stack(
            [np.interp(fixes_t[sel], rec.t_s[own], sim.truth.tag_pos_m[own, i]) for i in range(3)],
            axis=1,
        )
        errs.append(pos[sel] - truth)
    e = np.concatenate(errs)
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument(
        "--auto-sigma",
        action="store_true",
        help="do not give the simulated TOA noise: the locator estimates it",
    )
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    print(
        f"{'site':9} {'channel':9} {'mode':5} | per seed: KF / MCKF RMSE cm (ratio) | median ratio"
    )
    for site, chan, cfg, dur, mode, q in CASES:
        ratios, cells = [], []
        for seed in seeds:
            sim = simulate(build_scenario(site), dur, seed, cfg)
            rows = sync_frames(sim.records) if mode == "sync" else async_pairs(sim.records)
            table, anchors = tdoa_table(rows), anchor_set(sim)
            r = {}
            for filt in ("kf", "mckf"):
                sig = None if args.auto_sigma else cfg.sigma_toa_m
                speed = ROADHEADER_SPEED_SIGMA_MPS if q == ROADHEADER_ACCEL_PSD else None
                opts = LocateOptions(filter=filt, sigma_toa_m=sig, accel_psd_m2ps3=q, mode=mode,
                                     speed_sigma_mps=speed)  # fmt: skip
                fx = locate_table(table, anchors, opts)
                r[filt] = rmse(sim, fx.t_s, fx.tag, fx.pos_m)
            ratios.append(r["mckf"] / r["kf"])
            cells.append(f"{100 * r['kf']:.1f}/{100 * r['mckf']:.1f} ({ratios[-1]:.2f})")
        print(
            f"{site:9} {chan:9} {mode:5} | {'  '.join(cells)} | {np.median(ratios):.2f}", flush=True
        )
    auto = " --auto-sigma" if args.auto_sigma else ""
    print(f"rerun: python tests/bench/bench_nlos.py --seeds {','.join(map(str, seeds))}{auto}")


if __name__ == "__main__":
    main()
