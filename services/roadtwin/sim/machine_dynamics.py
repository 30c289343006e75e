"""A roadheader's working data as pure functions of time (numpy, no I/O, no clock).

The simulator evaluates the same deterministic trajectory as the live UWB simulator
(``roadtwin.sim.live.scenario_for_site``), at the same lap time, so the PLC agrees with what
the UWB side sees:

- track speeds are the machine's advance along its heading and its yaw rate,
  ``v = d p/dt . (cos psi, sin psi, 0)``, ``omega = d psi / dt``,
  ``v_left = v - omega B / 2``, ``v_right = v + omega B / 2`` (B: track gauge);
  the derivative is a central difference ``(p(t + h) - p(t - h)) / 2h``, one-sided at the
  ends of the lap;
- the inclinometer reads the body attitude plus its own bias and white noise,
  ``pitch_m = pitch(t) + b_p + n_p``, ``roll_m = roll(t) + b_r + n_r``, ``n ~ N(0, sigma^2)``;
  the noise is a hash of (seed, channel, t_ns), so a value is a function of its time;
- the machine cuts while it stands or creeps (``|v| <= cut_max_advance_mps``), trams otherwise;
- the boom sweeps an S pattern over the face: horizontally as a triangle wave
  ``swing = A_h tri(t / T_pass)``, one pass per ``T_pass``, stepping down one row per pass,
  ``lift = L_top - (floor(t / T_pass) mod n_rows) (L_top - L_bottom) / (n_rows - 1)``;
- the cutter load rises in the middle of a pass (the pick engages the face most there),
  ``load = l_0 + l_1 sin^2(pi u) + l_2 sin(2 pi f_v t)``, u the phase within the pass; the
  motor current ``I = I_0 + (I_max - I_0) load`` while cutting (0 when the cutter is stopped),
  the power ``P = sqrt(3) U I cos(phi)``, the head speed ``n = n_sp (1 - s load)``.

Times are seconds. ``t_s`` is the wall time since the start of the run (Unix time minus the
start), ``lap_t_s`` the time within the trajectory's lap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roadtwin import plc_variables as pv
from roadtwin.sim.trajectory import Trajectory

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class DynamicsParams:
    """Constants of the simulated machine (an EBZ-160-class boom-type roadheader)."""

    #: Track gauge B, centre to centre of the crawlers (m).
    track_gauge_m: float = 2.0
    #: Step of the central difference of the trajectory (s).
    derivative_step_s: float = 0.05
    #: The machine cuts while its advance is at most this (m/s); above it, it trams.
    cut_max_advance_mps: float = 0.06
    #: Advance below this counts as standing still (m/s).
    still_mps: float = 0.002
    #: Boom S pattern: half-amplitude of the horizontal swing (deg), one pass (s), rows.
    swing_amplitude_deg: float = 30.0
    pass_s: float = 12.0
    lift_top_deg: float = 35.0
    lift_bottom_deg: float = -10.0
    rows: int = 4
    #: Cutter load l_0 + l_1 sin^2(pi u) + l_2 sin(2 pi f t).
    load_base: float = 0.45
    load_pass: float = 0.35
    load_vibration: float = 0.08
    load_vibration_hz: float = 1.3
    #: Motor: no-load and full-load current (A), line voltage (V), power factor, slip.
    current_noload_a: float = 45.0
    current_full_a: float = 125.0
    line_voltage_v: float = 1140.0
    power_factor: float = 0.85
    speed_slip: float = 0.04
    #: Hydraulics (MPa): standby, tramming, cutting base + per unit load; pump ripple.
    pressure_standby_mpa: float = 6.0
    pressure_tram_mpa: float = 16.0
    pressure_cut_mpa: float = 12.0
    pressure_cut_load_mpa: float = 8.0
    pressure_ripple_mpa: float = 0.3
    #: Oil warms from ambient towards ambient + rise with time constant tau (deg C, s).
    oil_ambient_c: float = 24.0
    oil_rise_c: float = 28.0
    oil_tau_s: float = 1800.0
    #: Methane background (% CH4), its slow swing, gas released while cutting per unit load.
    methane_base_pct: float = 0.22
    methane_swing_pct: float = 0.06
    methane_swing_s: float = 420.0
    methane_cut_pct: float = 0.08
    #: Water spray while cutting (MPa).
    spray_mpa: float = 3.0
    spray_ripple_mpa: float = 0.1
    #: Inclinometer bias and white-noise std (deg).
    pitch_bias_deg: float = 0.05
    roll_bias_deg: float = -0.03
    incl_sigma_deg: float = 0.02


DEFAULT_PARAMS = DynamicsParams()

_MASK64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix64(x: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """SplitMix64 finaliser (a bijective 64-bit hash), element-wise with wrapping arithmetic."""
    with np.errstate(over="ignore"):
        z = (x + np.uint64(0x9E3779B97F4A7C15)) & _MASK64
        z = ((z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _MASK64
        z = ((z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _MASK64
        return z ^ (z >> np.uint64(31))


def hashed_normal(seed: int, channel: int, t_ns: ArrayLike) -> FloatArray:
    """Standard normal values, one per time, a pure function of (seed, channel, t_ns).

    Two uniforms u1, u2 in (0, 1) from SplitMix64 of the key; Box-Muller
    ``z = sqrt(-2 ln u1) cos(2 pi u2)``.
    """
    t = np.asarray(t_ns, dtype=np.int64).astype(np.uint64)
    key = np.uint64((seed * 1_000_003 + channel * 7919) & 0xFFFFFFFFFFFFFFFF)
    with np.errstate(over="ignore"):
        h1 = _splitmix64(t ^ key)
        h2 = _splitmix64(h1 ^ np.uint64(0xD1B54A32D192ED03))
    scale = 1.0 / 2.0**53
    u1 = ((h1 >> np.uint64(11)).astype(np.float64) + 0.5) * scale
    u2 = ((h2 >> np.uint64(11)).astype(np.float64) + 0.5) * scale
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


def triangle(x: ArrayLike) -> FloatArray:
    """Triangle wave of period 1 in [-1, 1]: tri(0) = -1, tri(0.5) = 1."""
    frac = np.mod(np.asarray(x, dtype=float), 1.0)
    return 1.0 - 4.0 * np.abs(frac - 0.5)


def boom_angles_deg(t_s: ArrayLike, p: DynamicsParams = DEFAULT_PARAMS) -> tuple[FloatArray, FloatArray]:
    """(swing, lift) of the boom's S pattern at times t_s (see the module docstring)."""
    t = np.asarray(t_s, dtype=float)
    passes = t / p.pass_s
    swing = p.swing_amplitude_deg * triangle(passes / 2.0)  # one pass = half a triangle period
    row = np.mod(np.floor(passes), p.rows)
    step = (p.lift_top_deg - p.lift_bottom_deg) / max(p.rows - 1, 1)
    lift = p.lift_top_deg - row * step
    return swing, lift


def cutter_load(t_s: ArrayLike, p: DynamicsParams = DEFAULT_PARAMS) -> FloatArray:
    """load = l_0 + l_1 sin^2(pi u) + l_2 sin(2 pi f t), u the phase in the pass, in [0, 1]."""
    t = np.asarray(t_s, dtype=float)
    u = np.mod(t / p.pass_s, 1.0)
    load = (p.load_base + p.load_pass * np.sin(np.pi * u) ** 2
            + p.load_vibration * np.sin(2.0 * np.pi * p.load_vibration_hz * t))  # fmt: skip
    return np.clip(load, 0.0, 1.0)


def drive_kinematics(
    trajectory: Trajectory, lap_t_s: ArrayLike, p: DynamicsParams = DEFAULT_PARAMS
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(advance v m/s, yaw rate omega rad/s, angles (..., 3) deg) at lap times lap_t_s.

    v = (p(b) - p(a)) / (b - a) . (cos psi, sin psi, 0), omega = (psi(b) - psi(a)) / (b - a),
    a = max(t - h, 0), b = min(t + h, end): central inside the lap, one-sided at its ends.
    """
    t = np.asarray(lap_t_s, dtype=float)
    end = max(trajectory.end_s, 2 * p.derivative_step_s)
    a = np.clip(t - p.derivative_step_s, 0.0, end)
    b = np.clip(t + p.derivative_step_s, 0.0, end)
    b = np.where(b - a < p.derivative_step_s, a + p.derivative_step_s, b)
    pos_a, ang_a = trajectory.evaluate(a)
    pos_b, ang_b = trajectory.evaluate(b)
    _, ang = trajectory.evaluate(t)
    dt = (b - a)[..., None]
    vel = (pos_b - pos_a) / dt
    psi = np.radians(ang[..., 0])
    advance = vel[..., 0] * np.cos(psi) + vel[..., 1] * np.sin(psi)
    yaw_rate = np.radians(ang_b[..., 0] - ang_a[..., 0]) / dt[..., 0]
    return advance, yaw_rate, ang


def track_speeds_mps(
    advance_mps: ArrayLike, yaw_rate_rad_s: ArrayLike, gauge_m: float
) -> tuple[FloatArray, FloatArray]:
    """(left, right) = v -/+ omega B / 2 (skid steering: turning left speeds up the right)."""
    v = np.asarray(advance_mps, dtype=float)
    w = np.asarray(yaw_rate_rad_s, dtype=float)
    return v - w * gauge_m / 2.0, v + w * gauge_m / 2.0


#: Noise channels of hashed_normal.
CH_PITCH, CH_ROLL = 1, 2


def working_data(
    t_ns: ArrayLike,
    start_ns: int,
    lap_s: float,
    trajectory: Trajectory,
    *,
    seed: int = 0,
    cutting_enabled: ArrayLike = True,
    speed_setpoint_rpm: ArrayLike = 46.0,
    boom_t_s: ArrayLike | None = None,
    p: DynamicsParams = DEFAULT_PARAMS,
) -> dict[str, NDArray[np.generic]]:
    """Every simulated variable (:data:`roadtwin.plc_variables.VARIABLES` except the
    set-points, the commands, emergency_stop and fault_code) at Unix times t_ns (N,).

    cutting_enabled: false while cutting is stopped (stop request, emergency stop, fault);
    boom_t_s: the time the boom pattern is evaluated at (default t_s; the simulator freezes it
    while the cutter is stopped, so the boom holds still).
    """
    tn = np.asarray(t_ns, dtype=np.int64)
    t = (tn - np.int64(start_ns)).astype(np.float64) / 1e9  # s since the start of the run
    lap_t = np.mod(t, lap_s)
    advance, yaw_rate, ang = drive_kinematics(trajectory, lap_t, p)
    left, right = track_speeds_mps(advance, yaw_rate, p.track_gauge_m)
    enabled = np.broadcast_to(np.asarray(cutting_enabled, dtype=bool), t.shape)
    sp = np.broadcast_to(np.asarray(speed_setpoint_rpm, dtype=float), t.shape)
    cut_phase = np.abs(advance) <= p.cut_max_advance_mps
    cutting = enabled & cut_phase
    moving = np.abs(advance) > p.still_mps
    mode = np.where(cutting, pv.MODE_CUTTING, np.where(moving, pv.MODE_TRAMMING, pv.MODE_STANDBY))

    load = cutter_load(t, p)
    current = np.where(cutting, p.current_noload_a + (p.current_full_a - p.current_noload_a) * load,
                       0.0)  # fmt: skip
    power = np.sqrt(3.0) * p.line_voltage_v * current * p.power_factor / 1000.0  # kW
    speed = np.where(cutting, sp * (1.0 - p.speed_slip * load), 0.0)
    bt = t if boom_t_s is None else np.broadcast_to(np.asarray(boom_t_s, dtype=float), t.shape)
    swing, lift = boom_angles_deg(bt, p)

    ripple = np.sin(2.0 * np.pi * 2.1 * t)
    pressure = np.where(
        cutting,
        p.pressure_cut_mpa + p.pressure_cut_load_mpa * load,
        np.where(mode == pv.MODE_TRAMMING, p.pressure_tram_mpa, p.pressure_standby_mpa),
    ) + p.pressure_ripple_mpa * ripple
    oil = (p.oil_ambient_c + p.oil_rise_c * (1.0 - np.exp(-np.maximum(t, 0.0) / p.oil_tau_s))
           + 0.5 * np.sin(2.0 * np.pi * t / 300.0))  # fmt: skip
    methane = (p.methane_base_pct + p.methane_swing_pct * np.sin(2.0 * np.pi * t / p.methane_swing_s)
               + np.where(cutting, p.methane_cut_pct * load, 0.0))  # fmt: skip
    spray = np.where(cutting, p.spray_mpa + p.spray_ripple_mpa * ripple, 0.0)
    pitch = ang[..., 1] + p.pitch_bias_deg + p.incl_sigma_deg * hashed_normal(seed, CH_PITCH, tn)
    roll = ang[..., 2] + p.roll_bias_deg + p.incl_sigma_deg * hashed_normal(seed, CH_ROLL, tn)
    return {
        "cutter_current_a": current,
        "cutter_power_kw": power,
        "cutter_speed_rpm": speed,
        "boom_swing_deg": swing,
        "boom_lift_deg": lift,
        "track_left_speed_mps": left,
        "track_right_speed_mps": right,
        "hydraulic_pressure_mpa": pressure,
        "oil_temperature_c": oil,
        "methane_pct": methane,
        "water_spray_pressure_mpa": spray,
        "inclinometer_pitch_deg": pitch,
        "inclinometer_roll_deg": roll,
        "mode": mode.astype(np.int32),
    }
