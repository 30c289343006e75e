"""Put the fixes of several tags on one time base (pure numpy).

Tags blink at their own instants, so a pose needs every tag's position at the same time. Each
tag's track is linearly interpolated to the base times; a base time farther than `max_gap_s`
from the bracketing fixes of a tag gets NaN for that tag (no invented positions across gaps).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def interpolate_track(
    t_base: NDArray[np.float64],
    t_s: NDArray[np.float64],
    pos_m: NDArray[np.float64],
    max_gap_s: float,
) -> NDArray[np.float64]:
    """Linear interpolation of one tag's positions (K,3) at t_base (B,), NaN across gaps.

    p(t) = p_k + (t - t_k) / (t_{k+1} - t_k) * (p_{k+1} - p_k),  t_k <= t <= t_{k+1}
    valid when both t - t_k and t_{k+1} - t are <= max_gap_s (an exact hit is always valid).
    """
    out = np.full((t_base.shape[0], 3), np.nan)
    if t_s.shape[0] == 0:
        return out
    order = np.argsort(t_s, kind="stable")
    t_s, pos_m = t_s[order], pos_m[order]
    hi = np.searchsorted(t_s, t_base, side="left")
    exact = (hi < t_s.shape[0]) & (t_s[np.minimum(hi, t_s.shape[0] - 1)] == t_base)
    out[exact] = pos_m[hi[exact]]
    inner = ~exact & (hi > 0) & (hi < t_s.shape[0])
    k1 = hi[inner]
    k0 = k1 - 1
    t0, t1 = t_s[k0], t_s[k1]
    tb = t_base[inner]
    ok = (tb - t0 <= max_gap_s) & (t1 - tb <= max_gap_s) & (t1 > t0)
    w = np.where(ok, (tb - t0) / np.where(t1 > t0, t1 - t0, 1.0), np.nan)
    out[np.flatnonzero(inner)] = pos_m[k0] + w[:, None] * (pos_m[k1] - pos_m[k0])
    return out


def align_tags(
    t_s: NDArray[np.float64],
    tag: NDArray[np.str_],
    pos_m: NDArray[np.float64],
    tags: list[str],
    max_gap_s: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Base times = the times of the tag with the most fixes; returns (t_base (B,), world (B,K,3))."""
    counts = [int(np.count_nonzero(tag == name)) for name in tags]
    base_tag = tags[int(np.argmax(counts))]
    t_base = np.unique(t_s[tag == base_tag])
    world = np.stack(
        [
            interpolate_track(t_base, t_s[tag == name], pos_m[tag == name], max_gap_s)
            for name in tags
        ],
        axis=1,
    )
    return t_base, world
