"""Cost of one KF and one MCKF update (T=1, and per tag at T=1000 batched), one core, and of
one NLOS mode-bank epoch (roadtwin.geometry.nlos_modes: 8 hypotheses, children screened) on
4, 8 and 21-anchor sites, single tag and batched, with the single-hypothesis gating (the
default: one Kalman update while the frames agree with one hypothesis) and without it (the
bank every epoch, as before issue 23), on clear links and with one link obstructed and
switching every 2 s.

Run:  python tests/bench/bench_filter.py
Prints median wall time over several runs; no assertions (speed is reported, not tested).
"""

from __future__ import annotations

import os

os.environ["OPENBLAS_NUM_THREADS"] = "1"  # one core, set before numpy is imported
os.environ["OMP_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import time

import numpy as np

from roadtwin.geometry.kalman import cv_process_noise, cv_transition, kf_predict, kf_update
from roadtwin.geometry.mckf import mckf_update
from roadtwin.geometry.nlos_modes import ModeBank

RUNS = 7  # medians over this many runs
INNER = {1: 300, 1000: 5}  # updates per run, by batch size
SIGMA = 2.0
DT = 0.025


def problem(T: int, seed: int = 0) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((T, 6))
    P = np.broadcast_to(np.eye(6) * 0.05, (T, 6, 6))
    x, P = kf_predict(x, P, cv_transition(DT), cv_process_noise(DT, 0.05))
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    R = np.eye(3) * 0.01
    z = x[:, :3] + 0.1 * rng.standard_normal((T, 3))
    z[::20] += 3.0  # 5 % outliers so the fixed point iterates as in use
    return x, P, z, H, R


def median_per_update_s(fn, T: int) -> float:  # type: ignore[no-untyped-def]
    x, P, z, H, R = problem(T)
    fn(x, P, z, H, R)  # warm-up
    runs = []
    for _ in range(RUNS):
        t0 = time.perf_counter()
        for _ in range(INNER[T]):
            fn(x, P, z, H, R)
        runs.append((time.perf_counter() - t0) / INNER[T])
    return float(np.median(runs))


def median_mode_epoch_s(n_site: int, n_heard: int, T: int, gated: bool = True,
                        switching: bool = True) -> float:  # fmt: skip
    """One `ModeBank.update` of T tags with frames of n_heard of the site's n_site anchors,
    after a warm-up. switching: link 1 is obstructed (0.5 m) 2 s of every 4 (the bank has to
    notice each step); else every link is clear."""
    rng = np.random.default_rng(1)
    site = rng.uniform([0, 0, 0], [5.0 * n_site, 5.0, 3.5], (n_site, 3))
    tags = site[:n_heard].mean(axis=0) + rng.normal(0.0, 0.5, (T, 3))
    cols = np.tile(np.arange(n_heard), (T, 1))
    anchors = site[cols]
    valid = np.ones((T, n_heard - 1), dtype=bool)
    bank = ModeBank(T, n_site, 0.002, gated=gated)
    idx = np.arange(T)
    bank.start(idx, np.zeros(T), tags, np.broadcast_to(np.eye(3) * 1e-4, (T, 3, 3)), 0.2)
    t = [0.0]

    def step() -> None:
        t[0] += 0.1
        r = np.linalg.norm(tags[:, None] - anchors, axis=2) + 0.05 * rng.standard_normal(
            (T, n_heard)
        )
        if switching and (t[0] % 4.0) < 2.0:
            r[:, 1] += 0.5  # one obstructed link
        d = r[:, 1:] - r[:, :1]
        bank.update(idx, np.full(T, t[0]), cols, anchors, d, valid, 0.05)

    for _ in range(10):
        step()
    runs = []
    inner = max(40, 400 // T)  # >= 4 s of blinks: both link states
    for _ in range(RUNS):
        t0 = time.perf_counter()
        for _ in range(inner):
            step()
        runs.append((time.perf_counter() - t0) / inner)
    return float(np.median(runs))


def main() -> None:
    kf = lambda x, P, z, H, R: kf_update(x, P, z, H, R)  # noqa: E731
    mc = lambda x, P, z, H, R: mckf_update(x, P, z, H, R, SIGMA)  # noqa: E731
    x, P, z, H, R = problem(1000)
    iters = mckf_update(x, P, z, H, R, SIGMA).n_iter
    print("one update, n=6 state, m=3 measurement, median of", RUNS, "runs, 1 core")
    for name, fn in (("KF", kf), ("MCKF", mc)):
        t1 = median_per_update_s(fn, 1)
        tb = median_per_update_s(fn, 1000)
        print(
            f"{name:5s} T=1: {t1 * 1e6:8.1f} us/update   "
            f"T=1000 batched: {tb * 1e3:7.2f} ms/batch = {tb / 1000 * 1e6:6.2f} us/tag"
        )
    print(
        f"MCKF fixed-point iterations at T=1000: median {np.median(iters):.0f}, max {iters.max()}"
    )
    print("NLOS mode bank, one epoch (predict + update), 8 hypotheses, median of", RUNS, "runs;")
    print("ms per tag-epoch: gated (default) / bank every epoch (before issue 23)")
    for n_site, n_heard in ((4, 4), (8, 8), (21, 10)):
        for T in (1, 100):
            cells = []
            for sw in (False, True):
                g = median_mode_epoch_s(n_site, n_heard, T, True, sw) / T * 1e3
                b = median_mode_epoch_s(n_site, n_heard, T, False, sw) / T * 1e3
                cells.append(f"{'switching' if sw else 'clear':9s} {g:6.3f} / {b:6.3f}")
            print(f"site {n_site:2d} anchors, {n_heard:2d} heard, T={T:3d}: " + "   ".join(cells))
    print("rerun: python tests/bench/bench_filter.py")


if __name__ == "__main__":
    main()
