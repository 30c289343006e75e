"""Machine trajectories: keyframed centre position and attitude, plus a small deterministic wobble.

A trajectory is truth, not noise: it has no random state, so the same scenario always moves the
same way and the seed of a simulation only drives the radio channel.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roadtwin.errors import ConfigError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Wobble:
    """Attitude vibration: angle_j(t) += sum_i amplitude[i, j] sin(2 pi freq[i, j] t + phase[i, j]).

    Arrays are (n_terms, 3) over (heading, pitch, roll), degrees / hertz / radians.
    """

    amplitude_deg: FloatArray
    frequency_hz: FloatArray
    phase_rad: FloatArray

    def __call__(self, t: FloatArray) -> FloatArray:
        """(..., 3) angle offsets in degrees at times t (...)."""
        arg = 2 * np.pi * self.frequency_hz * np.asarray(t)[..., None, None] + self.phase_rad
        return np.sum(self.amplitude_deg * np.sin(arg), axis=-2)


#: A roadheader's body rocks slowly under cutting and tramming loads: two sinusoids per axis of
#: at most 0.15 deg, periods 3-13 s. Phases are fixed (not random) so the truth is reproducible.
DEFAULT_WOBBLE = Wobble(
    amplitude_deg=np.array([[0.15, 0.10, 0.08], [0.05, 0.04, 0.03]]),
    frequency_hz=np.array([[0.08, 0.11, 0.13], [0.31, 0.27, 0.23]]),
    phase_rad=np.array([[0.3, 1.7, 2.9], [4.1, 0.9, 5.3]]),
)

NO_WOBBLE = Wobble(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)))


def _smoothstep(u: FloatArray) -> FloatArray:
    """s(u) = 3u^2 - 2u^3: zero velocity at both ends of a segment (start and stop gently)."""
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Piecewise interpolation of keyframes (time, centre position, heading/pitch/roll).

    times_s (N,) strictly increasing; positions_m (N, 3); angles_deg (N, 3) as (heading, pitch,
    roll). Before the first / after the last keyframe the machine holds still. ease=True
    interpolates each segment with a smoothstep (stop-and-go), False linearly (constant speed).
    """

    times_s: FloatArray
    positions_m: FloatArray
    angles_deg: FloatArray
    ease: bool = False
    wobble: Wobble = field(default=DEFAULT_WOBBLE)

    def __post_init__(self) -> None:
        t = np.asarray(self.times_s, dtype=float)
        if t.ndim != 1 or t.size < 1 or np.any(np.diff(t) <= 0):
            raise ConfigError("trajectory times must be a strictly increasing 1-D array")
        if np.shape(self.positions_m) != (t.size, 3) or np.shape(self.angles_deg) != (t.size, 3):
            raise ConfigError("trajectory positions and angles must be (N, 3) for N keyframes")

    @property
    def end_s(self) -> float:
        return float(self.times_s[-1])

    def evaluate(self, t: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(position (..., 3), angles_deg (..., 3) = heading, pitch, roll) at times t (...)."""
        t = np.asarray(t, dtype=float)
        kt = np.asarray(self.times_s, dtype=float)
        if kt.size == 1:
            pos = np.broadcast_to(self.positions_m[0], (*t.shape, 3)).copy()
            ang = np.broadcast_to(self.angles_deg[0], (*t.shape, 3)) + self.wobble(t)
            return pos, ang
        tc = np.clip(t, kt[0], kt[-1])
        i = np.clip(np.searchsorted(kt, tc, side="right") - 1, 0, kt.size - 2)  # segment index
        u = (tc - kt[i]) / (kt[i + 1] - kt[i])  # u in [0, 1] along the segment
        s = _smoothstep(u) if self.ease else u
        p0, p1 = self.positions_m[i], self.positions_m[i + 1]
        a0, a1 = self.angles_deg[i], self.angles_deg[i + 1]
        pos = p0 + (p1 - p0) * s[..., None]  # p = p_i + (p_{i+1} - p_i) s(u)
        ang = a0 + (a1 - a0) * s[..., None] + self.wobble(t)
        return pos, ang


def stop_and_go(
    stations_m: ArrayLike,
    station_angles_deg: ArrayLike,
    dwell_s: float,
    speed_mps: float,
    wobble: Wobble = DEFAULT_WOBBLE,
) -> Trajectory:
    """Stand dwell_s at each station, then move to the next at mean speed speed_mps (eased).

    stations_m (S, 3) centre positions; station_angles_deg (S, 3) the attitude held at each.
    """
    st = np.asarray(stations_m, dtype=float)
    ang = np.asarray(station_angles_deg, dtype=float)
    if dwell_s <= 0 or speed_mps <= 0:
        raise ConfigError("dwell_s and speed_mps must be > 0")
    times, pos, angs = [], [], []
    now = 0.0
    for k in range(st.shape[0]):
        if k > 0:
            now += float(np.linalg.norm(st[k] - st[k - 1])) / speed_mps  # travel time
        times += [now, now + dwell_s]
        pos += [st[k], st[k]]
        angs += [ang[k], ang[k]]
        now += dwell_s
    return Trajectory(np.array(times), np.array(pos), np.array(angs), ease=True, wobble=wobble)


def continuous(
    stations_m: ArrayLike,
    station_angles_deg: ArrayLike,
    speed_mps: float,
    wobble: Wobble = DEFAULT_WOBBLE,
) -> Trajectory:
    """Pass through the stations at constant speed, attitude interpolated linearly between them."""
    st = np.asarray(stations_m, dtype=float)
    if speed_mps <= 0:
        raise ConfigError("speed_mps must be > 0")
    seg = np.linalg.norm(np.diff(st, axis=0), axis=1) / speed_mps
    times = np.concatenate([[0.0], np.cumsum(seg)])
    return Trajectory(
        times, st, np.asarray(station_angles_deg, dtype=float), ease=False, wobble=wobble
    )


def speed_profile(
    waypoints_m: ArrayLike,
    knot_t_s: ArrayLike,
    knot_speed_mps: ArrayLike,
    duration_s: float,
    height_follows: bool = True,
    wobble: Wobble = NO_WOBBLE,
    step_s: float = 0.02,
) -> Trajectory:
    """Move along the polyline of waypoints (W, 3) with a speed that changes over time: v(t) is
    linear between the knots (knot_t_s (K,) increasing, knot_speed_mps (K,) >= 0; held after the
    last), the distance travelled s(t) = int_0^t v its trapezoidal integral, and the position the
    point at arc length s on the polyline (the end once reached). Sampled every step_s (linear in
    between); heading along the motion (held while standing), pitch and roll 0. A person walking
    and stopping, a vehicle accelerating and braking, a roadheader cutting and tramming."""
    wp = np.asarray(waypoints_m, dtype=float)
    kt, kv = np.asarray(knot_t_s, dtype=float), np.asarray(knot_speed_mps, dtype=float)
    if wp.ndim != 2 or wp.shape[0] < 2 or np.any(kv < 0) or kt.shape != kv.shape:
        raise ConfigError("speed_profile: >= 2 waypoints (W, 3), knots of equal length, v >= 0")
    t = np.arange(0.0, duration_s + step_s, step_s)
    v = np.interp(t, kt, kv)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    seg = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.minimum(s, arc[-1])
    pos = np.stack([np.interp(s, arc, wp[:, i]) for i in range(3)], axis=1)
    if not height_follows:
        pos[:, 2] = wp[0, 2]
    dx, dy = np.gradient(pos[:, 0]), np.gradient(pos[:, 1])
    moving = np.hypot(dx, dy) > 1e-9
    raw = np.where(moving, np.arctan2(dy, dx), np.nan)
    idx = np.maximum.accumulate(np.where(moving, np.arange(t.size), 0))
    heading = np.degrees(np.unwrap(np.nan_to_num(raw[idx], nan=0.0)))
    angles = np.stack([heading, np.zeros_like(t), np.zeros_like(t)], axis=1)
    return Trajectory(t, pos, angles, ease=False, wobble=wobble)
