"""The realistic channel of the simulator (issue 23): heavy tails, antenna pattern, anchor clock
residuals, burst losses, and the moving tags whose speed changes."""

from __future__ import annotations

import tomllib
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest

from roadtwin.cli import main
from roadtwin.config import load_site, parse_site
from roadtwin.errors import ConfigError
from roadtwin.sim import ChannelConfig, simulate
from roadtwin.sim.files import channel_by_name
from roadtwin.sim.site import Anchor, Machine, Scenario, indoor_walk, roadway8, roadway_vehicle
from roadtwin.sim.trajectory import NO_WOBBLE, Trajectory, speed_profile

SEED = 23


def _static(n_anchors: int = 6, duration_s: float = 60.0) -> Scenario:
    rng = np.random.default_rng(0)
    anchors = tuple(Anchor(f"A{i}", tuple(rng.uniform([0, 0, 0], [10, 10, 3]))) for i in range(n_anchors))
    traj = Trajectory(np.array([0.0]), np.array([[5.0, 5.0, 1.0]]), np.zeros((1, 3)),
                      wobble=NO_WOBBLE)  # fmt: skip
    m = Machine("M", {"T": (0.0, 0.0, 0.0)}, traj, 10.0)
    return Scenario("static", anchors, (m,), default_duration_s=duration_s)


def test_default_channel_draws_unchanged_by_the_new_components() -> None:
    """The realistic parts have their own streams: the NLOS episodes of a seed stay the same."""
    sc = roadway8(60.0)
    a = simulate(sc, None, SEED, ChannelConfig())
    b = simulate(sc, None, SEED, ChannelConfig.realistic().with_(noise_dof=0.0))
    assert np.array_equal(a.records.nlos, b.records.nlos)
    assert not np.array_equal(a.records.heard, b.records.heard)  # burst losses on top
    assert np.all(b.records.heard <= a.records.heard)


def test_student_t_noise_has_heavy_tails_and_the_configured_std() -> None:
    los = ChannelConfig.los()
    g = simulate(_static(), None, SEED, los).records.error_m.ravel()
    t = simulate(_static(), None, SEED, los.with_(noise_dof=3.0)).records.error_m.ravel()
    assert abs(np.std(t) / 0.05 - 1.0) < 0.25
    tail_g = np.mean(np.abs(g) > 4 * 0.05)
    tail_t = np.mean(np.abs(t) > 4 * 0.05)
    assert tail_t > 10 * max(tail_g, 1e-4)


def test_antenna_pattern_bias_persists_per_link_and_depends_on_direction() -> None:
    cfg = ChannelConfig.los(0.0).with_(pattern_bias_m=0.15)
    r = simulate(_static(), None, SEED, cfg).records
    e = r.error_m
    assert np.all(e >= 0)
    assert np.allclose(e, e[0])  # a standing tag: every link holds its bias
    assert np.ptp(e[0]) > 0.02  # and the links differ
    walk = simulate(indoor_walk(20.0), None, SEED, cfg).records.error_m
    assert np.std(walk, axis=0).min() > 0.005  # a moving tag: the bias changes with direction


def test_clock_residuals_are_shared_by_every_tag_at_an_instant_and_wander() -> None:
    cfg = ChannelConfig.los(0.0).with_(clock_offset_sigma_m=0.05, clock_wander_sigma_m=0.03)
    r = simulate(roadway8(120.0), None, SEED, cfg).records
    first = r.tag == 0
    second = r.tag == 1
    assert np.allclose(r.error_m[first], r.error_m[second])  # one TDMA slot apart: 0
    drift = r.error_m[first][-1] - r.error_m[first][0]
    assert np.abs(drift).max() > 0.005  # the wander moves over two minutes


def test_losses_come_in_bursts() -> None:
    cfg = ChannelConfig.los().with_(p_miss_burst=0.9)
    lost = ~simulate(_static(), None, SEED, cfg).records.heard
    p = lost.mean()
    after = (lost[1:] & lost[:-1]).sum() / max(lost[:-1].sum(), 1)
    assert 0.02 < p < 0.2
    assert after > 0.6  # a loss is followed by another far more often than by chance


def test_speed_profile_follows_knots_and_stops() -> None:
    tr = speed_profile(((0, 0, 1), (100, 0, 1)), (0, 2, 5, 6, 9), (0, 2, 2, 0, 0), 10.0)
    t = np.arange(0.0, 10.0, 0.1)
    p, ang = tr.evaluate(t)
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.1
    assert abs(v[(t[1:] > 3) & (t[1:] < 5)].mean() - 2.0) < 0.05
    assert v[t[1:] > 6.5].max() < 1e-9
    assert np.allclose(ang[:, 0], 0.0)
    with pytest.raises(ConfigError):
        speed_profile(((0, 0, 0),), (0,), (1,), 1.0)


@pytest.mark.parametrize(("scenario", "vmax"), [(indoor_walk, 1.9), (roadway_vehicle, 4.0),
                                                (roadway8, 0.3)])  # fmt: skip
def test_moving_scenarios_change_speed(scenario, vmax) -> None:  # type: ignore[no-untyped-def]
    sc = scenario()
    m = sc.machines[0]
    t = np.arange(0.0, sc.default_duration_s, 1.0 / m.blink_rate_hz)
    p, _ = m.trajectory.evaluate(t)
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) * m.blink_rate_hz
    assert abs(v.max() - vmax) < 0.1 * vmax
    assert np.mean(v < 0.01) > 0.05  # it stands part of the time


def test_channel_names_and_the_cli_flag(tmp_path: Path) -> None:
    assert channel_by_name("realistic") == ChannelConfig.realistic()
    assert channel_by_name("los") == ChannelConfig.los()
    with pytest.raises(ConfigError):
        channel_by_name("kind")
    out = tmp_path / "sim"
    code = main(["simulate", "--scenario", "indoor-walk", "--channel", "realistic", "--mode",
                 "async", "--duration", "5", "--out", str(out)])  # fmt: skip
    assert code == 0
    assert (out / "tdoa.csv").read_text().count("\n") > 100


def test_site_file_selects_the_simulated_channel() -> None:
    assert load_site(None).site.sim_channel == "nlos"
    data = tomllib.loads((files("roadtwin") / "data" / "site_default.toml").read_text())
    data["site"]["sim_channel"] = "realistic"
    assert parse_site(data).site.sim_channel == "realistic"
    data["site"]["sim_channel"] = "perfect"
    with pytest.raises(ConfigError):
        parse_site(data)
