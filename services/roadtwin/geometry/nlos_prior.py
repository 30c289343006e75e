"""The prior of the per-link NLOS modes (roadtwin.geometry.nlos_modes): plain data, no numerics.

Its own module so that the site file's [locator.nlos] table (roadtwin.config) can hold it
without importing the filter bank and scipy into every service.
"""

from __future__ import annotations

from dataclasses import dataclass

from roadtwin.errors import ConfigError


@dataclass(frozen=True)
class NlosModeModel:
    """Prior of the link modes (metres, seconds).

    mean_clear_s / mean_obstructed_s: T_c, T_o (8 s / 2 s: a link is obstructed 20 % of the
        time, by the boom, people, a shuttle car).
    bias_mean_m / bias_sigma_m: prior of a new episode's bias, N(mu_b, s_b^2) (0.5 / 0.4 m: the
        excess path of a detour is decimetres to a metre).
    extra_sigma_m: extra spread per obstructed reception (0.10 m).
    bias_walk_m2_per_s: random walk of a held bias (1e-4 m^2/s: 1 cm over a 1 s episode), so a
        slowly changing detour is followed.
    p_outlier / outlier_span_m: probability per reception of a gross error (a multipath
        component taken as first path) and the span its size is spread over (0.01, 10 m): such
        a reception is dropped for its epoch, the mode of its link unchanged.
    hypotheses: N, the mode vectors kept per tag (8).
    bias_slots: S, the links a hypothesis can hold obstructed at once (8): the state carries a
        bias for each slot, not for every anchor of the site, so its size is 6 + S whatever the
        site (a 21-anchor roadway: 14, not 27).
    """

    mean_clear_s: float = 8.0
    mean_obstructed_s: float = 2.0
    bias_mean_m: float = 0.5
    bias_sigma_m: float = 0.4
    extra_sigma_m: float = 0.10
    bias_walk_m2_per_s: float = 1.0e-4
    p_outlier: float = 0.01
    outlier_span_m: float = 10.0
    hypotheses: int = 8
    bias_slots: int = 8

    def __post_init__(self) -> None:
        if not (self.mean_clear_s > 0 and self.mean_obstructed_s > 0):
            raise ConfigError("nlos modes: mean sojourn times must be > 0")
        if not (self.bias_sigma_m > 0 and self.extra_sigma_m >= 0 and self.bias_walk_m2_per_s >= 0):
            raise ConfigError("nlos modes: bias_sigma_m > 0, extra_sigma_m and walk >= 0")
        if not (0.0 <= self.p_outlier < 1.0 and self.outlier_span_m > 0):
            raise ConfigError("nlos modes: p_outlier in [0, 1), outlier_span_m > 0")
        if self.hypotheses < 1 or self.bias_slots < 1:
            raise ConfigError("nlos modes: hypotheses and bias_slots must be >= 1")
