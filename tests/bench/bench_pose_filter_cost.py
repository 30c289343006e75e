"""CPU cost of the machine pose filter per epoch (what pose-fusion spends per machine and
blink epoch), on the paper's lab (4 anchors), the walls-and-roof roadway (8 anchors) and the
100 m roadway (21 anchors, its first roadheader), each with the simulated PLC and 10 % NLOS
links on the roadways. Prints the median over runs of CPU time / epochs of
`pose_fusion.filter_batch.filter_poses` (the offline path: the same filter, the same steps as
pose-fusion's FilterCore), the first start included. Asserts nothing.

Run:  python tests/bench/bench_pose_filter_cost.py [--runs 3] [--duration 30]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time

import numpy as np

from roadtwin.evaluate import (
    LAB_ORIGIN_HEIGHT_M,
    LAB_ROADWAY,
    anchor_set,
    simulated_plc_rows,
    tdoa_table,
)
from roadtwin.geometry.machine_filter import FilterParams
from roadtwin.pose_fusion.filter_batch import filter_poses
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.generate import simulate, sync_frames
from roadtwin.sim.machine_dynamics import DEFAULT_PARAMS
from roadtwin.sim.site import paper_lab, roadway_100, walls_roof

#: 10 % of the links obstructed (mean obstructed spell as the channel's default).
NLOS_10 = ChannelConfig().with_(mean_clear_s=ChannelConfig.mean_obstructed_s * 0.9 / 0.1)


def cases(duration_s: float):
    """(label, scenario, channel, sigma_toa_m, origin height override)."""
    yield "paper lab, 4 anchors, LOS", paper_lab(), ChannelConfig.los(0.05), LAB_ORIGIN_HEIGHT_M
    yield "walls-and-roof, 8 anchors, 10 % NLOS", walls_roof(duration_s), NLOS_10, None
    yield "100 m roadway, 21 anchors, 10 % NLOS", roadway_100(duration_s), NLOS_10, None


def cost_ms(sim, origin_height_m: float | None) -> tuple[float, int]:
    """CPU ms per epoch of filter_poses on the first machine of ``sim``, and its epochs."""
    m = sim.scenario.machines[0]
    body = {k: np.asarray(v, dtype=float) for k, v in m.tags.items()}
    table = tdoa_table(sync_frames(sim.records))
    roadway = sim.scenario.roadway if sim.scenario.roadway is not None else LAB_ROADWAY
    height = origin_height_m if origin_height_m is not None else m.origin_height_m
    anchors, plc = anchor_set(sim), simulated_plc_rows(sim)
    t0 = time.process_time()
    out = filter_poses(table, anchors, body, plc, roadway, height, DEFAULT_PARAMS.track_gauge_m,
                       FilterParams(sigma_toa_m=0.05))  # fmt: skip
    cpu = time.process_time() - t0
    return 1000.0 * cpu / max(out.t_s.size, 1), int(out.t_s.size)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=30.0, help="simulated seconds per run")
    a = ap.parse_args()
    print(f"machine pose filter, CPU per epoch, median of {a.runs} runs (seeds 1..{a.runs}):")
    for label, sc, channel, height in cases(a.duration):
        runs = [cost_ms(simulate(sc, a.duration, seed, channel), height)
                for seed in range(1, a.runs + 1)]  # fmt: skip
        ms = [r[0] for r in runs]
        print(f"  {label:40} {np.median(ms):6.2f} ms/epoch (runs {', '.join(f'{v:.2f}' for v in ms)};"
              f" {runs[0][1]} epochs each)")


if __name__ == "__main__":
    main()
