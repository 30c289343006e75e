"""UWB channel model: TOA noise, Markov NLOS episodes, gross outliers, lost receptions.

All defaults live in ChannelConfig. Errors are range errors in metres added to the true
tag-anchor distance before it is turned into an arrival time (rx = t_tx + (R + e) / c).

NLOS: every tag-anchor link is an alternating renewal process in continuous time, clear <->
obstructed, with exponential sojourn times of means mean_clear_s and mean_obstructed_s. Sampled at
the blink instants this is exactly the two-state Markov chain with switching probabilities
1 - exp(-dt / mean), for any blink spacing dt (also for irregular, per-tag instants). Each
obstruction episode draws one positive bias (the excess path of the detour), held for the
whole episode, plus an extra Gaussian spread per measurement.

Realistic radios (`ChannelConfig.realistic()`, issue 23) add, each off by default so the
default channel and its random draws are unchanged:

- heavy-tailed TOA noise: Student-t with noise_dof degrees of freedom, scaled to std sigma_toa;
- an antenna pattern: a persistent per-link bias b_m(az, el) >= 0 that depends on the direction
  of the tag from anchor m (two azimuth harmonics and an elevation term, random per anchor);
- residual clock error of the anchors after synchronisation: a constant offset plus an
  Ornstein-Uhlenbeck wander (time constant clock_tau_s), in range-equivalent metres;
- lost receptions in bursts: a Gilbert-Elliott chain per link (good / bad sojourns, a
  reception in the bad state is lost with p_miss_burst).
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
    #: Student-t degrees of freedom of the TOA noise (0 = Gaussian); std stays sigma_toa_m.
    noise_dof: float = 0.0
    #: Antenna pattern: mean amplitude of the direction-dependent link bias (m; 0 = none).
    pattern_bias_m: float = 0.0
    #: Residual anchor clock error (range-equivalent m): constant offset std, wander std and
    #: the wander's time constant (s).
    clock_offset_sigma_m: float = 0.0
    clock_wander_sigma_m: float = 0.0
    clock_tau_s: float = 30.0
    #: Burst losses: mean good / bad sojourn per link (s), loss probability while bad (0 = none).
    burst_mean_good_s: float = 6.0
    burst_mean_bad_s: float = 0.5
    p_miss_burst: float = 0.0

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
        if self.noise_dof != 0 and not self.noise_dof > 2:
            raise ConfigError("channel: noise_dof must be 0 (Gaussian) or > 2")
        for name in ("pattern_bias_m", "clock_offset_sigma_m", "clock_wander_sigma_m"):
            if getattr(self, name) < 0:
                raise ConfigError(f"channel: {name} must be >= 0")
        if not 0.0 <= self.p_miss_burst <= 1.0:
            raise ConfigError("channel: p_miss_burst must be in [0, 1]")
        if not (self.clock_tau_s > 0 and self.burst_mean_good_s > 0 and self.burst_mean_bad_s > 0):
            raise ConfigError("channel: clock_tau_s and burst sojourns must be > 0")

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

    @classmethod
    def realistic(cls) -> ChannelConfig:
        """Real radios (issue 23): the default channel plus Student-t noise (3 dof), an antenna
        pattern of ~15 cm, anchor clock residuals (5 cm offset, 3 cm wander over 30 s) and
        burst losses (0.5 s bad sojourns every ~6 s, 70 % lost while bad). Magnitudes follow
        DW1000 measurements: antenna delay varies by a few ns over azimuth (10-30 cm), wireless
        clock sync leaves ~0.1-0.2 ns, the TOA error has a heavy right tail."""
        return cls(noise_dof=3.0, pattern_bias_m=0.15, clock_offset_sigma_m=0.05,
                   clock_wander_sigma_m=0.03, p_miss_burst=0.7)  # fmt: skip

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
    start, ends = renewal_timelines(rng, n_links, t_end_s, cfg.mean_clear_s,
                                    cfg.mean_obstructed_s)  # fmt: skip
    bias = rng.uniform(cfg.nlos_bias_min_m, cfg.nlos_bias_max_m, ends.shape)
    return start, ends, bias


def renewal_timelines(
    rng: np.random.Generator, n_links: int, t_end_s: float, mean_off_s: float, mean_on_s: float
) -> tuple[BoolArray, FloatArray]:
    """Alternating off/on renewal processes of n_links links over [0, t_end_s], exponential
    sojourns of means mean_off_s / mean_on_s, started in their stationary distribution.
    Returns start_on (L,) and the episode end times (L, N) (episode k on iff start XOR k odd)."""
    p_on = mean_on_s / (mean_off_s + mean_on_s)
    start = rng.random(n_links) < p_on  # stationary distribution of the chain
    means = np.array([mean_off_s, mean_on_s])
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
    return start, np.cumsum(np.concatenate(blocks, axis=1), axis=1)


def episode_at(
    start: BoolArray, ends: FloatArray, t_s: FloatArray, link: IntArray
) -> tuple[BoolArray, IntArray]:
    """(on, episode index) of link (R,) at times t_s (R,) on the timelines (start, ends)."""
    n_links, n_ep = ends.shape
    t_end = float(t_s.max())
    span = t_end + 1.0  # row offset so one sorted 1-D search serves all links at once
    offs = np.arange(n_links)[:, None] * span
    flat_ends = (np.minimum(ends, t_end + 0.5) + offs).ravel()
    ep = np.searchsorted(flat_ends, t_s + link * span, side="right") - link * n_ep
    return start[link] ^ (ep % 2 == 1), ep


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
    if cfg.noise_dof > 0:  # Student-t, e = sigma sqrt((nu - 2) / nu) t_nu: std sigma
        scale = cfg.sigma_toa_m * np.sqrt((cfg.noise_dof - 2.0) / cfg.noise_dof)
        error = s_noise.standard_t(cfg.noise_dof, n) * scale
    else:
        error = s_noise.normal(0.0, 1.0, n) * cfg.sigma_toa_m  # e ~ N(0, sigma_toa^2)

    nlos = np.zeros(n, dtype=bool)
    bias = np.zeros(n)
    if cfg.nlos and n:
        start, ends, ep_bias = nlos_timelines(s_nlos, n_links, float(t_s.max()), cfg)
        nlos, ep = episode_at(start, ends, t_s, link)  # episode parity gives the state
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


def antenna_pattern_bias(
    rng: np.random.Generator, tag_pos_m: FloatArray, anchors_m: FloatArray, amplitude_m: float
) -> FloatArray:
    """Direction-dependent link bias (B, M) >= 0 of tags at tag_pos_m (B, 3) seen by anchors
    (M, 3): b_m = A_m g_m(az, el), A_m ~ U(0.5, 1.5) amplitude_m, with the anchor's pattern
    g_m = (1 + c1 cos(az - phi1) + c2 cos(2 az - phi2)) / 2 * (1 + |sin el|) / 2, c1, c2 ~
    U(0.3, 0.7) and phases uniform: the delay of the antenna varies smoothly with the direction
    of arrival, so a link's bias persists while the tag stays, and changes as it moves."""
    M = anchors_m.shape[0]
    amp = rng.uniform(0.5, 1.5, M) * amplitude_m
    c1, c2 = rng.uniform(0.3, 0.7, M), rng.uniform(0.3, 0.7, M)
    ph1, ph2 = rng.uniform(0.0, 2 * np.pi, M), rng.uniform(0.0, 2 * np.pi, M)
    dvec = tag_pos_m[:, None, :] - anchors_m[None, :, :]
    az = np.arctan2(dvec[..., 1], dvec[..., 0])
    el = np.arctan2(dvec[..., 2], np.hypot(dvec[..., 0], dvec[..., 1]))
    g = 0.5 * (1.0 + c1 * np.cos(az - ph1) + c2 * np.cos(2.0 * az - ph2))
    return amp * np.clip(g, 0.0, None) * 0.5 * (1.0 + np.abs(np.sin(el)))


def clock_residuals(
    rng: np.random.Generator, t_s: FloatArray, n_anchors: int, cfg: ChannelConfig
) -> FloatArray:
    """Residual clock error (B, M) of each anchor at the instants t_s (B,), range-equivalent
    metres: a constant offset N(0, s_o^2) plus an Ornstein-Uhlenbeck wander of std s_w and time
    constant tau, x_{k+1} = a x_k + sqrt(1 - a^2) s_w n_k, a = exp(-dt / tau), on a 0.1 s grid
    (linear in between)."""
    off = rng.normal(0.0, cfg.clock_offset_sigma_m, n_anchors)
    if t_s.size == 0:
        return np.zeros((0, n_anchors))
    grid = np.arange(0.0, float(t_s.max()) + 0.2, 0.1)
    a = np.exp(-0.1 / cfg.clock_tau_s)
    w = np.empty((grid.size, n_anchors))
    w[0] = rng.normal(0.0, cfg.clock_wander_sigma_m, n_anchors)
    steps = rng.normal(0.0, np.sqrt(1.0 - a * a) * cfg.clock_wander_sigma_m, w.shape)
    for i in range(1, grid.size):  # a scalar recursion over the grid, vectorised over anchors
        w[i] = a * w[i - 1] + steps[i]
    wander = np.stack([np.interp(t_s, grid, w[:, m]) for m in range(n_anchors)], axis=1)
    return off[None, :] + wander


def burst_losses(
    rng: np.random.Generator, t_s: FloatArray, link: IntArray, n_links: int, cfg: ChannelConfig
) -> BoolArray:
    """Lost receptions (R,) in bursts: a Gilbert-Elliott chain per link (good/bad sojourns of
    means burst_mean_good_s / burst_mean_bad_s); a reception in the bad state is lost with
    probability p_miss_burst."""
    if cfg.p_miss_burst <= 0 or t_s.size == 0:
        return np.zeros(t_s.shape, dtype=bool)
    start, ends = renewal_timelines(rng, n_links, float(t_s.max()), cfg.burst_mean_good_s,
                                    cfg.burst_mean_bad_s)  # fmt: skip
    bad, _ = episode_at(start, ends, t_s, link)
    return bad & (rng.random(t_s.size) < cfg.p_miss_burst)


def realistic_errors(
    seed: int, t_s: FloatArray, tag: IntArray, tag_pos_m: FloatArray, anchors_m: FloatArray,
    cfg: ChannelConfig,
) -> tuple[FloatArray, FloatArray, BoolArray]:  # fmt: skip
    """The realistic components of blinks at t_s (B,) of tags tag (B,) at tag_pos_m (B, 3):
    (range error (B, M) of the antenna pattern, clock error (B, M) of the receiving anchors,
    lost (B, M) in bursts). Their own random streams (entropy (seed, 23)), so the components
    of the default channel draw the same numbers with or without them."""
    r_pat, r_clk, r_burst = (np.random.default_rng(s)
                             for s in np.random.SeedSequence([seed, 23]).spawn(3))  # fmt: skip
    B, M = tag_pos_m.shape[0], anchors_m.shape[0]
    pattern = np.zeros((B, M))
    if cfg.pattern_bias_m > 0:
        pattern = antenna_pattern_bias(r_pat, tag_pos_m, anchors_m, cfg.pattern_bias_m)
    clock = np.zeros((B, M))
    if cfg.clock_offset_sigma_m > 0 or cfg.clock_wander_sigma_m > 0:
        clock = clock_residuals(r_clk, t_s, M, cfg)
    link = (tag[:, None] * M + np.arange(M)[None, :]).ravel()
    n_links = (int(tag.max()) + 1 if tag.size else 1) * M
    lost = burst_losses(r_burst, np.repeat(t_s, M), link, n_links, cfg).reshape(B, M)
    return pattern, clock, lost
