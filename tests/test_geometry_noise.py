"""TOA noise estimated from the data (roadtwin.geometry.noise) and its use by the locator."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from roadtwin.evaluate import anchor_set, tdoa_table
from roadtwin.geometry.noise import (
    MIN_TRIPLETS,
    sigma_from_fix_jitter,
    sigma_from_residuals,
)
from roadtwin.locator.batch import LocateOptions, locate_table
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.files import build_scenario
from roadtwin.sim.generate import async_pairs, simulate, sync_frames


def moving_fixes(sigma_true: float, sigma0: float, n: int = 2000, seed: int = 0):
    """Fixes of two tags on curved paths, irregular instants, noise with the covariance that
    `sigma0` predicts scaled to `sigma_true`."""
    rng = np.random.default_rng(seed)
    tag = np.repeat([0, 1], n)
    t = np.concatenate([np.cumsum(rng.uniform(0.05, 0.15, n)) for _ in range(2)])
    truth = np.stack([np.sin(0.3 * t), np.cos(0.2 * t), 0.1 * t], axis=1)
    A = rng.normal(size=(2 * n, 3, 3)) * 0.3 + np.eye(3)
    cov0 = sigma0**2 * A @ np.swapaxes(A, 1, 2)  # a different shape per fix
    L = np.linalg.cholesky(cov0) * (sigma_true / sigma0)
    pos = truth + np.einsum("kij,kj->ki", L, rng.normal(size=(2 * n, 3)))
    perm = rng.permutation(2 * n)  # any row order
    return tag[perm], t[perm], pos[perm], cov0[perm]


@pytest.mark.parametrize("sigma_true", [0.02, 0.05, 0.2])
def test_fix_jitter_recovers_the_noise_scale(sigma_true: float) -> None:
    est, n = sigma_from_fix_jitter(*moving_fixes(sigma_true, 0.05), 0.05)
    assert n > 3000
    assert est == pytest.approx(sigma_true, rel=0.08)


def test_fix_jitter_is_not_fooled_by_persistent_biases() -> None:
    tag, t, pos, cov = moving_fixes(0.05, 0.05)
    # an NLOS-like bias of 0.5 m that switches every ~2 s: the prediction error cancels it
    pos = pos + 0.5 * (np.floor(t / 2.0) % 2 == 1)[:, None] * np.array([1.0, 0.0, 0.0])
    est, _ = sigma_from_fix_jitter(tag, t, pos, cov, 0.05)
    assert est == pytest.approx(0.05, rel=0.15)


def test_fix_jitter_needs_enough_triplets() -> None:
    tag, t, pos, cov = moving_fixes(0.05, 0.05, n=MIN_TRIPLETS // 2)
    est, n = sigma_from_fix_jitter(tag, t, pos, cov, 0.05)
    assert np.isnan(est) and n < MIN_TRIPLETS
    pos[::2] = np.nan  # non-finite fixes are skipped, not propagated
    assert np.isnan(sigma_from_fix_jitter(tag, t, pos, cov, 0.05)[0])


def test_residual_scale_ignores_a_biased_minority() -> None:
    rng = np.random.default_rng(1)
    r = rng.normal(0.0, 0.05, 20000) * np.sqrt(4 / 8)  # LS residuals: var s^2 (n - p) / n
    bad = rng.random(r.size) < 0.2
    r[bad] += rng.uniform(0.2, 1.0, bad.sum())
    est, _ = sigma_from_residuals(r, 8.0, 4.0)
    assert est == pytest.approx(0.05, rel=0.1)
    assert np.isnan(sigma_from_residuals(r, 4.0, 4.0)[0])  # no redundancy, no estimate


@pytest.mark.parametrize(
    ("site", "mode"), [("indoor", "sync"), ("indoor", "async"), ("paper_lab", "sync")]
)
@pytest.mark.parametrize("sigma_true", [0.05, 0.15])
def test_locator_estimates_the_noise_it_was_not_told(
    site: str, mode: str, sigma_true: float
) -> None:
    scenario = dataclasses.replace(build_scenario(site), obstacles=())
    sim = simulate(scenario, 20.0, 5, ChannelConfig.los(sigma_true))
    rows = sync_frames(sim.records) if mode == "sync" else async_pairs(sim.records)
    fixes = locate_table(tdoa_table(rows), anchor_set(sim), LocateOptions(filter="none"))
    assert fixes.sigma_estimated
    # measured 0.86-1.0 of the truth (per-link residuals of robust fits run a little low)
    assert fixes.sigma_toa_m == pytest.approx(sigma_true, rel=0.2), fixes.sigma_toa_m
    told = locate_table(tdoa_table(rows), anchor_set(sim),
                        LocateOptions(filter="none", sigma_toa_m=0.05))  # fmt: skip
    assert not told.sigma_estimated and told.sigma_toa_m == 0.05
