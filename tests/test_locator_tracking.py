"""Which filter path a synchronous frame takes in the locator's TrackBank (locator/tracking.py).

`TrackBank.epoch` is the chain `roadtwin locate` and the locator service share. What a frame
gets depends on the filter (KF or MCKF), the NLOS mode bank, how many anchors heard it,
whether it came with a snapshot fix, and the track's state (new, started, silent). The table
below names each case and the path it must take, seen through the public result: emitted,
from a TDOA (tight) update or not, (re)started at this epoch. The options are set explicitly
where a case depends on them, so the table does not rest on default constants.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from helpers import ROOM_8
from roadtwin.geometry.tdoa import ranges
from roadtwin.locator.tracking import TrackBank, TrackOptions

TRUTH_M = np.array([2.0, 1.2, 1.1])
#: Where the first fix puts the track: 17 cm off the truth, well inside its covariance.
START_M = TRUTH_M + np.array([0.10, -0.12, 0.06])
START_VAR_M2 = 0.2**2  # large against any floor the bank puts on a new track's variance
FIX_VAR_M2 = 0.05**2
DT_S = 0.1  # one blink at 10 Hz


def options(**kw: Any) -> TrackOptions:
    return dataclasses.replace(TrackOptions(), **kw)


def frame(n_heard: int, t_s: float, fix: np.ndarray | None, pos: np.ndarray = TRUTH_M,
          var_m2: float = FIX_VAR_M2) -> dict[str, Any]:  # fmt: skip
    """epoch() arguments for one tag heard by the first n_heard anchors of ROOM_8, exact TDOAs."""
    anchors = ROOM_8[:n_heard]
    r = ranges(pos, anchors)
    have = fix is not None
    return dict(
        idx=np.array([0]),
        t_s=np.array([t_s]),
        anchors=anchors[None],
        tdoa_m=(r[1:] - r[0])[None],
        valid=np.ones((1, n_heard - 1), dtype=bool),
        pos=(fix if have else np.full(3, np.nan))[None],
        cov=(var_m2 * np.eye(3))[None],
        have_fix=np.array([have]),
        anchor_idx=np.arange(n_heard)[None],
    )


def run(bank: TrackBank, f: dict[str, Any], tight: bool) -> dict[str, Any]:
    pos, cov, emitted, from_tdoa = bank.epoch(
        f["idx"], f["t_s"], f["anchors"], f["tdoa_m"], f["valid"], f["pos"], f["cov"],
        f["have_fix"], tight, f["anchor_idx"],
    )  # fmt: skip
    return {
        "pos": pos[0],
        "cov": cov[0],
        "emitted": bool(emitted[0]),
        "from_tdoa": bool(from_tdoa[0]),
        "restarted": bool(bank.restarted_at(f["idx"], f["t_s"])[0]),
    }


#: (case, options, started before?, anchors heard, with a snapshot fix?, tight,
#:  expected (emitted, from_tdoa, restarted at this epoch))
PATHS = [
    ("new tag starts at its fix (KF)", dict(filter="kf"), False, 4, True, False,
     (True, False, True)),
    ("new tag starts at its fix (MCKF)", dict(filter="mckf"), False, 8, True, True,
     (True, False, True)),
    ("new tag without a fix waits", dict(filter="mckf"), False, 3, False, True,
     (False, False, False)),
    ("KF: fix filtered loosely", dict(filter="kf"), True, 4, True, False,
     (True, False, False)),
    ("KF: 8 anchors, loose all the same", dict(filter="kf"), True, 8, True, False,
     (True, False, False)),
    ("MCKF, 4 anchors: loose, cannot out-vote a bad anchor", dict(filter="mckf"), True, 4,
     True, True, (True, False, False)),
    ("MCKF, 8 anchors: judged robustly, then a TDOA update", dict(filter="mckf"), True, 8,
     True, True, (True, True, False)),
    ("3 anchors, no fix: tightly coupled update", dict(filter="mckf"), True, 3, False, True,
     (True, True, False)),
    ("2 anchors, no fix: tightly coupled update", dict(filter="kf"), True, 2, False, False,
     (True, True, False)),
    ("mode bank: new tag starts at its fix", dict(filter="mckf", nlos_modes=True), False, 4,
     True, True, (True, False, True)),
    ("mode bank: 4-anchor frame", dict(filter="mckf", nlos_modes=True), True, 4, True, True,
     (True, True, False)),
    ("mode bank: 8-anchor frame", dict(filter="mckf", nlos_modes=True), True, 8, True, True,
     (True, True, False)),
    ("mode bank: 3 anchors, no fix", dict(filter="mckf", nlos_modes=True), True, 3, False,
     True, (True, True, False)),
    ("mode bank: 2 anchors, no fix", dict(filter="mckf", nlos_modes=True), True, 2, False,
     True, (True, True, False)),
]  # fmt: skip


@pytest.mark.parametrize(
    ("opts", "started", "n_heard", "with_fix", "tight", "expected"),
    [pytest.param(*row[1:], id=row[0]) for row in PATHS],
)
def test_filter_path_of_a_frame(opts, started, n_heard, with_fix, tight, expected):
    bank = TrackBank(1, options(**opts), n_anchors=len(ROOM_8))
    t = 0.0
    if started:
        first = run(bank, frame(8, t, START_M, var_m2=START_VAR_M2), tight)
        assert first["emitted"] and first["restarted"]
        t += DT_S
    fix = TRUTH_M if with_fix else None
    got = run(bank, frame(n_heard, t, fix), tight)
    assert (got["emitted"], got["from_tdoa"], got["restarted"]) == expected
    if not got["emitted"]:
        return
    err = np.linalg.norm(got["pos"] - TRUTH_M)
    if got["restarted"]:
        np.testing.assert_allclose(got["pos"], fix, atol=1e-9)  # a new track is its fix
    else:
        # exact data pulls a track that started 17 cm off towards the truth (a single TDOA
        # only along its gradient)
        assert err < np.linalg.norm(START_M - TRUTH_M)
    assert np.all(np.linalg.eigvalsh(got["cov"]) > 0)


def test_nlos_modes_without_anchor_ids_runs_the_single_hypothesis_chain():
    # the mode bank needs to know which site anchor each column is; without it, the chain
    bank = TrackBank(1, options(filter="mckf", nlos_modes=True), n_anchors=len(ROOM_8))
    f0, f1 = frame(8, 0.0, START_M, var_m2=START_VAR_M2), frame(4, DT_S, TRUTH_M)
    f0["anchor_idx"] = f1["anchor_idx"] = None
    run(bank, f0, True)
    got = run(bank, f1, True)
    assert (got["emitted"], got["from_tdoa"]) == (True, False)  # 4 anchors: loose, as above


@pytest.mark.parametrize("kf_like", ["kf", "mckf with a huge kernel"])
def test_loose_update_is_the_information_weighted_mean_of_two_fixes(kf_like):
    # Two fixes of one tag at the same instant (no motion, no process noise between them):
    # the Kalman update is the static fusion P = (R0^-1 + R1^-1)^-1, p = P (R0^-1 z0 + R1^-1 z1).
    opts = options(filter="kf") if kf_like == "kf" else options(filter="mckf", mckf_sigma=1e6)
    bank = TrackBank(1, opts)
    rng = np.random.default_rng(3)
    L0, L1 = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    R0 = 0.04 * (L0 @ L0.T + np.eye(3))  # variances >= 0.04 m^2: above any start floor
    R1 = 0.01 * (L1 @ L1.T + np.eye(3))
    z0, z1 = START_M, TRUTH_M
    for z, R in ((z0, R0), (z1, R1)):
        f = frame(4, 0.0, z)
        f["cov"] = R[None]
        got = run(bank, f, tight=False)
    assert got["emitted"] and not got["from_tdoa"]
    i0, i1 = np.linalg.inv(R0), np.linalg.inv(R1)
    P = np.linalg.inv(i0 + i1)
    np.testing.assert_allclose(got["cov"], P, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(got["pos"], P @ (i0 @ z0 + i1 @ z1), rtol=0, atol=1e-6)


def test_mckf_moves_less_than_kf_towards_an_outlying_fix():
    # A fix 8 sigma off: the KF takes its full Kalman step, the correntropy kernel discounts it.
    outlier = TRUTH_M + np.array([0.0, 0.0, 8 * 0.2])
    steps = {}
    for name, opts in (("kf", options(filter="kf")),
                       ("mckf", options(filter="mckf", mckf_sigma=2.0))):  # fmt: skip
        bank = TrackBank(1, opts)
        run(bank, frame(4, 0.0, TRUTH_M, var_m2=START_VAR_M2), tight=False)
        got = run(bank, frame(4, 0.0, outlier, var_m2=START_VAR_M2), tight=False)
        steps[name] = np.linalg.norm(got["pos"] - TRUTH_M)
    np.testing.assert_allclose(steps["kf"], 0.8, rtol=1e-6)  # equal variances: halfway
    assert steps["mckf"] < 0.25 * steps["kf"]


@pytest.mark.parametrize("modes", [False, True], ids=["single chain", "mode bank"])
def test_a_silent_track_restarts_at_its_next_fix(modes):
    bank = TrackBank(1, options(filter="mckf", nlos_modes=modes, max_silence_s=1.0), 8)
    run(bank, frame(8, 0.0, START_M, var_m2=START_VAR_M2), True)
    soon = run(bank, frame(8, 0.5, TRUTH_M), True)
    assert not soon["restarted"]
    late = run(bank, frame(8, 2.0, TRUTH_M), True)  # 1.5 s after the last frame
    assert late["emitted"] and late["restarted"] and not late["from_tdoa"]
    np.testing.assert_allclose(late["pos"], TRUTH_M, atol=1e-9)
    assert bank.counters()["track_restarts_silence"] == 1


@pytest.mark.parametrize("modes", [False, True], ids=["single chain", "mode bank"])
def test_a_frame_older_than_the_track_is_not_emitted(modes):
    bank = TrackBank(1, options(filter="mckf", nlos_modes=modes), 8)
    run(bank, frame(8, 1.0, START_M, var_m2=START_VAR_M2), True)
    run(bank, frame(8, 1.1, TRUTH_M), True)
    back = run(bank, frame(8, 1.05, TRUTH_M), True)
    assert not back["emitted"]


@pytest.mark.parametrize("modes", [False, True], ids=["MCKF chain", "mode bank"])
def test_a_track_recovers_after_its_tag_is_moved(modes):
    # The tag is carried 2.4 m away between two blinks; 8 anchors hear it. The MCKF chain gets
    # there through its robust second start, the mode bank by a restart at the snapshot fix (a
    # jump that no hypothesis explains); either way within 5 s at 10 Hz.
    bank = TrackBank(1, options(filter="mckf", nlos_modes=modes), 8)
    t = 0.0
    for _ in range(30):
        run(bank, frame(8, t, TRUTH_M), True)
        t += DT_S
    moved = TRUTH_M + np.array([-1.8, 1.6, 0.0])
    restarts = 0
    for _ in range(50):
        got = run(bank, frame(8, t, moved, pos=moved), True)
        restarts += got["restarted"]
        t += DT_S
    assert got["emitted"] and np.linalg.norm(got["pos"] - moved) < 0.05
    if modes:
        assert restarts == 1 and bank.counters()["track_restarts_jump"] == 1
