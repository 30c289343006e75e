"""Outlier rejection for TDOA measurements, a stateful object separate from the filter.

Three tests, in this order, each measurement rejected for the first one it fails:

1. ``non_finite``: the TDOA, its innovation or variance is NaN/inf.
2. ``physical``: by the triangle inequality a range difference cannot exceed the anchor
   separation, | |p-b| - |p-a| | <= |a-b|; we allow a named margin for noise. This needs no
   filter state, so it runs first and also protects a filter that has diverged.
3. ``statistical``: the normalised innovation squared of each TDOA,
   nis = (d - h(x_prior))^2 / s,  s = H P H^T + var   (chi^2 with 1 dof under the model),
   must be below a named threshold.

If a tag has had no accepted measurement for ``reopen_after_s``, its statistical gate is open
(only tests 1-2 apply) until one is accepted: a filter whose covariance became too optimistic,
or which was pulled away by a long NLOS episode, would otherwise reject every good measurement
forever. The time is always passed in (``now_s``); this module never reads a clock.

Inspired by the structure of the Crazyflie TDoA outlier filter (physical gate first, time as an
argument); the statistics and the reopening rule are our own.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roadtwin.errors import GeometryError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int_]

#: Slack added to the anchor separation in the physical gate (metres): a few standard
#: deviations of TDOA noise (sqrt(2) * 5 cm for 5 cm TOA noise) plus antenna-centre uncertainty.
PHYSICAL_MARGIN_M = 0.3
#: Gate on the normalised innovation squared of one TDOA: the 99.9 % quantile of chi^2(1), so a
#: correct measurement is rejected once in a thousand.
NIS_THRESHOLD_1DOF = 10.83
#: After this long without an accepted measurement, a tag's statistical gate opens (seconds).
REOPEN_AFTER_S = 1.0

#: Rejection reasons, in the order the tests run.
REASONS = ("non_finite", "physical", "statistical")


def physically_plausible(
    anchor_a: ArrayLike, anchor_b: ArrayLike, tdoa_m: ArrayLike, margin_m: float = PHYSICAL_MARGIN_M
) -> BoolArray:
    """|d_ab| <= |a - b| + margin (triangle inequality). anchors (K, 3), tdoa (K,) -> (K,)."""
    a = np.asarray(anchor_a, dtype=float)
    b = np.asarray(anchor_b, dtype=float)
    sep = np.linalg.norm(b - a, axis=-1)  # |a - b|
    return np.abs(np.asarray(tdoa_m, dtype=float)) <= sep + margin_m


class TdoaOutlierGate:
    """Per-tag outlier gate for TDOA measurements; counters of rejections by reason.

    n_tags: tags are indexed 0..n_tags-1 (the tracker's tag axis).
    Counters (arrays (n_tags,)): ``rejected[reason]``, ``accepted``, ``accepted_while_open``
    (accepted only because the statistical gate was open: they failed the NIS test). ``last_accept_s`` (n_tags,): time of the last
    accepted measurement (NaN before a tag is first seen; the timer starts at first sight).
    """

    def __init__(
        self,
        n_tags: int,
        margin_m: float = PHYSICAL_MARGIN_M,
        nis_threshold: float = NIS_THRESHOLD_1DOF,
        reopen_after_s: float = REOPEN_AFTER_S,
    ) -> None:
        if n_tags < 1:
            raise GeometryError("n_tags must be >= 1")
        self.n_tags = n_tags
        self.margin_m = margin_m
        self.nis_threshold = nis_threshold
        self.reopen_after_s = reopen_after_s
        self.last_accept_s = np.full(n_tags, np.nan)
        self.rejected: dict[str, IntArray] = {r: np.zeros(n_tags, np.int_) for r in REASONS}
        self.accepted = np.zeros(n_tags, np.int_)
        self.accepted_while_open = np.zeros(n_tags, np.int_)

    def statistical_gate_open(self, now_s: ArrayLike, tag_index: ArrayLike) -> BoolArray:
        """True where the tag's statistical gate is open (no acceptance for reopen_after_s)."""
        tag = np.asarray(tag_index, dtype=np.int_)
        last = self.last_accept_s[tag]
        return np.asarray(now_s, dtype=float) - last > self.reopen_after_s  # NaN -> False

    def hold_closed(self, now_s: ArrayLike, tag_index: ArrayLike) -> None:
        """Restart the reopening timer of these tags without counting an acceptance.

        For a track that another path keeps honest (the locator's snapshot fixes, whose
        lock-out check restarts a track that has drifted): its statistical gate must not open
        in an NLOS episode, where the next measurement it would let through is the biased one.
        """
        tag = np.asarray(tag_index, dtype=np.int_)
        now = np.broadcast_to(np.asarray(now_s, dtype=float), tag.shape)
        np.fmax.at(self.last_accept_s, tag, now)

    def check(
        self,
        now_s: float | ArrayLike,
        tag_index: ArrayLike,
        anchor_a: ArrayLike,
        anchor_b: ArrayLike,
        tdoa_m: ArrayLike,
        residual_m: ArrayLike,
        innovation_var_m2: ArrayLike,
        statistical: bool | ArrayLike = True,
    ) -> BoolArray:
        """Gate K measurements; returns the accepted mask (K,) and updates the counters.

        statistical=False skips the NIS test (for a robust update that weights outliers itself);
        a (K,) mask decides it per measurement.

        now_s: scalar or (K,); tag_index (K,) ints; anchor_a, anchor_b (K, 3); tdoa_m (K,);
        residual_m (K,): d - h(x_prior); innovation_var_m2 (K,): H P H^T + var of each TDOA.
        """
        tag = np.asarray(tag_index, dtype=np.int_)
        d = np.asarray(tdoa_m, dtype=float)
        r = np.asarray(residual_m, dtype=float)
        s = np.asarray(innovation_var_m2, dtype=float)
        K = tag.shape[0]
        if d.shape != (K,) or r.shape != (K,) or s.shape != (K,):
            raise GeometryError("tag_index, tdoa_m, residual_m, innovation_var_m2 must be (K,)")
        if K and (tag.min() < 0 or tag.max() >= self.n_tags):
            raise GeometryError(f"tag index out of range 0..{self.n_tags - 1}")
        now = np.broadcast_to(np.asarray(now_s, dtype=float), (K,))
        first = np.isnan(self.last_accept_s[tag])
        self.last_accept_s[tag[first]] = now[first]  # the reopening timer starts at first sight

        finite = np.isfinite(d) & np.isfinite(r) & np.isfinite(s) & (s > 0)
        plausible = finite & physically_plausible(anchor_a, anchor_b, d, self.margin_m)
        with np.errstate(invalid="ignore", divide="ignore"):
            nis = r**2 / s  # normalised innovation squared, chi^2(1)
        is_open = self.statistical_gate_open(now, tag)
        stat = np.broadcast_to(np.asarray(statistical, dtype=bool), (K,))
        ok = plausible & ((nis <= self.nis_threshold) | is_open | ~stat)

        np.add.at(self.rejected["non_finite"], tag[~finite], 1)
        np.add.at(self.rejected["physical"], tag[finite & ~plausible], 1)
        np.add.at(self.rejected["statistical"], tag[plausible & ~ok], 1)
        np.add.at(self.accepted, tag[ok], 1)
        np.add.at(
            self.accepted_while_open, tag[stat & ok & is_open & (nis > self.nis_threshold)], 1
        )
        np.fmax.at(self.last_accept_s, tag[ok], now[ok])  # latest accepted time per tag
        return ok

    def totals(self) -> dict[str, int]:
        """Counters summed over tags: accepted, accepted_while_open and one per reason."""
        out = {f"rejected_{r}": int(v.sum()) for r, v in self.rejected.items()}
        out["accepted"] = int(self.accepted.sum())
        out["accepted_while_open"] = int(self.accepted_while_open.sum())
        return out
