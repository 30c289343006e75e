"""The batch locator: exact on noise-free frames, async pairs, partial blinks, NLOS stability."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import LAB_4
from roadtwin.evaluate import anchor_set, tag_truth, tdoa_table
from roadtwin.formats import AnchorSet, TdoaTable
from roadtwin.geometry.tdoa import ranges
from roadtwin.locator.batch import LocateOptions, locate_table
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.files import build_scenario
from roadtwin.sim.generate import async_pairs, simulate, sync_frames

ROOM8 = np.array(
    [[x, y, z] for x in (0.0, 5.0) for y in (0.0, 3.0) for z in (0.2, 2.9)], dtype=float
)


def exact_table(anchors: np.ndarray, tags: np.ndarray) -> TdoaTable:
    """One synchronous blink per tag position, reference anchor 0, exact TDOAs."""
    t, tag, a, b, d = [], [], [], [], []
    for k, p in enumerate(tags):
        r = ranges(p, anchors)
        for i in range(1, anchors.shape[0]):
            t.append(float(k))
            tag.append(f"T{k % 3}")
            a.append(0)
            b.append(i)
            d.append(r[i] - r[0])
    return TdoaTable(np.array(t), np.array(tag), np.array(a), np.array(b), np.array(d))


@pytest.mark.parametrize("anchors", [LAB_4, ROOM8], ids=["4 anchors", "8 anchors"])
@pytest.mark.parametrize("solver", ["chan", "chan-taylor"])
def test_noise_free_exact(anchors: np.ndarray, solver: str) -> None:
    rng = np.random.default_rng(3)
    tags = rng.uniform([0.5, 0.5, 0.5], [4.5, 2.5, 2.5], size=(60, 3))
    aset = AnchorSet("roadway", tuple(f"A{i}" for i in range(len(anchors))), anchors)
    fixes = locate_table(exact_table(anchors, tags), aset, LocateOptions(solver=solver,
                                                                       filter="none"))  # fmt: skip
    assert len(fixes) == len(tags)
    order = np.argsort(fixes.t_s)
    assert np.max(np.abs(fixes.pos_m[order] - tags)) < 1e-6


def _rmse(sim, fixes, after_s: float = 2.0) -> float:
    truth = tag_truth(sim)
    keep = np.flatnonzero(fixes.t_s >= after_s)
    err = np.array([fixes.pos_m[k] - truth[(fixes.tag[k], fixes.t_s[k])] for k in keep])
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def test_async_pairs_in_los_give_fixes() -> None:
    """One ring pair per blink (TDOA2-style): the tight filter and the windows both localise."""
    sc = build_scenario("paper_lab")
    sim = simulate(sc, 30.0, 11, ChannelConfig.los(0.05))
    rows = async_pairs(sim.records)
    table = tdoa_table(rows)
    # one pair per tag and instant
    assert len({(g, t) for g, t in zip(table.tag, table.t_s, strict=True)}) == len(table)
    for filt, bound in (("none", 0.15), ("kf", 0.15), ("mckf", 0.15)):
        fixes = locate_table(table, anchor_set(sim), LocateOptions(filter=filt))
        assert fixes.mode == "async"
        truth = {}
        rec_names = np.asarray(sim.records.tag_ids)[sim.records.tag]
        for n in np.unique(rec_names):
            m = rec_names == n
            truth[n] = (sim.records.t_s[m], sim.truth.tag_pos_m[m])
        err = []
        for g, t, p in zip(fixes.tag, fixes.t_s, fixes.pos_m, strict=True):
            if t < 3.0:
                continue
            tt, tp = truth[g]
            err.append(p - np.array([np.interp(t, tt, tp[:, i]) for i in range(3)]))
        rmse = float(np.sqrt(np.mean(np.sum(np.array(err) ** 2, axis=1))))
        assert rmse < bound, (filt, rmse)


def test_blinks_heard_by_few_anchors_keep_the_track() -> None:
    """40 % of links missing: many blinks have < 4 anchors; the filter still emits them."""
    sc = build_scenario("paper_lab")
    sim = simulate(sc, 30.0, 4, ChannelConfig.los(0.05).with_(p_miss=0.4))
    table = tdoa_table(sync_frames(sim.records))
    snap = locate_table(table, anchor_set(sim), LocateOptions(filter="none"))
    filt = locate_table(table, anchor_set(sim), LocateOptions(filter="mckf"))
    assert filt.counters["partial_frames"] > 0.3 * filt.counters["frames"]
    assert len(filt) > len(snap) + 0.25 * filt.counters["frames"]
    assert np.any(filt.n_anchors < 4)
    assert _rmse(sim, filt) < 0.15


def test_robust_filter_does_not_diverge_in_nlos() -> None:
    """Regression: the single-hypothesis MCKF chain (coupling "tight") locked out under NLOS
    (rejecting every correct fix) and drifted tens of metres. The track restart keeps it
    bounded, near the plain KF."""
    sc = build_scenario("paper_lab")
    sim = simulate(sc, None, 7, ChannelConfig(sigma_toa_m=0.05))
    table = tdoa_table(sync_frames(sim.records))
    kf = locate_table(table, anchor_set(sim), LocateOptions(filter="kf"))
    mc = locate_table(table, anchor_set(sim), LocateOptions(filter="mckf", coupling="tight"))
    assert mc.counters["track_restarts"] > 0
    assert _rmse(sim, mc) < 1.5 * _rmse(sim, kf)
    assert _rmse(sim, mc) < 1.0


def test_open_gate_does_not_let_a_biased_partial_blink_through() -> None:
    """Regression (paper lab NLOS): the TDOA gate of a loosely filtered track reopened after
    1 s without partial blinks, and the next 3-anchor blink, NLOS-biased, moved the MCKF track
    57 cm and 0.5 m/s in one EKF update. Snapshot fixes now hold the gate closed. (The
    single-hypothesis chain, coupling "tight"; the mode bank has no such gate.)"""
    sc = build_scenario("paper_lab")
    sim = simulate(sc, None, 1, ChannelConfig(sigma_toa_m=0.05))
    table = tdoa_table(sync_frames(sim.records))
    opts = LocateOptions(filter="mckf", sigma_toa_m=0.05, coupling="tight")
    mc = locate_table(table, anchor_set(sim), opts)
    assert mc.counters["partial_frames"] > 100
    assert mc.counters["accepted_while_open"] == 0


def test_speed_sigma_sets_the_velocity_prior_of_new_tracks() -> None:
    from roadtwin.errors import InputError
    from roadtwin.locator.tracking import TrackBank

    opts = LocateOptions(filter="mckf", speed_sigma_mps=0.2)
    bank = TrackBank(2, opts.track_options())
    bank.start(np.array([1]), np.array([0.0]), np.zeros((1, 3)), 1e-4 * np.eye(3)[None])
    np.testing.assert_allclose(np.diagonal(bank.tracker.P[1])[3:], 0.04)
    default = TrackBank(1, LocateOptions().track_options())
    default.start(np.array([0]), np.array([0.0]), np.zeros((1, 3)), 1e-4 * np.eye(3)[None])
    np.testing.assert_allclose(np.diagonal(default.tracker.P[0])[3:], 1.0)
    with pytest.raises(InputError, match="--speed-sigma"):
        LocateOptions(speed_sigma_mps=-0.1).validate()


def test_a_snapshot_outside_the_sites_band_is_refused_with_its_reason() -> None:
    """[locator] site_margin_m: a fix beyond the anchors' span across the axis or in height (a
    tag cannot be 3 m inside the rock) is no snapshot: reason outside_site; along the axis, a
    tag beyond the last anchors is still solved."""
    from roadtwin.locator.snapshot import (
        SNAP_OK,
        SNAP_OUTSIDE_SITE,
        site_band,
        solve_snapshots,
    )

    anchors = np.array([[0.0, 0.0, 2.8], [5.0, 0.0, 0.3], [5.0, 3.0, 2.8], [0.0, 3.0, 0.3]])
    tags = np.array([[2.0, 1.5, 1.2], [-0.7, 5.9, 4.4], [7.0, 1.5, 1.2]])  # in, beyond wall, ahead
    r = np.linalg.norm(tags[:, None, :] - anchors[None], axis=-1)
    d = r[:, 1:] - r[:, :1]  # exact TDOAs to the first anchor
    band = site_band(anchors, margin_m=1.0)
    assert band is not None and site_band(anchors, margin_m=0.0) is None
    A = np.broadcast_to(anchors, (3, 4, 3))
    pos, _, ok, why = solve_snapshots(A, d, "chan-taylor", 0.05, max_gdop=1e9, band=band)
    np.testing.assert_allclose(pos[0], tags[0], atol=1e-6)
    assert list(why) == [SNAP_OK, SNAP_OUTSIDE_SITE, SNAP_OK] and list(ok) == [True, False, True]
    _, _, ok_all, _ = solve_snapshots(A, d, "chan-taylor", 0.05, max_gdop=1e9)
    assert ok_all.all()  # without a band every one is solved
