"""Throughput of the C-T snapshot solver on one core: 1000 tags solved at once.

Run:  python tests/bench/bench_throughput.py
Prints the median fixes/s over several runs for 8 anchors (Chan-Ho seed) and 4 anchors (the
paper's eq. 2-4 seed). Target: >= 50,000 C-T fixes/s on one core. Figures only, no assertion.
"""

from __future__ import annotations

import os

# one core: must be set before numpy is imported
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["OMP_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import statistics
import time

import numpy as np

from roadtwin.geometry.taylor import chan_taylor
from roadtwin.geometry.tdoa import ranges

N_TAGS = 1000
N_RUNS = 15
SIGMA_TOA_M = 0.05
SEED = 20240601

ROOM_8 = np.array(
    [[0, 0, 0], [5, 3, 3], [0, 0, 3], [0, 3, 0], [0, 3, 3], [5, 0, 0], [5, 0, 3], [5, 3, 0]],
    dtype=float,
)
LAB_4 = np.array([[0, 0, 2.8], [5, 0, 0.3], [5, 3, 2.8], [0, 3, 0.3]], dtype=float)


def frames(anchors: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """N_TAGS noisy frames (TOA noise SIGMA_TOA_M) of tags spread over the room."""
    pos = rng.uniform([0.5, 0.5, 0.3], [4.5, 2.5, 2.5], (N_TAGS, 3))
    toa = ranges(pos, anchors) + rng.normal(0.0, SIGMA_TOA_M, (N_TAGS, len(anchors)))
    return pos, toa[:, 1:] - toa[:, :1]


def bench(name: str, anchors: np.ndarray) -> None:
    rng = np.random.default_rng(SEED)
    truth, d = frames(anchors, rng)
    chan_taylor(anchors, d)  # warm-up
    rates = []
    for _ in range(N_RUNS):
        t0 = time.perf_counter()
        res = chan_taylor(anchors, d)
        rates.append(N_TAGS / (time.perf_counter() - t0))
    err = np.sqrt(np.mean(np.sum((res.pos - truth) ** 2, axis=-1)))
    print(
        f"{name}: median {statistics.median(rates):,.0f} C-T fixes/s "
        f"(min {min(rates):,.0f}, max {max(rates):,.0f}; {N_TAGS} tags x {N_RUNS} runs; "
        f"mean iterations {res.n_iter.mean():.2f}, converged {res.converged.mean():.3f}, "
        f"RMSE {err:.3f} m at sigma_toa {SIGMA_TOA_M} m)"
    )


def main() -> None:
    print("one core (OPENBLAS_NUM_THREADS=OMP_NUM_THREADS=1), numpy", np.__version__)
    bench("8 anchors (room corners, Chan-Ho seed)", ROOM_8)
    bench("4 anchors (paper lab, eq. 2-4 seed)   ", LAB_4)
    print("rerun: python tests/bench/bench_throughput.py   (target >= 50,000 fixes/s)")


if __name__ == "__main__":
    main()
