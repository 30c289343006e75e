"""The simulated working data: pure functions of time that agree with the UWB truth."""

from __future__ import annotations

import numpy as np
import pytest

from roadtwin import plc_variables as pv
from roadtwin.plc import security as sec
from roadtwin.sim import machine_dynamics as d
from roadtwin.sim.site import paper_lab

START = 1_765_620_000_000_000_000
SC = paper_lab()
TRAJ = SC.machines[0].trajectory
LAP = SC.default_duration_s


def at(t_s: np.ndarray, **kw: object) -> dict[str, np.ndarray]:
    t_ns = START + np.round(np.asarray(t_s) * 1e9).astype(np.int64)
    return d.working_data(t_ns, START, LAP, TRAJ, **kw)  # type: ignore[arg-type]


def test_track_speeds_are_the_advance_and_turn_of_the_trajectory() -> None:
    t = np.arange(0.5, LAP - 0.5, 0.1)
    out = at(t)
    # truth by an independent, wider difference of the trajectory
    h = 0.2
    (pa, aa), (pb, ab) = TRAJ.evaluate(t - h), TRAJ.evaluate(t + h)
    _, ang = TRAJ.evaluate(t)
    psi = np.radians(ang[:, 0])
    v = ((pb - pa)[:, 0] * np.cos(psi) + (pb - pa)[:, 1] * np.sin(psi)) / (2 * h)
    w = np.radians(ab[:, 0] - aa[:, 0]) / (2 * h)
    left, right = out["track_left_speed_mps"], out["track_right_speed_mps"]
    # away from the keyframes (kinks of the piecewise trajectory the two differences see apart)
    smooth = np.min(np.abs(t[:, None] - TRAJ.times_s[None, :]), axis=1) > h + 0.05
    np.testing.assert_allclose(((left + right) / 2)[smooth], v[smooth], atol=2e-3)
    np.testing.assert_allclose(((right - left) / d.DEFAULT_PARAMS.track_gauge_m)[smooth],
                               w[smooth], atol=2e-3)  # fmt: skip
    assert v.max() > 0.1 and np.abs(w).max() > 0.01  # the machine does move and turn
    # the distance the tracks report is the distance the UWB truth travelled
    travelled = np.sum((left + right) / 2) * 0.1
    p0, _ = TRAJ.evaluate(np.array([t[0]]))
    p1, _ = TRAJ.evaluate(np.array([t[-1] + 0.1]))
    assert travelled == pytest.approx(float(np.linalg.norm(p1 - p0)), rel=0.01)


def test_inclinometer_is_the_body_attitude_with_its_bias_and_noise() -> None:
    t = np.arange(0.0, LAP, 0.01)
    out = at(t)
    _, ang = TRAJ.evaluate(t)
    e_pitch = out["inclinometer_pitch_deg"] - ang[:, 1]
    e_roll = out["inclinometer_roll_deg"] - ang[:, 2]
    p = d.DEFAULT_PARAMS
    assert np.mean(e_pitch) == pytest.approx(p.pitch_bias_deg, abs=0.002)
    assert np.mean(e_roll) == pytest.approx(p.roll_bias_deg, abs=0.002)
    assert np.std(e_pitch) == pytest.approx(p.incl_sigma_deg, rel=0.05)
    assert abs(np.corrcoef(e_pitch, e_roll)[0, 1]) < 0.05  # independent channels
    again = at(t)  # a pure function of the time: the same values again
    np.testing.assert_array_equal(again["inclinometer_pitch_deg"], out["inclinometer_pitch_deg"])
    other_seed = at(t, seed=1)["inclinometer_pitch_deg"]
    assert not np.allclose(other_seed, out["inclinometer_pitch_deg"])


def test_the_machine_cuts_while_it_stands_and_trams_while_it_moves() -> None:
    t = np.arange(0.0, LAP, 0.1)
    out = at(t)
    v = (out["track_left_speed_mps"] + out["track_right_speed_mps"]) / 2
    cutting = out["mode"] == pv.MODE_CUTTING
    assert np.all(cutting == (np.abs(v) <= d.DEFAULT_PARAMS.cut_max_advance_mps))
    assert np.any(out["mode"] == pv.MODE_TRAMMING) and np.any(cutting)
    cur = out["cutter_current_a"]
    assert np.all(cur[cutting] > d.DEFAULT_PARAMS.current_noload_a)  # the cutter current rises
    assert np.all(cur[~cutting] == 0.0)
    assert np.all(out["water_spray_pressure_mpa"][cutting] > 2.0)
    p = out["cutter_power_kw"][cutting] * 1000
    np.testing.assert_allclose(p, np.sqrt(3) * 1140 * cur[cutting] * 0.85)
    stopped = at(t, cutting_enabled=False)
    assert np.all(stopped["cutter_current_a"] == 0) and np.all(stopped["cutter_speed_rpm"] == 0)
    assert not np.any(stopped["mode"] == pv.MODE_CUTTING)
    slow = at(t, speed_setpoint_rpm=30.0)["cutter_speed_rpm"][cutting]
    assert np.all((slow <= 30.0) & (slow > 30.0 * (1 - d.DEFAULT_PARAMS.speed_slip)))
    for v_ in pv.VARIABLES:  # within the advertised EURange
        if v_.name in out:
            assert out[v_.name].min() >= v_.low and out[v_.name].max() <= v_.high, v_.name


def test_boom_sweeps_an_s_pattern() -> None:
    p = d.DEFAULT_PARAMS
    t = np.arange(0.0, p.pass_s * p.rows, 0.05)
    swing, lift = d.boom_angles_deg(t)
    assert swing.min() == pytest.approx(-p.swing_amplitude_deg, abs=0.1)
    assert swing.max() == pytest.approx(p.swing_amplitude_deg, abs=0.1)
    assert sorted(set(np.round(lift, 6)), reverse=True) == pytest.approx(
        np.linspace(p.lift_top_deg, p.lift_bottom_deg, p.rows))
    # one full horizontal pass per row: swing goes end to end within a pass
    first = t < p.pass_s
    assert swing[first][0] == pytest.approx(-p.swing_amplitude_deg)
    assert swing[first][-1] == pytest.approx(p.swing_amplitude_deg, abs=0.3)
    held, _ = d.boom_angles_deg(np.full(5, 3.0))
    assert np.all(held == held[0])


def test_engineering_unit_ids_and_hashed_passwords() -> None:
    assert pv.unece_unit_id("AMP") == 4279632 and pv.unece_unit_id("P1") == 0x5031
    assert len({v.name for v in pv.VARIABLES}) == len(pv.VARIABLES) == 20
    # "!" is in no base64 alphabet: the plain password cannot turn up in the digest by chance
    # (as "pw" did in about 1 % of random salts)
    digest = sec.hash_password("pw!x", n=2**10)
    assert sec.verify_password("pw!x", digest) and not sec.verify_password("pW!x", digest)
    assert "pw!x" not in digest.split("$", 4)[-1]
    with pytest.raises(sec.SecurityError, match="users:2: role"):
        sec.parse_users(f"a operator {digest}\nb admin {digest}\n", "users")
    with pytest.raises(sec.SecurityError, match="scrypt"):
        sec.parse_users("a operator plaintext\n", "users")


def test_aligned_live_laps_put_the_uwb_truth_on_the_plc_lap_time(tmp_path) -> None:
    """sim-anchors (run_live with align_laps, as its main runs) starts its laps on the grid
    epoch + k * lap that plc-sim evaluates the trajectory on: the true pose of every blink is
    the trajectory at plc-sim's lap time (t - epoch) mod lap, for a lap joined late and for
    the next one, ready before its start."""
    import dataclasses
    import itertools
    import threading

    from roadtwin.config import load_site
    from roadtwin.sim.live import run_live, scenario_for_site
    from roadtwin.up import write_local_site

    site = load_site(write_local_site(tmp_path / "site.toml", tmp_path / "var"))
    site = dataclasses.replace(site, ingest=dataclasses.replace(site.ingest,
                                                                clock_epoch_unix_ns=START))  # fmt: skip
    sc = scenario_for_site(site)
    lap_ns = round(sc.default_duration_s * 1e9)
    now_ns = START + 2 * lap_ns + 12_340_000_000  # joined 12.34 s into the third lap
    truths, offsets = [], []
    # a monotonic clock far ahead of every blink's due time: the runner never waits
    run_live(site, stop=threading.Event(), scenario=sc, max_laps=2, align_laps=True,
             on_lap=lambda _sim, off: offsets.append(off), on_truth=truths.append,
             wall_clock_ns=lambda: now_ns,
             clock=itertools.count(0.0, 1e3).__next__)  # fmt: skip
    # ps: laps on the grid; the second is the next one, though the clock still reads the third
    assert offsets == [2 * lap_ns * 1000, 3 * lap_ns * 1000]
    assert truths and min(m.t_ns for m in truths) >= now_ns  # nothing of the past is sent
    assert len({(m.machine, m.t_ns) for m in truths}) == len(truths)  # no time sent twice
    assert sum(m.t_ns >= START + 3 * lap_ns for m in truths) >= 10 * sc.default_duration_s - 1
    assert min(m.t_ns for m in truths) - now_ns <= 100_000_000  # the next blink cycle
    traj = sc.machines[0].trajectory
    lap_t = np.array([((m.t_ns - START) % lap_ns) / 1e9 for m in truths])
    pos, ang = traj.evaluate(lap_t)  # what plc-sim's working_data evaluates
    np.testing.assert_allclose(pos, [[m.x_m, m.y_m, m.z_m] for m in truths], atol=1e-6)
    np.testing.assert_allclose(ang[:, 1], [m.pitch_deg for m in truths], atol=1e-6)
