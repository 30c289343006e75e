"""What the twin view's server adds per message for the operator's screen (issue 21): the
guidance of a pose on the roadway model (geometry.roadway.station on a curved axis of N
points) and the alarm evaluation of a pose and of a PlcSample, on one core; and the guidance
of a history query (vectorised over its rows). Prints microseconds per call (median of
repeats); nothing is asserted.

    python tests/bench/bench_hmi.py [--axis-points 2,50,500] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from roadtwin.dashboard.alarms import AlarmEngine
from roadtwin.dashboard.guidance import Guidance, Tolerances
from roadtwin.geometry.roadway import Roadway

N = 2000


def curved_axis(points: int, length_m: float = 500.0) -> Roadway:
    s = np.linspace(0.0, length_m, points)
    axis = np.column_stack([s, 20.0 * np.sin(s / 150.0), 0.01 * s])  # a gentle S, 1 % grade
    return Roadway(axis, 5.0, 3.5)


def per_call_us(fn, n: int, repeats: int) -> float:  # type: ignore[no-untyped-def]
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        runs.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(runs)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--axis-points", default="2,50,500")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    tol = Tolerances(0.15, 0.15, 2.0, 2.0)
    for n_pts in (int(x) for x in a.axis_points.split(",")):
        g = Guidance(curved_axis(n_pts), tol, {"RH1": 0.6}, 500.0)
        xs = np.linspace(0.0, 500.0, N)
        us = per_call_us(lambda i, g=g, xs=xs: g.of("RH1", xs[i], 1.0, 0.7, 3.0, 0.5), N, a.repeats)
        pts = np.column_stack([xs, np.ones(N), np.full(N, 0.7)])
        t0 = time.perf_counter()
        g.table("RH1", pts, np.full(N, 3.0), np.full(N, 0.5))
        hist_ms = (time.perf_counter() - t0) * 1e3
        print(f"guidance, axis of {n_pts:4d} points: {us:7.1f} us per pose; a history of {N} "
              f"poses {hist_ms:6.2f} ms")  # fmt: skip
    clock = [1_800_000_000 * 10**9]
    e = AlarmEngine("lab", ("RH1",), 1.0, 2.0, 5.0, plc_machines=("RH1",), clock_ns=lambda: clock[0])
    values = {"methane_pct": 0.3, "emergency_stop": False, "fault_code": 0,
              "hydraulic_pressure_mpa": 15.0, "oil_temperature_c": 40.0}  # fmt: skip
    guid = {"transverse_m": 0.05, "transverse_tol_m": 0.15, "transverse_out": False}

    def plc(i: int) -> None:
        clock[0] += 10**8
        e.on_plc("RH1", clock[0], values, [])

    def pose(i: int) -> None:
        clock[0] += 10**8
        e.on_pose("RH1", clock[0], guid)

    print(f"alarms: {per_call_us(plc, N, a.repeats):.1f} us per PlcSample, "
          f"{per_call_us(pose, N, a.repeats):.1f} us per pose, "
          f"{per_call_us(lambda i: e.tick(), N, a.repeats):.1f} us per tick (1 machine)")
    print("rerun: python tests/bench/bench_hmi.py --axis-points " + a.axis_points)


if __name__ == "__main__":
    main()
