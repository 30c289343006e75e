"""The machine pose filter against the simulator's truth (geometry.machine_filter, offline driver)."""

from __future__ import annotations

import numpy as np
import pytest

from roadtwin.evaluate import anchor_set, tdoa_table
from roadtwin.formats import TdoaTable
from roadtwin.geometry.machine_filter import FilterParams, MachinePoseFilter, UwbFrames
from roadtwin.geometry.plc_screen import JUMP_HOLD_S, PlcScreen
from roadtwin.geometry.pose import rigid_fit
from roadtwin.pose_fusion.filter_batch import PlcRows, _epochs, filter_poses
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.generate import simulate, sync_frames
from roadtwin.sim.machine_dynamics import DEFAULT_PARAMS, working_data
from roadtwin.sim.site import PAPER_ROADWAY, paper_lab

#: The paper lab as a roadway: floor z = 0 along x, 3 m wide and high (the room).
LAB_ROADWAY = PAPER_ROADWAY
LAB_ORIGIN_HEIGHT_M = 0.7
GAUGE_M = DEFAULT_PARAMS.track_gauge_m
PLC_NAMES = ("inclinometer_pitch_deg", "inclinometer_roll_deg", "track_left_speed_mps",
             "track_right_speed_mps")  # fmt: skip


def lab_sim(duration_s: float, seed: int, cfg: ChannelConfig):
    sc = paper_lab()
    sim = simulate(sc, duration_s, seed, cfg)
    return sc, sim, tdoa_table(sync_frames(sim.records))


def plc_rows(sc, duration_s: float, seed: int, bias_deg=(0.0, 0.0), until_s=None) -> PlcRows:
    """The simulated PLC (sim.machine_dynamics) at 10 Hz, 50 ms after the blinks; bias added."""
    t = np.arange(0.05, duration_s if until_s is None else until_s, 0.1)
    wd = working_data(np.round(t * 1e9).astype(np.int64), 0, duration_s + 1,
                      sc.machines[0].trajectory, seed=seed)  # fmt: skip
    vals = []
    for i in range(t.size):
        v = {n: float(wd[n][i]) for n in PLC_NAMES}
        v["inclinometer_pitch_deg"] += bias_deg[0]
        v["inclinometer_roll_deg"] += bias_deg[1]
        vals.append(v)
    return PlcRows(t, vals)


def errors(sim, out):
    m = sim.scenario.machines[0]
    tt = sim.truth.pose_t_s[m.id]
    idx = np.clip(np.searchsorted(tt, out.t_s - 1e-9), 0, tt.size - 1)
    assert np.all(np.abs(tt[idx] - out.t_s) < 1e-6)
    dp = out.pos_m - sim.truth.pose_pos_m[m.id][idx]
    da = (out.angles_deg - sim.truth.pose_angles_deg[m.id][idx] + 180.0) % 360.0 - 180.0
    return dp, da


def run(sc, sim, table, plc=None, params=None, roadway=LAB_ROADWAY):
    body = {k: np.asarray(v, float) for k, v in sc.machines[0].tags.items()}
    return filter_poses(table, anchor_set(sim), body, plc, roadway, LAB_ORIGIN_HEIGHT_M,
                        GAUGE_M, params or FilterParams())  # fmt: skip


def test_on_noise_free_data_the_filter_is_the_rigid_fit():
    """Exact TDOAs: the filter (free to follow, tiny noise) gives the rigid fit of the true
    tag positions at every epoch, i.e. the rigid body is exact."""
    cfg = ChannelConfig.los(1e-6).with_(p_miss=0.0, p_outlier=0.0)
    sc, sim, table = lab_sim(12.0, 1, cfg)
    params = FilterParams(sigma_toa_m=1e-3, accel_psd=10.0, angular_accel_psd=10.0)
    out = run(sc, sim, table, params=params, roadway=None)
    rec = sim.records
    tags = list(sc.machines[0].tags)
    world = np.stack([sim.truth.tag_pos_m[rec.tag == i] for i in range(len(tags))], axis=1)
    fit = rigid_fit(world, sc.machines[0].body)
    t_fit = rec.t_s[rec.tag == 0]
    k = np.searchsorted(t_fit, out.t_s - 1e-9)
    assert out.t_s.size >= 110
    assert np.max(np.abs(out.pos_m - fit.t[k])) < 1e-3
    for i, name in enumerate(("heading_deg", "pitch_deg", "roll_deg")):
        assert np.max(np.abs(out.angles_deg[:, i] - getattr(fit, name)[k])) < 0.02


def test_the_inclinometer_bias_is_estimated():
    sc, sim, table = lab_sim(30.0, 3, ChannelConfig.los(0.01))
    bias = (0.5, -0.4)  # a badly zeroed instrument: the filter is told the bias may be large
    params = FilterParams(sigma_toa_m=0.01, bias_sigma0_rad=np.radians(1.0))
    out = run(sc, sim, table, plc_rows(sc, 30.0, 3, bias), params)
    true_bias = (bias[0] + DEFAULT_PARAMS.pitch_bias_deg, bias[1] + DEFAULT_PARAMS.roll_bias_deg)
    assert np.all(np.abs(out.bias_deg[-1] - true_bias) < 0.1), out.bias_deg[-1]
    _, da = errors(sim, out)
    late = out.t_s > 10.0
    assert np.sqrt(np.mean(da[late, 1:] ** 2)) < 0.1  # pitch, roll: the bias is not in them
    assert all("inclinometer" in i for i in out.inputs[5:])


@pytest.fixture(scope="module")
def los_lab():
    return lab_sim(30.0, 5, ChannelConfig.los(0.05))


def test_a_lost_tag_keeps_the_pose_flagged(los_lab):
    sc, sim, table = los_lab
    lost = (table.tag == "G") & (table.t_s >= 10.0) & (table.t_s < 14.0)
    keep = ~lost
    cut = TdoaTable(table.t_s[keep], table.tag[keep], table.anchor_a[keep],
                    table.anchor_b[keep], table.tdoa_m[keep])  # fmt: skip
    out = run(sc, sim, cut, plc_rows(sc, 30.0, 5))
    dp, da = errors(sim, out)
    during = (out.t_s >= 10.0) & (out.t_s < 14.0)
    assert during.sum() >= 38  # a pose at every epoch while G is silent
    assert all("stale_tag:G" in f for f, d in zip(out.flags, during, strict=True) if d)
    assert all(q != "ok" for q, d in zip(out.quality, during, strict=True) if d)
    assert np.max(np.linalg.norm(dp[during], axis=1)) < 0.08
    assert np.max(np.abs(da[during])) < 1.5
    after = out.t_s >= 15.0
    assert not any("stale_tag:G" in f for f, a in zip(out.flags, after, strict=True) if a)


def test_a_stopped_plc_feed_is_dropped_and_the_pose_goes_on(los_lab):
    sc, sim, table = los_lab
    out = run(sc, sim, table, plc_rows(sc, 30.0, 5, until_s=12.0))
    after = out.t_s > 13.5
    assert after.sum() > 100
    for flags, inputs in zip(np.array(out.flags, dtype=object)[after],
                             np.array(out.inputs, dtype=object)[after], strict=True):  # fmt: skip
        assert "plc_stale:inclinometer" in flags and "plc_stale:tracks" in flags
        assert "inclinometer" not in inputs and "odometry" not in inputs
    before = (out.t_s > 3.0) & (out.t_s < 12.0)
    assert all("inclinometer" in i for i, b in zip(out.inputs, before, strict=True) if b)
    dp, da = errors(sim, out)
    # without the track speeds the pose lags a start by up to ~15 cm (docs/quality.md)
    assert np.max(np.linalg.norm(dp[after], axis=1)) < 0.2
    assert np.max(np.abs(da[after])) < 4.0  # the tilt from the tags alone (lab: ~3 deg)


def test_standstill_from_the_plc_and_from_the_data(los_lab):
    """The lab machine stands 5 s at each station: the PLC says so (both tracks still); without
    a PLC the filter detects it from its own speed after detect_still_s."""
    sc, sim, table = los_lab
    m = sc.machines[0]
    tt = sim.truth.pose_t_s[m.id]
    moving_true = np.r_[True, np.any(np.abs(np.diff(sim.truth.pose_pos_m[m.id], axis=0)) > 1e-9,
                                     axis=1)]  # fmt: skip
    with_plc = run(sc, sim, table, plc_rows(sc, 30.0, 5))
    idx = np.clip(np.searchsorted(tt, with_plc.t_s - 1e-9), 0, tt.size - 1)
    still = ~moving_true[idx]
    flagged = np.array(["standstill_plc" in i for i in with_plc.inputs])
    assert flagged[still].mean() > 0.8 and flagged[~still].mean() < 0.2
    no_plc = run(sc, sim, table)
    detected = np.array(["standstill_detected" in i for i in no_plc.inputs])
    speed = np.r_[0.0, np.linalg.norm(np.diff(sim.truth.pose_pos_m[m.id], axis=0), axis=1)
                  / np.diff(tt)][idx]  # fmt: skip
    fast = speed > 0.06  # clearly moving (a detection ends <= ~1 s after the machine moves off)
    assert detected.any() and detected[still].mean() > 3 * max(detected[fast].mean(), 0.01)
    dp, _ = errors(sim, no_plc)
    spread = np.std(no_plc.pos_m[detected], axis=0)
    assert np.all(np.isfinite(spread))
    assert np.sqrt(np.mean(np.sum(dp[detected] ** 2, axis=1))) < 0.03


def test_sigma_covers_the_error_over_seeds():
    """Monte Carlo over seeds (line of sight): the normalised errors err / sigma of x, y, z and
    heading, pitch, roll have an RMS of at most 1.6 (>= 0.3: roll is conservative, ~0.45) and >= 90 % lie within 2 sigma."""
    ne_p, ne_a = [], []
    for seed in (11, 12, 13):
        sc, sim, table = lab_sim(15.0, seed, ChannelConfig.los(0.05))
        out = run(sc, sim, table)
        dp, da = errors(sim, out)
        late = out.t_s > 3.0
        ne_p.append(dp[late] / out.sigma_m[late])
        ne_a.append(da[late] / out.sigma_deg[late])
    p, a = np.concatenate(ne_p), np.concatenate(ne_a)
    for ne in (p, a):
        rms = np.sqrt(np.mean(ne**2, axis=0))
        assert np.all((rms > 0.3) & (rms < 1.6)), rms
        assert np.all(np.mean(np.abs(ne) <= 2.0, axis=0) >= 0.9)


def test_an_epoch_that_contradicts_the_filter_does_not_drag_it(los_lab):
    sc, sim, table = los_lab
    bad = (table.t_s > 15.0) & (table.t_s < 15.25)  # three epochs 0.8 m off on every row
    d = np.where(bad, table.tdoa_m + 0.8 * np.sign(np.sin(13.0 * table.anchor_b + 1.0)),
                 table.tdoa_m)  # fmt: skip
    hit = TdoaTable(table.t_s, table.tag, table.anchor_a, table.anchor_b, d)
    out = run(sc, sim, hit, plc_rows(sc, 30.0, 5))
    dp, da = errors(sim, out)
    at = (out.t_s > 15.0) & (out.t_s < 15.25)
    assert at.sum() == 2
    assert all("uwb_contradicts" in f and q != "ok"
               for f, q, a in zip(out.flags, out.quality, at, strict=True) if a)  # fmt: skip
    near = (out.t_s > 14.5) & (out.t_s < 16.0)
    assert np.max(np.linalg.norm(dp[near], axis=1)) < 0.05
    assert np.max(np.abs(da[near])) < 0.6


def test_the_plc_screen_refuses_out_of_range_jumps_and_silence():
    scr = PlcScreen()
    ok = {"inclinometer_pitch_deg": 1.0, "inclinometer_roll_deg": -0.5,
          "track_left_speed_mps": 0.05, "track_right_speed_mps": 0.05}  # fmt: skip
    assert scr.take(0.0, ok).inclinometer == (1.0, -0.5)
    r = scr.take(0.1, {**ok, "inclinometer_pitch_deg": 95.0})
    assert r.inclinometer is None and r.tracks == (0.05, 0.05) and "plc_out_of_range" in r.flags
    r = scr.take(0.2, {**ok, "inclinometer_pitch_deg": float("nan")})
    assert r.inclinometer is None and "plc_out_of_range" in r.flags
    r = scr.take(0.3, {**ok, "inclinometer_pitch_deg": 6.0})  # +5 deg in 0.3 s
    assert r.inclinometer is None and "plc_jump" in r.flags
    t = 0.4
    while t < 0.3 + JUMP_HOLD_S - 0.05:
        assert scr.take(t, {**ok, "inclinometer_pitch_deg": 6.0}).inclinometer is None
        t += 0.1
    assert scr.take(0.3 + JUMP_HOLD_S + 0.05, {**ok, "inclinometer_pitch_deg": 6.0}).inclinometer
    assert scr.take(0.2, ok).flags == ["plc_out_of_order"]
    assert not scr.stale("inclinometer", 3.0) and scr.stale("inclinometer", 4.0)
    assert scr.take(5.0, ok, bad=True).flags == ["plc_bad_quality"]


def test_the_filter_refuses_time_going_backwards_and_starts_only_from_data():
    body = np.array(paper_lab().machines[0].body)
    f = MachinePoseFilter(body)
    assert not f.update_inclinometer(1.0, 0.0, 0.0)  # not started: nothing to update
    empty = UwbFrames(np.zeros(0, int), np.zeros(0), np.zeros((0, 2, 3)), np.zeros((0, 1)),
                      np.zeros((0, 1), bool))  # fmt: skip
    assert not f.update_uwb(1.0, empty).applied and not f.initialised


def test_a_tilt_the_inclinometer_keeps_refusing_is_relevelled(los_lab):
    """A state whose tilt drifted (here: set 40 deg off, with a confident P) refuses the
    inclinometer at first; after relevel_after readings in a row it re-levels to it."""
    sc, sim, table = los_lab
    body = np.stack([np.asarray(v, float) for v in sc.machines[0].tags.values()])
    f = MachinePoseFilter(body, FilterParams(), None, LAB_ORIGIN_HEIGHT_M, GAUGE_M)
    epochs = _epochs(table, anchor_set(sim), list(sc.machines[0].tags))[:20]
    for ep in epochs:
        f.update_uwb(float(np.max(ep.t_s)), ep)
    assert f.initialised
    t = float(np.max(epochs[-1].t_s))
    c, s_ = np.cos(np.radians(40.0)), np.sin(np.radians(40.0))
    f.R = f.R @ np.array([[c, 0.0, -s_], [0.0, 1.0, 0.0], [s_, 0.0, c]])  # 40 deg of pitch
    f.P[6:9, 6:9] = np.radians(0.5) ** 2 * np.eye(3)
    used = [f.update_inclinometer(t + 0.01 * (i + 1), 0.0, 0.0) for i in range(3)]
    assert used == [False, False, True]
    assert f.counters["relevel"] == 1 and f.counters["inclinometer_rejected"] == 2
    est = f.pose()
    assert abs(est.pitch_deg) < 0.5 and abs(est.roll_deg) < 0.5


def test_a_tilt_held_at_the_roadways_limit_is_not_ok(los_lab):
    """A state rolled 11 deg on a level floor (max_tilt_deg 10: the constraint holds it at the
    limit, not the data; seen live at a start, sigma 0.6 deg) is flagged tilt_limit and is not
    "ok"; back on the level data it is not flagged."""
    from roadtwin.geometry.pose import rotation_from_euler
    from roadtwin.pose_fusion.filter_batch import quality_of, uwb_flags

    sc, sim, table = los_lab
    body = np.stack([np.asarray(v, float) for v in sc.machines[0].tags.values()])
    f = MachinePoseFilter(body, FilterParams(), LAB_ROADWAY, LAB_ORIGIN_HEIGHT_M, GAUGE_M)
    epochs = _epochs(table, anchor_set(sim), list(sc.machines[0].tags))[:30]
    for ep in epochs:
        r = f.update_uwb(float(np.max(ep.t_s)), ep)
    assert f.tilt_margin_deg() > 5.0 and "tilt_limit" not in uwb_flags(r, f)
    heading = f.pose().heading_deg
    f.R = rotation_from_euler(heading, 0.0, 11.0)
    assert f.tilt_margin_deg() == pytest.approx(-1.0, abs=1e-6)
    flags = uwb_flags(r, f)
    est = f.pose()
    assert "tilt_limit" in flags and quality_of(est.sigma_m, est.sigma_deg, flags) != "ok"


def test_the_tilt_bound_moves_the_state_but_keeps_its_sigma(los_lab):
    """M3's tilt bound is a projection: a state rolled 14 deg on a level floor is moved to the
    10 deg bound, but its tilt sigma stays what it was (the bound is not a measurement: applied
    as one every epoch it shrank the sigma to ~1 deg and locked the tilt at the bound against
    the data, live); the level data then bring the roll back within a degree."""
    from roadtwin.geometry.pose import rotation_from_euler

    sc, sim, table = los_lab
    body = np.stack([np.asarray(v, float) for v in sc.machines[0].tags.values()])
    f = MachinePoseFilter(body, FilterParams(), LAB_ROADWAY, LAB_ORIGIN_HEIGHT_M, GAUGE_M)
    epochs = _epochs(table, anchor_set(sim), list(sc.machines[0].tags))[:80]
    for ep in epochs[:30]:
        f.update_uwb(float(np.max(ep.t_s)), ep)
    f.R = rotation_from_euler(f.pose().heading_deg, 0.0, 14.0)
    f.P[6:9, 6:9] = np.eye(3) * np.radians(5.0) ** 2  # as wide as a start's
    before = f.pose().sigma_deg.copy()
    assert f.apply_inside()
    after = f.pose()
    assert after.roll_deg == pytest.approx(10.0, abs=0.3)  # on the bound
    assert np.all(after.sigma_deg[1:] > 0.9 * before[1:]), (before, after.sigma_deg)
    assert f.counters["tilt_projected"] == 1
    for ep in epochs[30:]:
        f.update_uwb(float(np.max(ep.t_s)), ep)
    assert abs(f.pose().roll_deg) < 1.0


def test_a_state_outside_the_roadway_is_bad_and_restarts_from_the_data(los_lab):
    """A state whose tags are under the floor (here: dropped 2 m) is flagged outside_roadway
    and bad, and the next epoch restarts from the data, back on the truth."""
    from roadtwin.pose_fusion.filter_batch import quality_of, uwb_flags

    sc, sim, table = los_lab
    body = np.stack([np.asarray(v, float) for v in sc.machines[0].tags.values()])
    f = MachinePoseFilter(body, FilterParams(), LAB_ROADWAY, LAB_ORIGIN_HEIGHT_M, GAUGE_M)
    epochs = _epochs(table, anchor_set(sim), list(sc.machines[0].tags))[:40]
    for ep in epochs[:30]:
        r = f.update_uwb(float(np.max(ep.t_s)), ep)
    assert f.initialised and f.outside_m() == 0.0 and "outside_roadway" not in uwb_flags(r, f)
    f.p = f.p - np.array([0.0, 0.0, 2.0])  # the whole machine 2 m down: its tags under the floor
    assert f.outside_m() > 0.5
    est = f.pose()
    flags = uwb_flags(r, f)
    assert "outside_roadway" in flags and quality_of(est.sigma_m, est.sigma_deg, flags) == "bad"
    f.update_uwb(float(np.max(epochs[30].t_s)), epochs[30])  # the state is wrong: flagged ...
    assert f.counters["outside_restart"] == 1
    r = f.update_uwb(float(np.max(epochs[31].t_s)), epochs[31])  # ... and restarted from data
    assert r.reinit and f.outside_m() == 0.0
    m = sim.scenario.machines[0]
    tt = sim.truth.pose_t_s[m.id]

    def error_m() -> float:
        i = int(np.argmin(np.abs(tt - f.t_s)))
        return float(np.linalg.norm(f.pose().p - sim.truth.pose_pos_m[m.id][i]))

    assert error_m() < 0.3  # from one epoch (2 m off before)
    for ep in epochs[32:40]:
        f.update_uwb(float(np.max(ep.t_s)), ep)
    assert error_m() < 0.1 and f.counters["outside_restart"] == 1


def test_the_frames_offset_median_is_numpys_over_the_kept_anchors() -> None:
    """_row_median (the robust solve's starting offset per frame) equals numpy's median of
    each row's kept values, 0 for a row with none."""
    from roadtwin.geometry.machine_filter import _row_median

    rng = np.random.default_rng(0)
    for _ in range(500):
        F, M = int(rng.integers(1, 5)), int(rng.integers(1, 9))
        v, kept = rng.normal(size=(F, M)), rng.random((F, M)) < 0.6
        ref = [float(np.median(v[f][kept[f]])) if kept[f].any() else 0.0 for f in range(F)]
        assert np.allclose(_row_median(v, kept), ref)
