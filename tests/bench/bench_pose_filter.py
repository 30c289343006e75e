"""Accuracy of the machine pose filter (geometry.machine_filter) against the rigid fit of MCKF
fixes, per seed (issue 20's acceptance figures). Prints; asserts nothing.

Cases:
- walls-and-roof roadway: 8 anchors over 40 m staggered left wall / roof / right wall / roof
  (every ~5.7 m, all above the machine's centre), 10 % of links obstructed (mean clear 9 s,
  obstructed 1 s), a roadheader advancing 0.05 m/s with the PLC; targets: heading RMSE <= 1 deg,
  no epoch beyond 5 deg, pitch / roll RMSE <= 0.2 deg, z RMSE <= 5 cm;
- the paper's lab, sigma_TOA 3 and 5 cm, line of sight and the default NLOS channel, with and
  without the PLC; targets with the PLC: position within 3.44 cm at every epoch, heading RMSE
  <= 0.34 deg, pitch / roll <= 0.15 deg; without: heading <= 0.5 deg.

The same walls-and-roof case on the simulator's own scenario (`sim.site.walls_roof`, 8 anchors
on the ribs at 1.8 / 3.4 m and the roof): `--only walls_roof`.

Run:  python tests/bench/bench_pose_filter.py [--seeds 1 2 3] [--duration 60]
      [--only lab|roadway|walls_roof] [--kernel-sigma 2.0]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from roadtwin.evaluate import (
    LAB_ORIGIN_HEIGHT_M,
    LAB_ROADWAY,
    ROADHEADER_ACCEL_PSD,
    ROADHEADER_SPEED_SIGMA_MPS,
    anchor_set,
    score_filter,
    tdoa_table,
)
from roadtwin.formats import FixTable
from roadtwin.geometry.machine_filter import FilterParams
from roadtwin.geometry.roadway import Roadway
from roadtwin.locator.batch import LocateOptions, locate_table
from roadtwin.pose_fusion.batch import poses_from_fixes
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.generate import simulate, sync_frames
from roadtwin.sim.site import (
    PAPER_BLINK_RATE_HZ,
    ROADHEADER_BODY,
    Anchor,
    Machine,
    Scenario,
    paper_lab,
)
from roadtwin.sim.trajectory import DEFAULT_WOBBLE, continuous

#: The walls-and-roof roadway: 40 m along +x, 5 m wide, 3.5 m high, floor z = 0.
WR_LENGTH_M, WR_WIDTH_M, WR_HEIGHT_M = 40.0, 5.0, 3.5
WR_ROADWAY = Roadway.straight([0.0, WR_WIDTH_M / 2, 0.0], [WR_LENGTH_M, WR_WIDTH_M / 2, 0.0],
                              WR_WIDTH_M, WR_HEIGHT_M)  # fmt: skip
#: The filter's tuning (--kernel-sigma); None: its defaults.
PARAMS: FilterParams | None = None
WR_CENTRE_Z_M = 1.0  # the roadheader's centre over the floor
#: 10 % of the time obstructed: mean clear 9 s, mean obstructed 1 s.
WR_CHANNEL = ChannelConfig(mean_clear_s=9.0, mean_obstructed_s=1.0)


def walls_and_roof_anchors() -> tuple[Anchor, ...]:
    """8 anchors over 40 m: left wall (2.2 m), roof, right wall (2.2 m), roof, repeated."""
    out = []
    xs = np.linspace(0.0, WR_LENGTH_M, 8)
    spots = ((WR_WIDTH_M - 0.1, 2.2), (WR_WIDTH_M / 2, WR_HEIGHT_M - 0.05), (0.1, 2.2),
             (WR_WIDTH_M / 2 + 0.6, WR_HEIGHT_M - 0.05))  # fmt: skip
    for i, x in enumerate(xs):
        y, z = spots[i % 4]
        out.append(Anchor(f"W{i + 1}", (float(x), float(y), float(z))))
    return tuple(out)


def walls_and_roof(duration_s: float) -> Scenario:
    start = 14.0
    travel = 0.05 * duration_s
    stations = np.array([[start, WR_WIDTH_M / 2, WR_CENTRE_Z_M],
                         [start + travel / 2, WR_WIDTH_M / 2 - 0.2, WR_CENTRE_Z_M],
                         [start + travel, WR_WIDTH_M / 2, WR_CENTRE_Z_M]])  # fmt: skip
    angles = np.array([[0.0, 0.5, 0.0], [-2.0, -0.3, 0.4], [1.0, 0.2, -0.2]])
    traj = continuous(stations, angles, 0.05, DEFAULT_WOBBLE)
    rh = Machine("RH1", dict(ROADHEADER_BODY), traj, PAPER_BLINK_RATE_HZ)
    return Scenario("walls_and_roof", walls_and_roof_anchors(), (rh,),
                    default_duration_s=duration_s)  # fmt: skip


def rigid_of_mckf(sim, sigma_toa_m: float) -> tuple[float, float, np.ndarray, float]:
    """The baseline: MCKF fixes (chan-taylor, roadheader preset), rigid fit; returns
    (position max, z RMSE, angle RMSE (3,), heading max) after 2 s."""
    table = tdoa_table(sync_frames(sim.records))
    opts = LocateOptions(solver="chan-taylor", filter="mckf", sigma_toa_m=sigma_toa_m,
                         accel_psd_m2ps3=ROADHEADER_ACCEL_PSD,
                         speed_sigma_mps=ROADHEADER_SPEED_SIGMA_MPS)  # fmt: skip
    fixes = locate_table(table, anchor_set(sim), opts)
    m = sim.scenario.machines[0]
    body = {k: np.asarray(v, dtype=float) for k, v in m.tags.items()}
    pt = poses_from_fixes(FixTable(fixes.t_s, fixes.tag, fixes.pos_m, {}), body, "rigid", 0.5)
    tt = sim.truth.pose_t_s[m.id]
    idx = np.clip(np.searchsorted(tt, pt.t_s - 1e-9), 0, tt.size - 1)
    ok = (np.abs(tt[idx] - pt.t_s) < 1e-6) & (pt.t_s >= 2.0)
    dp = pt.fit.t[ok] - sim.truth.pose_pos_m[m.id][idx[ok]]
    ang = np.stack([pt.fit.heading_deg, pt.fit.pitch_deg, pt.fit.roll_deg], axis=1)[ok]
    da = (ang - sim.truth.pose_angles_deg[m.id][idx[ok]] + 180.0) % 360.0 - 180.0
    return (float(np.max(np.linalg.norm(dp, axis=1))), float(np.sqrt(np.mean(dp[:, 2] ** 2))),
            np.sqrt(np.mean(da**2, axis=0)), float(np.max(np.abs(da[:, 0]))))  # fmt: skip


def line(label: str, pos_max: float, z_rmse: float, rmse: np.ndarray, h_max: float,
         extra: str = "") -> str:  # fmt: skip
    return (f"  {label:34} pos max {100 * pos_max:7.2f} cm  z RMSE {100 * z_rmse:6.2f} cm  "
            f"h/p/r RMSE {rmse[0]:6.3f}/{rmse[1]:6.3f}/{rmse[2]:6.3f} deg  "
            f"heading max {h_max:6.2f} deg{extra}")


def run(seeds: list[int], duration_s: float, lab: bool, roadway: bool,
        sim_walls_roof: bool = False) -> None:  # fmt: skip
    if roadway:
        print(f"walls-and-roof roadway, 8 anchors over 40 m, 10 % NLOS, {duration_s:.0f} s:")
        for seed in seeds:
            sim = simulate(walls_and_roof(duration_s), duration_s, seed, WR_CHANNEL)
            b = rigid_of_mckf(sim, 0.05)
            print(f" seed {seed}")
            print(line("rigid fit of MCKF fixes", *b))
            for plc in (True, False):
                s = score_filter(sim, "", plc, 0.05, WR_ROADWAY, WR_CENTRE_Z_M, params=PARAMS)
                print(line(f"filter, {'with' if plc else 'without'} the PLC", s.pos_max_m,
                           s.z_rmse_m, s.angle_rmse_deg, float(s.angle_max_abs_deg[0]),
                           f"  <=2sigma {s.covered_2sigma:.2f} ok {s.ok_share:.2f}"))  # fmt: skip
    if sim_walls_roof:
        from roadtwin.sim.site import walls_roof as sim_wr

        sc = sim_wr(duration_s)
        m = sc.machines[0]
        cfg = ChannelConfig().with_(mean_clear_s=ChannelConfig.mean_obstructed_s * 0.9 / 0.1)
        print(f"sim.site.walls_roof (s9-roadway's scenario), 10 % NLOS, {duration_s:.0f} s:")
        for seed in seeds:
            sim = simulate(sc, duration_s, seed, cfg)
            b = rigid_of_mckf(sim, 0.05)
            print(f" seed {seed}")
            print(line("rigid fit of MCKF fixes", *b))
            for plc in (True, False):
                s = score_filter(sim, "", plc, 0.05, sc.roadway, m.origin_height_m, params=PARAMS)
                print(line(f"filter, {'with' if plc else 'without'} the PLC", s.pos_max_m,
                           s.z_rmse_m, s.angle_rmse_deg, float(s.angle_max_abs_deg[0]),
                           f"  <=2sigma {s.covered_2sigma:.2f} ok {s.ok_share:.2f}"))  # fmt: skip
    if lab:
        for sigma in (0.03, 0.05):
            for name, cfg in (("LOS", ChannelConfig.los(sigma)),
                              ("NLOS", ChannelConfig(sigma_toa_m=sigma))):  # fmt: skip
                print(f"paper lab, sigma_TOA {100 * sigma:.0f} cm, {name}:")
                for seed in seeds:
                    sim = simulate(paper_lab(), None, seed, cfg)
                    b = rigid_of_mckf(sim, sigma)
                    print(f" seed {seed}")
                    print(line("rigid fit of MCKF fixes", *b))
                    for plc in (True, False):
                        s = score_filter(sim, "", plc, sigma, LAB_ROADWAY,
                                         LAB_ORIGIN_HEIGHT_M, params=PARAMS)
                        print(line(f"filter, {'with' if plc else 'without'} the PLC",
                                   s.pos_max_m, s.z_rmse_m, s.angle_rmse_deg,
                                   float(s.angle_max_abs_deg[0]),
                                   f"  <=2sigma {s.covered_2sigma:.2f} ok {s.ok_share:.2f}"))  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--duration", type=float, default=120.0, help="roadway seconds")
    ap.add_argument("--only", choices=("lab", "roadway", "walls_roof"), default=None)
    ap.add_argument("--kernel-sigma", type=float, default=None,
                    help="the filter's correntropy kernel bandwidth (default: FilterParams')")
    a = ap.parse_args()
    global PARAMS
    if a.kernel_sigma is not None:
        PARAMS = FilterParams(kernel_sigma=a.kernel_sigma)
    run(a.seeds, a.duration, a.only in (None, "lab"), a.only in (None, "roadway"),
        a.only in (None, "walls_roof"))


if __name__ == "__main__":
    main()
