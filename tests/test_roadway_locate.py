"""Tags on the simulated roadways of issue 20, located as `roadtwin locate` and the live locator
do: roof-only anchors (coplanar), the gate of a 300-tag roadway, machines on the floor.

The bars of the issue are held on one seed here; tests/bench/bench_roadway.py prints them per
seed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from roadtwin.config import SiteConfig, parse_site
from roadtwin.formats import read_anchors, read_fixes_csv
from roadtwin.geometry.roadway import station
from roadtwin.locator.batch import LocateOptions, locate_files
from roadtwin.locator.service import LocatorCore, settings_from_site
from roadtwin.messages import TdoaFrame
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.files import SCENARIOS, build_scenario, simulate_to_dir
from roadtwin.sim.generate import Simulation, simulate, sync_frames
from roadtwin.sim.site import Scenario

ROOF_Z_M = 3.45


def _errors(out: Path) -> tuple[np.ndarray, np.ndarray, int]:
    truth = read_fixes_csv(out / "truth_fixes.csv")
    key = {(g, round(float(t), 6)): p for g, t, p in zip(truth.tag, truth.t_s, truth.pos_m,
                                                          strict=True)}  # fmt: skip
    got = read_fixes_csv(out / "fixes.csv")
    err = np.array([p - key[(g, round(float(t), 6))]
                    for g, t, p in zip(got.tag, got.t_s, got.pos_m, strict=True)])  # fmt: skip
    return err, got.pos_m, len(truth)


def test_roof_only_roadway_meets_the_bar(tmp_path: Path) -> None:
    """10 anchors on the roof at one height over 40 m, 10 % NLOS, `roadtwin locate --filter
    mckf`: >= 98 % of the blinks located, RMSE <= 15 cm, p95 <= 25 cm, none above the roof."""
    simulate_to_dir(tmp_path, "roof_only", seed=1, nlos_share=0.1)
    proc = subprocess.run(
        [sys.executable, "-m", "roadtwin.cli", "locate", "--anchors", str(tmp_path / "anchors.json"),
         "--input", str(tmp_path / "tdoa.csv"), "--output", str(tmp_path / "fixes.csv"),
         "--filter", "mckf"], capture_output=True, text=True, check=False)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    err, pos, n_blinks = _errors(tmp_path)
    n = np.linalg.norm(err, axis=1)
    assert len(n) >= 0.98 * n_blinks
    assert np.sqrt(np.mean(n**2)) <= 0.15
    assert np.percentile(n, 95) <= 0.25
    assert np.all(pos[:, 2] < ROOF_Z_M)  # the mirror above the roof is never returned


def test_roof_only_without_the_roadway_is_refused_as_degenerate(tmp_path: Path) -> None:
    """The same anchors without a roadway: nothing says which side of the roof the tag is."""
    simulate_to_dir(tmp_path, "roof_only", seed=1, los=True, duration_s=3.0)
    doc = json.loads((tmp_path / "anchors.json").read_text())
    del doc["roadway"]
    (tmp_path / "anchors.json").write_text(json.dumps(doc))
    proc = subprocess.run(
        [sys.executable, "-m", "roadtwin.cli", "locate", "--anchors", str(tmp_path / "anchors.json"),
         "--input", str(tmp_path / "tdoa.csv"), "--output", str(tmp_path / "fixes.csv"),
         "--filter", "none"], capture_output=True, text=True, check=False)  # fmt: skip
    assert proc.returncode == 2
    assert "no fix" in proc.stderr and "give ANCHORS.json its \"roadway\"" in proc.stderr


def test_300_tags_at_0_3_to_2_5_m_lose_none_to_the_gate(tmp_path: Path) -> None:
    """21 anchors at 1.8 - 3.4 m on the walls and the roof of a 100 m roadway; 300 tags from
    0.3 to 2.5 m over the floor (the anchors' band +- 1 m refused a quarter of them)."""
    simulate_to_dir(tmp_path, "roadway_tags", n_tags=300, seed=1, los=True, duration_s=4.0)
    _, fixes = locate_files(tmp_path / "anchors.json", tmp_path / "tdoa.csv",
                            tmp_path / "fixes.csv", LocateOptions(filter="none"))  # fmt: skip
    assert fixes.counters["snapshot_outside_site"] == 0
    err, pos, n_blinks = _errors(tmp_path)
    assert len(pos) == n_blinks
    assert pos[:, 2].min() < 0.5  # the low tags are there
    assert np.median(np.linalg.norm(err, axis=1)) < 0.15


def _frames(site: SiteConfig, sim: Simulation) -> list[TdoaFrame]:
    rows = sync_frames(sim.records)
    rec = sim.records
    out = []
    for b in np.unique(rows.blink):
        sel = np.flatnonzero(rows.blink == b)
        out.append(TdoaFrame(
            site=site.name, tag=rec.tag_ids[rec.tag[b]], seq=int(rec.seq[b]),
            t_ns=round(float(rec.t_s[b]) * 1e9), anchor_a=rows.anchor_ids[rows.anchor_a[sel[0]]],
            anchor_b=[rows.anchor_ids[i] for i in rows.anchor_b[sel]],
            tdoa_m=[float(v) for v in rows.tdoa_m[sel]], rx_count=1 + sel.size, source="sim"))
    return out


def site_of(sc: Scenario) -> SiteConfig:
    """A site file for a simulated roadway: its anchors, machines and [site.roadway]."""
    assert sc.roadway is not None
    data = {
        "site": {"name": sc.name.replace("_", "-"),
                 "roadway": {"axis_m": sc.roadway.axis_m.tolist(), "width_m": sc.roadway.width_m,
                             "height_m": sc.roadway.height_m}},
        "anchors": [{"id": a.id, "position_m": list(a.position)} for a in sc.anchors],
        "machines": [{"id": m.id, "tags": {k: list(v) for k, v in m.tags.items()}}
                     for m in sc.machines],
        "bus": {"mode": "peer"},
        "locator": {"sigma_toa_m": 0.05},
    }  # fmt: skip
    return parse_site(data, f"{sc.name}.toml")


def test_live_locator_locates_roof_only_anchors() -> None:
    sc = build_scenario("roof_only")
    site = site_of(sc)
    assert site.roadway is not None
    sim = simulate(sc, 4.0, 3, ChannelConfig.los())
    core = LocatorCore(settings_from_site(site))
    frames = _frames(site, sim)
    fixes = []
    for k in range(0, len(frames), 30):
        fixes += core.process(frames[k : k + 30])
    counters = core.counters()
    assert counters.get("snapshot_degenerate_geometry", 0) == 0
    assert len(fixes) >= 0.98 * len(frames)
    rec = sim.records
    truth = {(rec.tag_ids[rec.tag[b]], round(float(rec.t_s[b]) * 1e9)): sim.truth.tag_pos_m[b]
             for b in range(rec.t_s.size)}  # fmt: skip
    err = np.array([np.linalg.norm(np.array([f.x_m, f.y_m, f.z_m]) - truth[(f.tag, f.t_ns)])
                    for f in fixes if f.t_ns >= 1e9])  # fmt: skip
    assert np.median(err) < 0.1 and np.all(err < 1.0)
    assert all(f.z_m < ROOF_Z_M for f in fixes)


@pytest.mark.parametrize("name", ["roadway", "roof_only", "walls_roof", "roadway_100"])
def test_simulated_machines_stand_on_the_roadway_floor(name: str, tmp_path: Path) -> None:
    sc = build_scenario(name)
    assert sc.roadway is not None
    sim = simulate(sc, 5.0, 1, ChannelConfig.los())
    for m in sc.machines:
        assert m.origin_height_m is not None
        centre = sim.truth.pose_pos_m[m.id]
        v = station(sc.roadway, centre).vertical_m
        np.testing.assert_allclose(v, m.origin_height_m, atol=0.05)  # level up to the wobble
    paths = simulate_to_dir(tmp_path, name, seed=1, los=True, duration_s=1.0)
    anchors = read_anchors(paths["anchors"])
    assert anchors.roadway is not None
    body = json.loads(paths["body"].read_text())
    assert body["origin_height_m"] == sc.machines[0].origin_height_m


def test_simulate_lists_the_roadway_scenarios() -> None:
    proc = subprocess.run([sys.executable, "-m", "roadtwin.cli", "simulate", "--help"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    for name in ("roof-only", "walls-roof", "roadway-100", "roadway-tags"):
        assert name in proc.stdout
    assert {"roof_only", "walls_roof", "roadway_100", "roadway_tags"} <= set(SCENARIOS)
    anchors = build_scenario("roof_only").anchor_positions
    assert len(anchors) == 10 and np.ptp(anchors[:, 2]) == 0.0 and np.ptp(anchors[:, 0]) == 40
    wr = build_scenario("walls_roof").anchor_positions
    assert len(wr) == 8 and 5.0 <= np.diff(wr[:, 0]).max() <= 6.0
    r100 = build_scenario("roadway_100")
    assert len(r100.anchors) == 21 and len(r100.machines) == 3
    z = r100.anchor_positions[:, 2]
    assert z.min() == 1.8 and z.max() == 3.4


def test_a_sites_simulated_machines_stand_on_its_roadway_floor() -> None:
    """`roadtwin up --config` with a roadway: the machines drive its (bent) centreline on its
    floor, at their origin height, not at a height derived from the anchors."""
    from roadtwin.sim.live import DERIVED_ORIGIN_HEIGHT_M, scenario_for_site

    sc = build_scenario("roadway_100")
    site = site_of(sc)
    bent = {"axis_m": [[0.0, 0.0, 0.0], [50.0, 0.0, 1.0], [100.0, 8.0, 0.5]], "width_m": 5.0,
            "height_m": 3.5}  # fmt: skip
    data = {"site": {"name": "bent", "roadway": bent},
            "anchors": [{"id": a.id, "position_m": [a.position_m[0], a.position_m[1]
                                                   + (0.16 * max(a.position_m[0] - 50, 0)),
                                                   a.position_m[2] + 0.5]}
                        for a in site.anchors],
            "machines": [{"id": m.id, "tags": {k: list(v) for k, v in m.tags.items()}}
                         for m in site.machines],
            "bus": {"mode": "peer"}}  # fmt: skip
    bent_site = parse_site(data, "bent.toml")
    road = bent_site.roadway
    assert road is not None
    live = scenario_for_site(bent_site)
    sim = simulate(live, 60.0, 1, ChannelConfig.los())
    for m in live.machines:
        st = station(road, sim.truth.pose_pos_m[m.id])
        np.testing.assert_allclose(st.vertical_m, DERIVED_ORIGIN_HEIGHT_M, atol=0.05)
        np.testing.assert_allclose(st.transverse_m, 0.0, atol=0.05)
        # level along the grade: the pitch follows the design grade (+- the lap's tilt)
        pitch = sim.truth.pose_angles_deg[m.id][:, 1]
        assert np.all(np.abs(pitch - np.degrees(st.design_grade_rad)) < 1.0)
