"""UWB channel model: TOA noise, Markov NLOS episodes, gross outliers, lost receptions.

All defaults live in ChannelConfig. Errors are range errors in metres added to the true
tag-anchor distance before it is turned into an arrival time (rx = t_tx + (R + e) / c).

NLOS: every tag-anchor link is an alternating renewal process in continuous time, clear <->
obstructed, with exponential sojourn times of means mean_clear_s and mean_obstructed_s. Sampled at
the blink instants this is exactly the two-state Markov chain with switching probabilities
1 - exp(-dt / mean), for any blink spacing dt (also for irregular, per-tag instants). Each
obstruction episode draws one positive bias (the excess path of the detour), held for the
whole episode, plus an extra Gaussian spread per measurement.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import ConfigError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

#: Speed of light in vacuum (m/s); UWB in mine air differs by < 0.03 %, a common factor.
SPEED_OF_LIGHT_MPS = 299_792_458.0

#: Number of episode durations drawn per link and per block when building the NLOS timelines;
#: more blocks are drawn until every link covers the simulated time span.
EPISODE_BLOCK = 16


@dataclass(frozen=True)
class ChannelConfig:
    """Channel parameters (metres, seconds, probabilities per measurement).

    sigma_toa_m: Gaussian TOA noise per reception (0.05 m: a DW1000-class receiver in line of
        sight; the paper's lab reaches ~3 cm position error after filtering).
    nlos: switch the Markov obstruction model on/off.
    mean_clear_s / mean_obstructed_s: mean sojourn in the clear / obstructed state (8 s / 2 s:
        a link is obstructed 20 % of the time, e.g. by the cutting boom, people, a shuttle car).
    nlos_bias_min_m / nlos_bias_max_m: per-episode bias ~ Uniform(min, max) (0.2-1.0 m).
    nlos_extra_sigma_m: additional Gaussian spread while obstructed (0.10 m).
    p_outlier: probability per reception of a gross error (0.002).
    outlier_min_m / outlier_max_m: gross error ~ Uniform(min, max), positive (1-8 m: a multipath
        component taken as first path).
    p_miss: probability that an anchor does not hear a blink at all (0.05).
    max_range_m: receptions beyond this distance are not heard (60 m in a roadway).
    """

    sigma_toa_m: float = 0.05
    nlos: bool = True
    mean_clear_s: float = 8.0
    mean_obstructed_s: float = 2.0
    nlos_bias_min_m: float = 0.2
    nlos_bias_max_m: float = 1.0
    nlos_extra_sigma_m: float = 0.10
    p_outlier: float = 0.002
    outlier_min_m: float = 1.0
    outlier_max_m: float = 8.0
    p_miss: float = 0.05
    max_range_m: float = 60.0

    def __post_init__(self) -> None:
        for name in ("sigma_toa_m", "nlos_extra_sigma_m", "nlos_bias_min_m"):
            if getattr(self, name) < 0:
                raise ConfigError(f"channel: {name} must be >= 0")
        if self.nlos_bias_max_m < self.nlos_bias_min_m:
            raise ConfigError("channel: nlos_bias_max_m < nlos_bias_min_m")
        if self.outlier_max_m < self.outlier_min_m or self.outlier_min_m < 0:
            raise ConfigError("channel: outlier range must be 0 <= min <= max")
        for name in ("p_outlier", "p_miss"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"channel: {name} must be in [0, 1]")
        if self.nlos and (self.mean_clear_s <= 0 or self.mean_obstructed_s <= 0):
            raise ConfigError("channel: NLOS mean durations must be > 0")
        if self.max_range_m <= 0:
            raise ConfigError("channel: max_range_m must be > 0")

    @classmethod
    def los(cls, sigma_toa_m: float = 0.05) -> ChannelConfig:
        """Line of sight only: Gaussian TOA noise, no NLOS, no outliers, nothing lost, no range cap."""
        return cls(
            sigma_toa_m=sigma_toa_m, nlos=False, p_outlier=0.0, p_miss=0.0, max_range_m=np.inf
        )

    @classmethod
    def ideal(cls) -> ChannelConfig:
        """No error at all: the TDOAs equal the true range differences (to float resolution)."""
        return cls.los(0.0)

    def with_(self, **changes: float | bool) -> ChannelConfig:
        return replace(self, **changes)


@dataclass(frozen=True, eq=False)
class LinkErrors:
    """Per reception (flat over blink x anchor): error_m = noise + nlos_bias + nlos_spread + outlier."""

    error_m: FloatArray
    nlos: BoolArray
    nlos_bias_m: FloatArray
    outlier: BoolArray
    heard: BoolArray


def nlos_timelines(
    rng: np.random.Generator, n_links: int, t_end_s: float, cfg: ChannelConfig
) -> tuple[BoolArray, FloatArray, FloatArray]:
    """Clear/obstructed episode timelines of n_links links over [0, t_end_s].

    Returns start_obstructed (L,), episode end times (L, N) (cumulative sums of exponential
    sojourns, episode k obstructed iff start_obstructed XOR k odd) and bias per episode (L, N).
    """
    p_obst = cfg.mean_obstructed_s / (cfg.mean_clear_s + cfg.mean_obstructed_s)
    start = rng.random(n_links) < p_obst  # stationary distribution of the chain
    means = np.array([cfg.mean_clear_s, cfg.mean_obstructed_s])
    blocks: list[FloatArray] = []
    total = np.zeros(n_links)
    n = 0
    while True:
        k = np.arange(n, n + EPISODE_BLOCK)
        state = start[:, None] ^ (k % 2 == 1)[None, :]  # True = obstructed during episode k
        d = rng.exponential(1.0, (n_links, EPISODE_BLOCK)) * means[state.astype(int)]
        blocks.append(d)
        n += EPISODE_BLOCK
        total = total + d.sum(axis=1)
        if np.all(total > t_end_s):
            break
    ends = np.cumsum(np.concatenate(blocks, axis=1), axis=1)
    bias = rng.uniform(cfg.nlos_bias_min_m, cfg.nlos_bias_max_m, ends.shape)
    return start, ends, bias


def link_errors(
    rng_seeds: np.random.SeedSequence,
    t_s: FloatArray,
    link: IntArray,
    n_links: int,
    range_m: FloatArray,
    cfg: ChannelConfig,
) -> LinkErrors:
    """Errors of receptions at times t_s (R,) on links link (R,) in [0, n_links), true ranges (R,).

    Independent random streams per component (noise, NLOS, outliers, misses), so switching one
    component on or off leaves the draws of the others unchanged for the same seed.
    """
    s_noise, s_nlos, s_out, s_miss = (np.random.default_rng(s) for s in rng_seeds.spawn(4))
    n = t_s.shape[0]
    error = s_noise.normal(0.0, 1.0, n) * cfg.sigma_toa_m  # e ~ N(0, sigma_toa^2)

    nlos = np.zeros(n, dtype=bool)
    bias = np.zeros(n)
    if cfg.nlos and n:
        t_end = float(t_s.max())
        start, ends, ep_bias = nlos_timelines(s_nlos, n_links, t_end, cfg)
        n_ep = ends.shape[1]
        span = t_end + 1.0  # row offset so one sorted 1-D search serves all links at once
        offs = np.arange(n_links)[:, None] * span
        flat_ends = (np.minimum(ends, t_end + 0.5) + offs).ravel()
        ep = np.searchsorted(flat_ends, t_s + link * span, side="right") - link * n_ep
        nlos = start[link] ^ (ep % 2 == 1)  # episode parity gives the state
        bias = np.where(nlos, ep_bias[link, ep], 0.0)  # b > 0, constant over the episode
        spread = np.zeros(n)
        spread[nlos] = s_nlos.normal(0.0, 1.0, int(nlos.sum())) * cfg.nlos_extra_sigma_m
        error = error + bias + spread  # e += b + N(0, sigma_nlos^2) while obstructed

    outlier = s_out.random(n) < cfg.p_outlier
    error[outlier] += s_out.uniform(cfg.outlier_min_m, cfg.outlier_max_m, int(outlier.sum()))

    heard = (s_miss.random(n) >= cfg.p_miss) & (range_m <= cfg.max_range_m)
    return LinkErrors(error_m=error, nlos=nlos, nlos_bias_m=bias, outlier=outlier, heard=heard)


def segments_cross_box(p: FloatArray, q: FloatArray, lo: FloatArray, hi: FloatArray) -> BoolArray:
    """Does the segment p -> q (..., 3) cross the axis-aligned box [lo, hi]? (slab method)

    Points on the segment are p + u (q - p), u in [0, 1]; per axis the box holds
    u in [(lo - p) / (q - p), (hi - p) / (q - p)] (ordered); the segment crosses the box when
    the intersection of the three intervals with [0, 1] is not empty.
    """
    dvec = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        u1 = (lo - p) / dvec
        u2 = (hi - p) / dvec
    parallel = dvec == 0.0  # then the slab holds every u or none
    inside = (p >= lo) & (p <= hi)
    u_lo = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(u1, u2))
    u_hi = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(u1, u2))
    enter = np.maximum(u_lo.max(axis=-1), 0.0)
    leave = np.minimum(u_hi.min(axis=-1), 1.0)
    return enter <= leave


def obstacle_errors(
    rng: np.random.Generator,
    tag_pos_m: FloatArray,
    anchors_m: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    excess_m: FloatArray,
    spread_m: FloatArray,
    p_block: FloatArray,
) -> tuple[FloatArray, BoolArray, BoolArray]:
    """Excess path (B, M), obstructed mask (B, M) and lost mask (B, M) of receptions of tags at
    tag_pos_m (B, 3) by anchors (M, 3) behind K boxes lo, hi (K, 3) with excess_m, spread_m,
    p_block (K,): e = sum over crossed boxes of excess_k + |N(0, spread_k^2)| (always >= 0)."""
    B, M = tag_pos_m.shape[0], anchors_m.shape[0]
    excess = np.zeros((B, M))
    crossed_any = np.zeros((B, M), dtype=bool)
    lost = np.zeros((B, M), dtype=bool)
    p = tag_pos_m[:, None, :]
    q = anchors_m[None, :, :]
    for k in range(lo.shape[0]):
        c = segments_cross_box(p, q, lo[k], hi[k])
        n = int(c.sum())
        excess[c] += excess_m[k] + np.abs(rng.normal(0.0, 1.0, n)) * spread_m[k]
        lost[c] |= rng.random(n) < p_block[k]
        crossed_any |= c
    return excess, crossed_any, lost
