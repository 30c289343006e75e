"""Site simulator: determinism, channel model, TDOA derivation, scenarios and the file set."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from helpers import LAB_4_JSON
from roadtwin.errors import ConfigError
from roadtwin.geometry.pose import rigid_fit
from roadtwin.geometry.tdoa import ranges
from roadtwin.sim import (
    SPEED_OF_LIGHT_MPS,
    ChannelConfig,
    async_pairs,
    many_tags,
    paper_lab,
    roadway,
    simulate,
    simulate_to_dir,
    sync_frames,
    write_scenario_files,
)
from roadtwin.sim.site import PAPER_STATION_ANGLES_DEG, PAPER_STATION_X_M
from roadtwin.sim.trajectory import DEFAULT_WOBBLE

SEED = 20240611


def _record_arrays(sim):  # every array a consumer can see
    r = sim.records
    return [r.tag, r.seq, r.t_s, r.rx_time_s, r.heard, r.nlos, r.error_m, sim.truth.tag_pos_m]


def test_same_seed_bit_identical_different_seed_differs() -> None:
    sc = paper_lab()
    a = simulate(sc, 20.0, SEED)
    b = simulate(paper_lab(), 20.0, SEED)
    c = simulate(sc, 20.0, SEED + 1)
    for x, y in zip(_record_arrays(a), _record_arrays(b), strict=True):
        assert x.dtype == y.dtype
        assert np.array_equal(x, y, equal_nan=True)
    fa, fb = sync_frames(a.records), sync_frames(b.records)
    assert np.array_equal(fa.tdoa_m, fb.tdoa_m)
    assert not np.array_equal(a.records.rx_time_s, c.records.rx_time_s, equal_nan=True)
    assert not np.array_equal(a.records.heard, c.records.heard)
    # truth does not depend on the seed
    assert np.array_equal(a.truth.tag_pos_m, c.truth.tag_pos_m)


def test_noise_free_tdoas_are_exact_against_truth() -> None:
    sim = simulate(paper_lab(), 30.0, SEED, ChannelConfig.ideal())
    rec = sim.records
    assert rec.heard.all()
    # Independent truth: ranges from the truth tag positions and the anchor table.
    r = ranges(sim.truth.tag_pos_m, sim.scenario.anchor_positions)
    # float64 receive times at t <= 30 s resolve ~30 * 2.2e-16 s, i.e. ~2 um per arrival
    tol = 4 * 30.0 * np.finfo(float).eps * SPEED_OF_LIGHT_MPS
    for rows in (sync_frames(rec), async_pairs(rec)):
        assert len(rows) > 0
        truth = r[rows.blink, rows.anchor_b] - r[rows.blink, rows.anchor_a]
        assert np.max(np.abs(rows.tdoa_m - truth)) < tol
        assert np.max(np.abs(rows.tdoa_true_m - truth)) < 1e-12


def test_receive_time_is_emission_plus_flight_time() -> None:
    sim = simulate(paper_lab(), 5.0, SEED, ChannelConfig.ideal())
    rec = sim.records
    tof = (rec.rx_time_s - rec.t_s[:, None]) * SPEED_OF_LIGHT_MPS
    np.testing.assert_allclose(tof, rec.range_m, atol=1e-5)
    flat = rec.flat()
    assert set(flat) == {"tag", "seq", "t_s", "anchor", "rx_time_s", "heard", "nlos"}
    assert all(v.shape == (rec.heard.size,) for v in flat.values())
    assert np.array_equal(flat["anchor"][:8], [0, 1, 2, 3, 0, 1, 2, 3])


def test_nlos_bias_positive_only_while_obstructed() -> None:
    cfg = ChannelConfig.los(0.0).with_(nlos=True, nlos_extra_sigma_m=0.0)
    sim = simulate(many_tags(30, site="paper_lab"), 60.0, SEED, cfg)
    rec = sim.records
    assert rec.nlos.any() and (~rec.nlos).any()
    assert np.all(rec.nlos_bias_m[rec.nlos] >= cfg.nlos_bias_min_m)
    assert np.all(rec.nlos_bias_m[rec.nlos] <= cfg.nlos_bias_max_m)
    assert np.all(rec.nlos_bias_m[~rec.nlos] == 0.0)
    # the only error source here is the bias: the measured range is never short
    np.testing.assert_array_equal(rec.error_m, rec.nlos_bias_m)
    # stationary obstructed fraction = mean_obstructed / (mean_clear + mean_obstructed) = 0.2
    frac = rec.nlos.mean()
    assert abs(frac - 0.2) < 0.03
    # one bias per episode: within a link, the bias changes only where the state changes
    tag0 = rec.tag == 0
    bias = rec.nlos_bias_m[tag0, 0]
    state = rec.nlos[tag0, 0]
    changed_bias = np.diff(bias) != 0
    changed_state = np.diff(state)
    assert np.all(changed_bias <= changed_state)


def test_markov_episode_durations_match_configuration() -> None:
    cfg = ChannelConfig.los(0.0).with_(nlos=True, mean_clear_s=3.0, mean_obstructed_s=1.0)
    sim = simulate(many_tags(60, site="paper_lab"), 120.0, SEED, cfg)
    rec = sim.records
    n_obst, n_runs = 0, 0
    for k in range(60):
        s = rec.nlos[rec.tag == k].T.astype(int)  # (M, n_blinks) per link
        d = np.diff(s, axis=1)
        n_runs += int((d == 1).sum())
        n_obst += int(s[:, 1:].sum())
    dt = 0.1  # 10 Hz blinks
    mean_run_s = n_obst / n_runs * dt
    # an exponential 1 s episode seen at 0.1 s steps lasts on average dt / (1 - exp(-dt / 1 s))
    expected = dt / (1.0 - np.exp(-dt / 1.0))
    assert abs(mean_run_s - expected) < 0.05


def test_heard_fraction_close_to_configured() -> None:
    cfg = ChannelConfig.los(0.0).with_(p_miss=0.3)
    sim = simulate(many_tags(30, site="paper_lab"), 20.0, SEED, cfg)
    heard = sim.records.heard
    n = heard.size
    assert abs(heard.mean() - 0.7) < 5 * np.sqrt(0.21 / n)
    assert (heard.sum(axis=1) < 4).any()  # some blinks reach fewer than 4 anchors
    frames = sync_frames(sim.records)
    per_blink = np.bincount(frames.blink, minlength=heard.shape[0])
    expected = np.where(heard.sum(axis=1) >= 2, heard.sum(axis=1) - 1, 0)
    np.testing.assert_array_equal(per_blink, expected)


def test_range_limit_in_roadway() -> None:
    sim = simulate(roadway(), 10.0, SEED, ChannelConfig().with_(p_miss=0.0))
    rec = sim.records
    assert not rec.heard[rec.range_m > 60.0].any()
    assert rec.heard[rec.range_m <= 60.0].all()


def test_outliers_positive_and_rare() -> None:
    cfg = ChannelConfig.los(0.0).with_(p_outlier=0.01)
    sim = simulate(many_tags(30, site="paper_lab"), 30.0, SEED, cfg)
    rec = sim.records
    p = rec.outlier.mean()
    assert abs(p - 0.01) < 5 * np.sqrt(0.01 * 0.99 / rec.outlier.size)
    assert np.all(rec.error_m[rec.outlier] >= cfg.outlier_min_m)
    assert np.all(rec.error_m[~rec.outlier] == 0.0)


def test_los_channel_is_gaussian_with_configured_sigma() -> None:
    sim = simulate(many_tags(30, site="paper_lab"), 20.0, SEED, ChannelConfig.los(0.05))
    rec = sim.records
    assert rec.heard.all() and not rec.nlos.any() and not rec.outlier.any()
    assert abs(rec.error_m.std() - 0.05) < 0.002 and abs(rec.error_m.mean()) < 0.002
    fr = sync_frames(rec)
    # TDOA error = n_b - n_a: variance 2 sigma^2
    assert abs((fr.tdoa_m - fr.tdoa_true_m).std() - 0.05 * np.sqrt(2)) < 0.003


def test_sync_reference_is_first_heard_anchor() -> None:
    sim = simulate(paper_lab(), 20.0, SEED, ChannelConfig().with_(p_miss=0.3))
    rec = sim.records
    fr = sync_frames(rec)
    first = np.argmax(rec.heard, axis=1)
    np.testing.assert_array_equal(fr.anchor_a, first[fr.blink])
    assert np.all(fr.anchor_b != fr.anchor_a)
    assert np.all(rec.heard[fr.blink, fr.anchor_b])
    assert np.all(fr.t_s == rec.t_s[fr.blink])
    er = sync_frames(rec, reference="earliest")
    rx = np.where(rec.heard, rec.rx_time_s, np.inf)
    np.testing.assert_array_equal(er.anchor_a, np.argmin(rx, axis=1)[er.blink])
    with pytest.raises(ConfigError):
        sync_frames(rec, reference="loudest")


def test_async_pairs_follow_ring_order() -> None:
    sim = simulate(paper_lab(), 10.0, SEED, ChannelConfig.los())
    rows = async_pairs(sim.records)
    for k in range(3):
        sel = rows.tag == k
        a, b = rows.anchor_a[sel], rows.anchor_b[sel]
        assert np.array_equal(a[:8], [0, 1, 2, 3, 0, 1, 2, 3])  # A-B, B-C, C-D, D-A, ...
        np.testing.assert_array_equal(b, (a + 1) % 4)
        np.testing.assert_array_equal(np.diff(a) % 4, np.ones(a.size - 1))
        assert np.all(np.diff(rows.t_s[sel]) > 0)  # each pair at its own instant
    custom = async_pairs(sim.records, ring=(3, 1, 0))
    assert set(zip(custom.anchor_a.tolist(), custom.anchor_b.tolist(), strict=True)) == {
        (3, 1),
        (1, 0),
        (0, 3),
    }
    # with losses a pair is skipped, never replaced by another pair
    lossy = async_pairs(simulate(paper_lab(), 10.0, SEED, ChannelConfig()).records)
    assert len(lossy) < len(rows)
    np.testing.assert_array_equal(lossy.anchor_b, (lossy.anchor_a + 1) % 4)


def test_paper_lab_trajectory_holds_table1_attitudes() -> None:
    sc = paper_lab()
    m = sc.machine("RH1")
    assert sc.anchor_ids == ("A", "B", "C", "D")
    assert m.tag_ids == ("E", "F", "G")
    traj = m.trajectory
    wob = np.abs(DEFAULT_WOBBLE.amplitude_deg).sum(axis=0)  # max wobble per axis
    mid_dwell = traj.times_s[0::2] + 2.5  # middle of each 5 s dwell
    pos, ang = traj.evaluate(mid_dwell)
    np.testing.assert_allclose(pos[:, 0], PAPER_STATION_X_M)
    np.testing.assert_allclose(pos[:, 1:], np.tile([1.0, 0.7], (8, 1)))
    assert np.all(np.abs(ang - np.array(PAPER_STATION_ANGLES_DEG)) <= wob + 1e-12)
    assert sc.default_duration_s == pytest.approx(8 * 5.0 + 7 * 5.0)
    sim = simulate(sc, None, SEED)
    per_tag = np.bincount(sim.records.tag)
    assert per_tag.tolist() == [750, 750, 750]  # 75 s at 10 Hz
    cont = paper_lab("continuous")
    p2, _ = cont.machines[0].trajectory.evaluate(np.array([0.0, 17.5, 35.0]))
    np.testing.assert_allclose(p2[:, 0], [1.0, 2.75, 4.5])
    with pytest.raises(ConfigError):
        paper_lab("hover")


def test_truth_pose_agrees_with_truth_tag_positions() -> None:
    sim = simulate(paper_lab(), 20.0, SEED)
    rec = sim.records
    body = sim.scenario.machines[0].body
    pos = sim.truth.tag_pos_m.reshape(-1, 3, 3)  # blinks sorted by t then tag: E, F, G per cycle
    assert np.all(rec.tag.reshape(-1, 3) == [0, 1, 2])
    fit = rigid_fit(pos, body)
    np.testing.assert_allclose(fit.t, sim.truth.pose_pos_m["RH1"], atol=1e-9)
    ang = sim.truth.pose_angles_deg["RH1"]
    np.testing.assert_allclose(fit.heading_deg, ang[:, 0], atol=1e-9)
    np.testing.assert_allclose(fit.pitch_deg, ang[:, 1], atol=1e-9)
    np.testing.assert_allclose(fit.roll_deg, ang[:, 2], atol=1e-9)


def test_many_tags_and_roadway_layout() -> None:
    sc = many_tags(1000)
    assert len(sc.tag_ids) == 1000 and len(set(sc.tag_ids)) == 1000
    assert sc.machines[-1].tag_ids == ("M0334E",)
    rw = roadway()
    a = rw.anchor_positions
    assert a.shape[0] >= 12
    assert a[:, 0].min() >= 0 and a[:, 0].max() <= 80
    assert a[:, 1].min() >= 0 and a[:, 1].max() <= 5 and a[:, 2].max() <= 3.5
    assert len(np.unique(a[:, 0])) > a.shape[0] / 2  # staggered, not in cross-section rings
    sim = simulate(many_tags(7, site="paper_lab"), 2.0, SEED)
    assert sim.records.heard.shape == (7 * 20, 4)


def _read_csv(path: Path) -> tuple[str, list[list[str]]]:
    lines = path.read_text(encoding="utf-8").splitlines()
    return lines[0], list(csv.reader(lines[1:]))


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_files_written_with_exact_formats(tmp_path: Path, mode: str) -> None:
    sc = paper_lab()
    paths = write_scenario_files(tmp_path, sc, 10.0, SEED, mode=mode, los=False)
    anchors = json.loads(paths["anchors"].read_text())
    # the anchors, and the room as the lab's roadway (as the default site's [site.roadway])
    assert anchors == {**LAB_4_JSON, "roadway": {"axis_m": [[0.0, 1.5, 0.0], [6.0, 1.5, 0.0]],
                                                 "width_m": 3.0, "height_m": 3.0}}
    body = json.loads(paths["body"].read_text())
    assert body == {
        "tags": {"E": [-0.75, 0.75, 0.35], "F": [0.75, 0.75, 0.35], "G": [-0.75, -0.75, 0.35]},
        "track_gauge_m": 2.0,  # the simulated PLC's crawler gauge
        "origin_height_m": 0.7,  # the lab machine's centre over the floor (z = 0)
    }
    header, plc = _read_csv(paths["plc"])
    assert header == "t,name,value"
    assert {r[1] for r in plc} == {"inclinometer_pitch_deg", "inclinometer_roll_deg",
                                   "track_left_speed_mps", "track_right_speed_mps"}  # fmt: skip
    assert len(plc) == 4 * 100 and float(plc[0][0]) == 0.05  # 10 Hz over 10 s
    header, rows = _read_csv(paths["tdoa"])
    assert header == "t,tag,anchor_a,anchor_b,tdoa_m"
    sim = simulate(sc, 10.0, SEED)
    expected = sync_frames(sim.records) if mode == "sync" else async_pairs(sim.records)
    assert len(rows) == len(expected)
    got = np.array([float(r[4]) for r in rows])
    np.testing.assert_allclose(got, expected.tdoa_m, atol=1e-9)
    ids = sim.scenario.anchor_ids
    assert [r[2] for r in rows[:5]] == [ids[i] for i in expected.anchor_a[:5]]
    assert {r[1] for r in rows} == {"E", "F", "G"}

    header, fixes = _read_csv(paths["truth_fixes"])
    assert header == "t,tag,x,y,z"
    assert len(fixes) == 300
    fx = np.array([[float(v) for v in (r[0], r[2], r[3], r[4])] for r in fixes])
    np.testing.assert_allclose(fx[:, 1:], sim.truth.tag_pos_m, atol=1e-9)
    assert {r[0] for r in rows} <= {r[0] for r in fixes}  # tdoa t values join the truth
    header, pose = _read_csv(paths["truth_pose"])
    assert header == "t,x,y,z,heading_deg,pitch_deg,roll_deg"
    assert len(pose) == 100 and all(len(r) == 7 for r in pose)
    np.testing.assert_allclose([float(v) for v in pose[0][1:4]], [1.0, 1.0, 0.7], atol=1e-9)


def test_simulate_to_dir_options(tmp_path: Path) -> None:
    paths = simulate_to_dir(tmp_path / "los", "paper_lab", duration_s=3.0, seed=1, los=True)
    _, rows = _read_csv(paths["tdoa"])
    assert len(rows) == 3 * 30 * 3  # 3 tags x 30 blinks, all 4 anchors heard: 3 rows each
    p2 = simulate_to_dir(tmp_path / "rw", "roadway", duration_s=2.0, seed=1, mode="async")
    assert json.loads(p2["anchors"].read_text())["anchors"][0]["id"] == "L01"
    with pytest.raises(ConfigError):
        simulate_to_dir(tmp_path / "x", "moon")
    with pytest.raises(ConfigError):
        simulate_to_dir(tmp_path / "x", "paper_lab", mode="tdoa4")
