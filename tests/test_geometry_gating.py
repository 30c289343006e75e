"""TDOA outlier gate: physical plausibility before NIS, counters, reopening, vectorised use."""

from __future__ import annotations

import numpy as np
import pytest

from roadtwin.errors import GeometryError
from roadtwin.geometry.gating import (
    NIS_THRESHOLD_1DOF,
    PHYSICAL_MARGIN_M,
    REOPEN_AFTER_S,
    TdoaOutlierGate,
    physically_plausible,
)

A = np.array([0.0, 0.0, 2.8])
B = np.array([5.0, 0.0, 0.3])
SEP = float(np.linalg.norm(B - A))


def pairs(k: int) -> tuple[np.ndarray, np.ndarray]:
    return np.broadcast_to(A, (k, 3)), np.broadcast_to(B, (k, 3))


def test_physical_plausibility_is_the_triangle_inequality_plus_margin() -> None:
    a, b = pairs(4)
    d = np.array([0.0, SEP, -(SEP + 0.9 * PHYSICAL_MARGIN_M), SEP + 1.1 * PHYSICAL_MARGIN_M])
    np.testing.assert_array_equal(physically_plausible(a, b, d), [True, True, True, False])
    np.testing.assert_array_equal(physically_plausible(a, b, d, margin_m=0.0), [1, 1, 0, 0])


def test_physical_gate_runs_before_statistical_and_counts_by_reason() -> None:
    gate = TdoaOutlierGate(n_tags=2)
    a, b = pairs(5)
    d = np.array([1.0, SEP + 2.0, 1.0, np.nan, 1.0])
    resid = np.array([0.01, 0.01, 1.0, 0.0, 0.02])  # entry 1 would pass the NIS test
    s = np.full(5, 0.01)  # nis = 0.01, 0.01, 100, -, 0.04
    tag = np.array([0, 0, 1, 1, 1])
    ok = gate.check(0.0, tag, a, b, d, resid, s)
    np.testing.assert_array_equal(ok, [True, False, False, False, True])
    np.testing.assert_array_equal(gate.rejected["physical"], [1, 0])
    np.testing.assert_array_equal(gate.rejected["statistical"], [0, 1])
    np.testing.assert_array_equal(gate.rejected["non_finite"], [0, 1])
    np.testing.assert_array_equal(gate.accepted, [1, 1])
    assert gate.totals() == {
        "rejected_non_finite": 1,
        "rejected_physical": 1,
        "rejected_statistical": 1,
        "accepted": 2,
        "accepted_while_open": 0,
    }


def test_nis_threshold_is_chi2_999_quantile() -> None:
    gate = TdoaOutlierGate(n_tags=1)
    a, b = pairs(2)
    s = np.ones(2)
    r = np.sqrt([NIS_THRESHOLD_1DOF * 0.99, NIS_THRESHOLD_1DOF * 1.01])
    np.testing.assert_array_equal(gate.check(0.0, [0, 0], a, b, [0.0, 0.0], r, s), [1, 0])
    rng = np.random.default_rng(0)  # Gaussian innovations: ~0.1 % rejected
    n = 20000
    a, b = pairs(n)
    ok = TdoaOutlierGate(1).check(0.0, np.zeros(n, int), a, b, np.zeros(n),
                                  rng.standard_normal(n), np.ones(n))  # fmt: skip
    assert 0.0002 < 1 - ok.mean() < 0.003


def test_statistical_gate_reopens_after_silence_with_time_passed_in() -> None:
    gate = TdoaOutlierGate(n_tags=1)
    a, b = pairs(1)
    bad = dict(anchor_a=a, anchor_b=b, tdoa_m=[1.0], residual_m=[10.0], innovation_var_m2=[1.0])
    assert not gate.check(now_s=100.0, tag_index=[0], **bad)[0]  # timer starts at first sight
    assert not gate.check(now_s=100.0 + 0.5 * REOPEN_AFTER_S, tag_index=[0], **bad)[0]
    assert gate.statistical_gate_open(100.0 + 1.5 * REOPEN_AFTER_S, [0])[0]
    assert gate.check(now_s=100.0 + 1.5 * REOPEN_AFTER_S, tag_index=[0], **bad)[0]
    assert gate.accepted_while_open[0] == 1
    # accepted -> closed again, the same innovation is rejected a moment later
    assert not gate.check(now_s=100.0 + 1.6 * REOPEN_AFTER_S, tag_index=[0], **bad)[0]
    # the physical gate still applies while open
    far = dict(bad, tdoa_m=[SEP + 5.0])
    assert not gate.check(now_s=200.0, tag_index=[0], **far)[0]
    assert gate.rejected["physical"][0] == 1


def test_hold_closed_keeps_the_gate_shut_without_counting() -> None:
    gate = TdoaOutlierGate(n_tags=2)
    a, b = pairs(2)
    bad = dict(anchor_a=a, anchor_b=b, tdoa_m=[1.0, 1.0], residual_m=[10.0, 10.0],
               innovation_var_m2=[1.0, 1.0])  # fmt: skip
    assert not gate.check(now_s=0.0, tag_index=[0, 1], **bad).any()
    later = 1.5 * REOPEN_AFTER_S
    gate.hold_closed(later - 0.1, [0])  # tag 0 was kept honest by another path just before
    ok = gate.check(now_s=later, tag_index=[0, 1], **bad)
    np.testing.assert_array_equal(ok, [False, True])  # only tag 1's gate had reopened
    assert gate.accepted[0] == 0 and gate.accepted_while_open[1] == 1
    gate.hold_closed(0.0, [1])  # never moves the timer backwards
    assert gate.last_accept_s[1] == later


def test_bad_arguments() -> None:
    with pytest.raises(GeometryError):
        TdoaOutlierGate(0)
    gate = TdoaOutlierGate(2)
    a, b = pairs(1)
    with pytest.raises(GeometryError):
        gate.check(0.0, [2], a, b, [0.0], [0.0], [1.0])
    with pytest.raises(GeometryError):
        gate.check(0.0, [0], a, b, [0.0, 1.0], [0.0], [1.0])
