"""Whole-process `roadtwin locate`: 300 tags x 100 epochs, 8 anchors, `--filter none`.

Run:  python tests/bench/bench_locate.py [--tags 300] [--epochs 100] [--runs 3] [--profile]
      python tests/bench/bench_locate.py --scenario roadway8 --filter mckf   (issue 23's figure)
Writes anchors.json and tdoa.csv (one frame per tag and epoch, 7 differences against anchor 0,
TOA noise 5 cm) into a temporary folder, or with --scenario the simulator's site (`roadtwin
simulate --scenario S --duration 300`: roadway8 is 3 tags x 3000 epochs on an 8-anchor 40 m
roadway), then times `roadtwin locate` as a new process, start to exit: interpreter start,
imports, reading the CSV, solving and writing the fixes. The package's bytecode is compiled
first (an untimed run, into a temporary PYTHONPYCACHEPREFIX), as an installed package has it:
without it every run compiles ~40 modules (~0.7 s CPU). Prints the median fixes/s over wall and
CPU time, the load average, and the import share (`-X importtime`). --profile prints the top of a
cProfile. Aims: >= 50,000 fixes/s (issue 24, --filter none), >= 3,000 (issue 23, roadway8 mckf).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOM_8 = np.array(
    [[0, 0, 0], [5, 3, 3], [0, 0, 3], [0, 3, 0], [0, 3, 3], [5, 0, 0], [5, 0, 3], [5, 3, 0]],
    dtype=float,
)
SIGMA_TOA_M = 0.05


def write_input(folder: Path, n_tags: int, n_epochs: int, seed: int = 7) -> int:
    rng = np.random.default_rng(seed)
    ids = [f"A{i}" for i in range(len(ROOM_8))]
    doc = {
        "frame": "roadway",
        "anchors": [{"id": a, "position": p.tolist()} for a, p in zip(ids, ROOM_8, strict=False)],
    }
    (folder / "anchors.json").write_text(json.dumps(doc))
    start = rng.uniform([0.5, 0.5, 0.3], [4.5, 2.5, 2.5], (n_tags, 3))
    lines = ["t,tag,anchor_a,anchor_b,tdoa_m"]
    for k in range(n_epochs):
        t = k * 0.1
        pos = start + np.array([0.01 * k, 0.0, 0.0])
        r = np.linalg.norm(pos[:, None, :] - ROOM_8[None, :, :], axis=-1)
        r = r + rng.normal(0.0, SIGMA_TOA_M, r.shape)
        d = r[:, 1:] - r[:, :1]
        for i in range(n_tags):
            tag = f"T{i:04d}"
            for j in range(1, len(ids)):
                lines.append(f"{t:.6f},{tag},A0,{ids[j]},{d[i, j - 1]:.6f}")
    (folder / "tdoa.csv").write_text("\n".join(lines) + "\n")
    return n_tags * n_epochs


def roadtwin_cmd() -> list[str]:
    exe = Path(sys.executable).with_name("roadtwin")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "roadtwin.cli"]


def simulate_input(folder: Path, scenario: str, env: dict[str, str]) -> int:
    """`roadtwin simulate --scenario S --duration 300` into folder: its blinks (frames)."""
    cmd = [*roadtwin_cmd(), "simulate", "--scenario", scenario, "--duration", "300", "--out"]
    subprocess.run([*cmd, str(folder)], check=True, env=env, capture_output=True)
    with open(folder / "tdoa.csv") as fh:
        next(fh)
        return len({tuple(line.split(",")[:2]) for line in fh})


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tags", type=int, default=300)
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--filter", default="none", choices=("none", "kf", "mckf"))
    ap.add_argument("--scenario", default=None, help="a `roadtwin simulate` scenario instead")
    ap.add_argument("--profile", action="store_true")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1",
                   MKL_NUM_THREADS="1", PYTHONPYCACHEPREFIX=str(folder / "pycache"))  # fmt: skip
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        if a.scenario:
            frames = simulate_input(folder, a.scenario, env)
        else:
            frames = write_input(folder, a.tags, a.epochs)
        args = [
            "locate",
            "--anchors",
            str(folder / "anchors.json"),
            "--input",
            str(folder / "tdoa.csv"),
            "--output",
            str(folder / "fixes.csv"),
            "--filter",
            a.filter,
        ]
        subprocess.run(roadtwin_cmd() + args, check=True, env=env, capture_output=True)  # warm-up
        walls, cpus = [], []
        for _ in range(a.runs):
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run(roadtwin_cmd() + args, check=True, env=env, capture_output=True)
            wall = time.perf_counter() - t0
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpus.append(r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime)
            walls.append(wall)
        n_out = sum(1 for _ in open(folder / "fixes.csv")) - 1
        rates = [n_out / w for w in walls]
        imp = subprocess.run(
            [sys.executable, "-X", "importtime", "-m", "roadtwin.cli", *args],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        cum = {}
        for line in imp.stderr.splitlines():
            parts = (
                line[len("import time:") :].split("|") if line.startswith("import time:") else []
            )
            if len(parts) == 3 and parts[1].strip().isdigit():
                cum[parts[2].strip()] = int(parts[1])
        heavy = [
            (cum[m], m)
            for m in (
                "numpy",
                "polars",
                "scipy",
                "scipy.special",
                "roadtwin.config",
                "roadtwin.locator.batch",
            )
            if m in cum
        ]
        what = (f"--scenario {a.scenario}" if a.scenario
                else f"{a.tags} tags x {a.epochs} epochs x {len(ROOM_8)} anchors")  # fmt: skip
        print(
            f"roadtwin locate, {what} (--filter {a.filter}): {frames} frames -> {n_out} fixes; "
            f"median wall "
            f"{statistics.median(walls):.2f} s, {statistics.median(rates):,.0f} fixes/s "
            f"(runs: {', '.join(f'{w:.2f}' for w in walls)} s); CPU (user+sys) median "
            f"{statistics.median(cpus):.2f} s = {n_out / statistics.median(cpus):,.0f} fixes "
            f"per CPU-second; load average {os.getloadavg()[0]:.1f} "
            f"({os.cpu_count()} cores)"
        )
        print(
            "  imports (cumulative, -X importtime, one run): "
            + ", ".join(f"{n} {c / 1e6:.2f} s" for c, n in heavy)
        )
        if a.profile:
            prof = folder / "locate.prof"
            subprocess.run(
                [sys.executable, "-m", "cProfile", "-o", str(prof), "-m", "roadtwin.cli", *args],
                env=env,
                check=True,
                capture_output=True,
            )
            import pstats

            pstats.Stats(str(prof)).sort_stats("cumulative").print_stats(25)
    rerun = (f"--scenario {a.scenario} --filter {a.filter}" if a.scenario
             else f"--tags {a.tags} --epochs {a.epochs} --filter {a.filter}")  # fmt: skip
    print(f"rerun: python tests/bench/bench_locate.py {rerun}")


if __name__ == "__main__":
    main()
