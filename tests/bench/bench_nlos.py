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

Realistic channel (issue 23; roadtwin.sim ChannelConfig.realistic(): heavy tails, antenna
pattern, anchor clock residuals, burst losses), tags whose speed changes: the chain with every
default of `roadtwin locate --filter mckf` (TOA noise estimated, OFFLINE_TAG motion, nothing
tuned per scenario) against a gated C-T + constant-velocity KF tuned on the same data (the
snapshot or window fixes of `--filter none`, then a KF whose process noise and NIS gate are
the best of a grid, judged against the truth). Printed per seed with the ratio chain/tuned;
the bar is <= 0.8. --realistic-only skips the first table.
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


REALISTIC = ChannelConfig.realistic()
REALISTIC_CASES = (  # site, duration (s), mode
    ("indoor_walk", 60.0, "async"),
    ("indoor_walk", 60.0, "sync"),
    ("roadway_vehicle", 40.0, "sync"),
    ("roadway8", 120.0, "sync"),
)
#: The tuned baseline's grid: white-acceleration PSD q (m^2/s^3) and NIS gate (chi^2(3)).
TUNE_Q = (1e-3, 1e-2, 0.05, 0.2, 1.0, 4.0)
TUNE_GATE = (7.8, 11.3, 16.3, 25.0, np.inf)


def gated_cv_kf(t: np.ndarray, z: np.ndarray, R: np.ndarray, q: float, gate: float) -> np.ndarray:
    """One tag's fixes z (N, 3), covariances R (N, 3, 3) at times t through a constant-velocity
    KF (H = [I 0]); a fix whose NIS exceeds gate is skipped (the prediction is output)."""
    x = np.r_[z[0], 0.0, 0.0, 0.0]
    P = np.zeros((6, 6))
    P[:3, :3], P[3:, 3:] = R[0] + 1e-4 * np.eye(3), np.eye(3)
    out = np.empty_like(z)
    out[0] = z[0]
    for i in range(1, t.size):
        dt = t[i] - t[i - 1]
        F = np.eye(6)
        F[:3, 3:] = dt * np.eye(3)
        Q = q * np.block([[dt**3 / 3 * np.eye(3), dt**2 / 2 * np.eye(3)],
                          [dt**2 / 2 * np.eye(3), dt * np.eye(3)]])  # fmt: skip
        x, P = F @ x, F @ P @ F.T + Q
        nu = z[i] - x[:3]
        S = P[:3, :3] + R[i]
        try:
            take = bool(np.all(np.isfinite(S)) and nu @ np.linalg.solve(S, nu) <= gate)
        except np.linalg.LinAlgError:  # a degenerate fix covariance: skipped
            take = False
        if take:
            K = np.linalg.solve(S, P[:3, :]).T
            x, P = x + K @ nu, P - K @ P[:3, :]
        out[i] = x[:3]
    return out


def tuned_baseline(sim: Simulation, fx) -> tuple[float, float, float]:  # type: ignore[no-untyped-def]
    """(best RMSE, its q, its gate) of gated_cv_kf over the grid on the fixes fx per tag."""
    best = (np.inf, np.nan, np.nan)
    for q in TUNE_Q:
        for g in TUNE_GATE:
            pos = np.full_like(fx.pos_m, np.nan)
            for tag in np.unique(fx.tag):
                sel = np.flatnonzero(fx.tag == tag)
                pos[sel] = gated_cv_kf(fx.t_s[sel], fx.pos_m[sel], fx.cov_m2[sel], q, g)
            e = rmse(sim, fx.t_s, fx.tag, pos)
            if e < best[0]:
                best = (e, q, g)
    return best


def realistic_table(seeds: list[int]) -> None:
    print(f"{'realistic':15} {'mode':5} | per seed: tuned C-T+KF / chain RMSE cm (ratio) | "
          "median ratio")  # fmt: skip
    for site, dur, mode in REALISTIC_CASES:
        ratios, cells = [], []
        for seed in seeds:
            sim = simulate(build_scenario(site), dur, seed, REALISTIC)
            rows = sync_frames(sim.records) if mode == "sync" else async_pairs(sim.records)
            table, anchors = tdoa_table(rows), anchor_set(sim)
            snap = locate_table(table, anchors, LocateOptions(filter="none", mode=mode))
            base, _q, _g = tuned_baseline(sim, snap)
            fx = locate_table(table, anchors, LocateOptions(filter="mckf", mode=mode))
            chain = rmse(sim, fx.t_s, fx.tag, fx.pos_m)
            ratios.append(chain / base)
            cells.append(f"{100 * base:.1f}/{100 * chain:.1f} ({ratios[-1]:.2f})")
        print(f"{site:15} {mode:5} | {'  '.join(cells)} | {np.median(ratios):.2f}", flush=True)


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
    ap.add_argument("--realistic-only", action="store_true", help="only the realistic table")
    ap.add_argument("--no-realistic", action="store_true", help="without the realistic table")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.realistic_only:
        realistic_table(seeds)
        return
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
    if not args.no_realistic:
        realistic_table(seeds)
    auto = " --auto-sigma" if args.auto_sigma else ""
    print(f"rerun: python tests/bench/bench_nlos.py --seeds {','.join(map(str, seeds))}{auto}")


if __name__ == "__main__":
    main()
