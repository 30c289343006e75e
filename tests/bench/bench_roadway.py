"""Tags on a real roadway (issue 20): roof-only anchors, and the gate of a 300-tag roadway.

Run:  python tests/bench/bench_roadway.py [--seeds 1,2,3] [--tags 300]

1. roof_only (40 m x 5 m x 3.5 m, 10 anchors all on the roof at 3.45 m, roadheader RH1 with
   three tags at 2.3 m), and walls_roof (the same roadway, 8 anchors on the walls and the roof
   every 5.7 m at 1.8 - 3.4 m), 10 % NLOS (`roadtwin simulate --scenario roof-only --nlos-share 0.1`),
   located exactly as `roadtwin locate --filter mckf` does (default options, TOA noise
   estimated from the data): per seed the share of blinks with a fix, the tag position RMSE,
   p95 and max over every fix (no settling time taken off), the fixes above the roof plane
   (the mirror) and the restart counters.
2. roadway_tags (the 100 m roadway of roadway_100, 21 anchors at 1.8 - 3.4 m on the walls and
   the roof, --tags single tags at 0.3 - 2.5 m): snapshot fixes (`--filter none`) in line of
   sight and with 10 % NLOS: how many the gate refused (snapshot_outside_site), and how far
   from the truth the refused ones were (NLOS: outliers the gate should refuse); the old gate
   (the anchors' band +- 1 m in height) for comparison.

No assertions: tests/test_roadway_locate.py holds the bars on one seed.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from roadtwin.evaluate import anchor_set, tdoa_table
from roadtwin.formats import read_fixes_csv
from roadtwin.locator.batch import LocateOptions, locate_files
from roadtwin.locator.snapshot import SNAP_OUTSIDE_SITE, SiteBand, site_band, solve_snapshots
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.files import build_scenario, simulate_to_dir
from roadtwin.sim.generate import simulate, sync_frames
from roadtwin.tdoa_frames import group_frames

NLOS_SHARE = 0.1


def truth_of(out: Path) -> dict[tuple[str, float], np.ndarray]:
    t = read_fixes_csv(out / "truth_fixes.csv")
    return {(g, round(float(s), 6)): p for g, s, p in zip(t.tag, t.t_s, t.pos_m, strict=True)}


def located(scenario: str, seed: int) -> dict[str, float]:
    """The figures of one scenario and seed (module docstring, 1)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        simulate_to_dir(out, scenario, seed=seed, nlos_share=NLOS_SHARE)
        _, fixes = locate_files(out / "anchors.json", out / "tdoa.csv", out / "fixes.csv",
                                LocateOptions(filter="mckf"))  # fmt: skip
        truth = truth_of(out)
        got = read_fixes_csv(out / "fixes.csv")
    err = np.array([p - truth[(g, round(float(s), 6))]
                    for g, s, p in zip(got.tag, got.t_s, got.pos_m, strict=True)])  # fmt: skip
    n = np.linalg.norm(err, axis=1)
    return {
        "coverage": len(got) / len(truth),
        "rmse_m": float(np.sqrt(np.mean(n**2))),
        "p95_m": float(np.percentile(n, 95)),
        "max_m": float(n.max()),
        "rmse_z_m": float(np.sqrt(np.mean(err[:, 2] ** 2))),
        "above_roof": int(np.sum(got.pos_m[:, 2] > 3.45)),
        "restarts_outside": fixes.counters.get("track_restarts_outside", 0),
        "sigma_toa_m": float(fixes.sigma_toa_m),
    }


def old_band(anchors: np.ndarray, margin: float = 1.0) -> SiteBand:
    """The gate before issue 20: the anchors' band +- margin across the axis and in height."""
    c = anchors[:, 1]
    return SiteBand(np.zeros(3), np.array([0.0, 1.0, 0.0]), float(c.min() - margin),
                    float(c.max() + margin), float(anchors[:, 2].min() - margin),
                    float(anchors[:, 2].max() + margin))  # fmt: skip


def gate(n_tags: int, seed: int, nlos: bool) -> dict[str, float]:
    """The gate figures of the 300-tag roadway (module docstring, 2)."""
    sc = build_scenario("roadway_tags", n_tags=n_tags)
    cfg = (ChannelConfig(mean_clear_s=ChannelConfig.mean_obstructed_s * (1 - NLOS_SHARE)
                         / NLOS_SHARE) if nlos else ChannelConfig.los())  # fmt: skip
    sim = simulate(sc, None, seed, cfg)
    table = tdoa_table(sync_frames(sim.records))
    anchors = anchor_set(sim)
    _, tag_idx = np.unique(table.tag, return_inverse=True)
    frames, _, _ = group_frames(tag_idx, table, anchors)
    rec = sim.records
    names = np.asarray(rec.tag_ids)[rec.tag]
    key = {(n, round(float(t), 6)): p for n, t, p in zip(names, rec.t_s, sim.truth.tag_pos_m,
                                                         strict=True)}  # fmt: skip
    tag_names = np.unique(table.tag)
    out: dict[str, float] = {"frames": 0, "refused": 0, "refused_old": 0, "refused_err_med_m": 0.0}
    errs = []
    m_of = frames.n_tdoa + 1
    for m in np.unique(m_of[m_of >= 4]):
        sel = np.flatnonzero(m_of == m)
        a, d = frames.anchors[sel, :m], frames.d[sel, : m - 1]
        sigma = cfg.sigma_toa_m
        for name, band in (("refused", site_band(anchors.positions_m, roadway=sc.roadway)),
                           ("refused_old", old_band(anchors.positions_m))):
            pos, _, _, why = solve_snapshots(a, d, "chan-taylor", sigma, band=band)
            refused = why == SNAP_OUTSIDE_SITE
            out[name] += int(refused.sum())
            if name == "refused" and refused.any():
                for k in np.flatnonzero(refused):
                    t = round(float(frames.t_s[sel[k]]), 6)
                    truth = key[(tag_names[frames.tag[sel[k]]], t)]
                    errs.append(float(np.linalg.norm(pos[k] - truth)))
        out["frames"] += sel.size
    out["refused_err_med_m"] = float(np.median(errs)) if errs else float("nan")
    out["refused_err_min_m"] = float(np.min(errs)) if errs else float("nan")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="1,2,3")
    p.add_argument("--tags", type=int, default=300)
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    print(f"# python tests/bench/bench_roadway.py --seeds {args.seeds} --tags {args.tags}")
    for scenario, what in (("roof_only", "10 anchors on the roof"),
                           ("walls_roof", "8 anchors on walls and roof every 5.7 m")):
        located_table(scenario, what, seeds)
    gate_table(args.tags, seeds)


def located_table(scenario: str, what: str, seeds: list[int]) -> None:
    print(f"{scenario}, {what}, 10 % NLOS, roadtwin locate --filter mckf:")
    rows = []
    for seed in seeds:
        r = located(scenario, seed)
        rows.append(r)
        print(f"  seed {seed}: coverage {100 * r['coverage']:.2f} %  RMSE {100 * r['rmse_m']:.1f} cm"
              f"  p95 {100 * r['p95_m']:.1f} cm  max {r['max_m']:.2f} m  z RMSE "
              f"{100 * r['rmse_z_m']:.1f} cm  above the roof {r['above_roof']}  outside "
              f"restarts {r['restarts_outside']}  sigma_toa {r['sigma_toa_m']:.3f} m")
    med = {k: float(np.median([r[k] for r in rows])) for k in ("coverage", "rmse_m", "p95_m")}
    print(f"  median: coverage {100 * med['coverage']:.2f} %  RMSE {100 * med['rmse_m']:.1f} cm"
          f"  p95 {100 * med['p95_m']:.1f} cm")


def gate_table(n_tags: int, seeds: list[int]) -> None:
    print(f"roadway_tags, {n_tags} tags at 0.3-2.5 m, 21 anchors at 1.8-3.4 m, snapshots:")
    for seed in seeds:
        for nlos in (False, True):
            g = gate(n_tags, seed, nlos)
            print(f"  seed {seed} {'NLOS 10 %' if nlos else 'LOS      '}: frames {g['frames']}"
                  f"  refused by the roadway gate {g['refused']}"
                  f" (their error: median {g['refused_err_med_m']:.2f} m, min "
                  f"{g['refused_err_min_m']:.2f} m)  by the old anchors' band {g['refused_old']}")


if __name__ == "__main__":
    main()
