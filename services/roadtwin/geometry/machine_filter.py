"""Machine pose filter: one rigid body updated from its tags' TDOAs, the roadway and the PLC.

A roadheader is a slow rigid body. Its pose is estimated directly from the TDOA rows of every
body tag (tightly coupled: each row is a range difference of one tag position
w_k = R b_k + p, so a tag heard by two anchors still helps and the rigid body is exact), with
the roadway and the machine's PLC as further measurements. An error-state (multiplicative)
extended Kalman filter, one machine per instance, time always passed in (no clock, no I/O).

State (nominal, 17 numbers) and its error state dx (14, the covariance P is 14 x 14):

    p   (3)  body origin in the site frame (m)                dp     = p_true - p
    v   (3)  its velocity (m/s)                               dv     = v_true - v
    R   (3x3) world-from-body rotation, R = Rz(h) Ry(-p) Rx(r) (DESIGN.md convention)
                                                              dtheta: R_true = exp([dtheta]x) R
    w   (3)  angular rate in the site frame (rad/s), R' = [w]x R          dw = w_true - w
    b   (2)  the inclinometer's pitch and roll bias (rad)                 db = b_true - b

The slow-machine model (why constant velocity and constant rate are enough): a roadheader
trams at <= 0.1 m/s and turns by a few degrees over seconds; its accelerations are white noise
of small power spectral density (`FilterParams.accel_psd`, `angular_accel_psd`), the bias a
random walk (`bias_psd`). Prediction over dt (Bar-Shalom's white-acceleration model,
`roadtwin.geometry.kalman.cv_transition` / `cv_process_noise` for both the translational and the
rotational pair):

    p <- p + v dt,   R <- exp([w dt]x) R,   v, w, b unchanged                      (P1)
    dp <- dp + dv dt,  dtheta <- dtheta + dw dt   (first order in dt)              (P2)
    P <- F P F^T + Q,  Q = blockdiag(Q_cv(q_a), Q_cv(q_alpha), q_b dt I2)          (P3)

Rates stay bounded: after every update |v| <= max_speed_mps and |w| <= max_rate_rad_s (the
state is clipped, the clip counted and flagged), so the pose moves continuously.

Measurements (each gives a residual y = z - h(x), a Jacobian H = dh/ddx and a covariance):

(M1) UWB, per synchronous frame f of tag k (reference anchor a_0, others a_i), in the TOA
     domain as in `roadtwin.geometry.tight` (so an obstructed anchor, the reference
     included, spoils one row only): rho_0 = 0, rho_i = d_i (paper eq. 1) and
         rho_i = |w_k - a_i| + beta_f + n_i,   n_i ~ N(0, sigma_toa^2) independent,
         w_k = R b_k + p - v tau_f        (tau_f: how long before the epoch the frame was taken)
         dh/ddp = u_i^T,  dh/ddtheta = -u_i^T [R b_k]x,  dh/ddv = -tau_f u_i^T,  dh/dbeta_f = 1
     with u_i = (w_k - a_i) / |w_k - a_i|; beta_f a nuisance with a diffuse prior (augmented
     for the update only). An asynchronous pair is a frame of two anchors. Every TDOA first
     passes the locator's outlier gate (`TdoaOutlierGate`: physical plausibility, chi^2(1) on
     the TDOA innovation, reopening after a silence); the update itself is the maximum
     correntropy Kalman update (`mckf_update`, paper eq. 12-21) of all the epoch's frames at
     once, iterated (an iterated EKF: relinearised at the new estimate, the prior held), so a
     biased anchor is out-voted by the other anchors, the other tags and the prior.
     An epoch whose rows the kernel mostly rejects (share of weights >= 1/2 below
     `contradict_share`) contradicts the filter: it is flagged ``uwb_contradicts`` and NOT
     applied (the state keeps its prediction). After `reinit_after_s` without a consistent
     epoch the filter restarts from the data of the next epoch (flag ``reinit``).
(M2) Floor, with a roadway (`roadtwin.geometry.roadway`): the machine stands on the floor,
         z_p - floor(p_x, p_y) = origin_height + n,  n ~ N(0, floor_sigma^2)
         dh/ddp = [-df/dx, -df/dy, 1],  df/dxy = tan(grade) (cos psi_k, sin psi_k)
     (psi_k, grade: design heading and grade of the axis segment under p). floor_sigma covers
     the floor's unevenness and the track sinkage; pitch and roll of a few degrees change the
     height of the origin by h (1 - cos) < 2 mm at 4 deg, which is ignored.
(M3) Roadway, every tag inside: a tag w_k outside the walls (|e| > W/2) or above the roof or
     below the floor gets a pseudo-measurement of its excess, target 0 (the active set of
     the inequality constraint), e.g. for the left wall e - W/2 = 0 + n, de/dw = n_left^T,
     chained through dw/ddp = I, dw/ddtheta = -[R b_k]x; sigma `inside_sigma_m`. The tilt:
     |pitch - grade| and |roll| beyond `max_tilt_deg` are projected onto the bound (the
     angle's excess, Jacobian of M4, the KF step with R -> 0) and P is kept: the bound says
     where the tilt cannot be, not where it is (estimate projection, Simon 2010, sec. 2.3).
(M4) Inclinometer: pitch_m = pitch(R) + b_p + n_p, roll_m = roll(R) + b_r + n_r. With
     u = R^T e_z (the up direction in the body), pitch = atan2(u_x, hypot(u_y, u_z)),
     roll = atan2(u_y, u_z) (exactly the angles of `euler_from_rotation`), and
         du/ddtheta = R^T [e_z]x,  dpitch/du = (rho^2, -u_x u_y, -u_x u_z) / (|u|^2 rho),
         droll/du = (0, u_z, -u_y) / rho^2,  rho = hypot(u_y, u_z);  dh/ddb = I2.
     Gated by chi^2(1) per angle (`NIS_THRESHOLD_1DOF`). A screened inclinometer (in range,
     fresh, no jump: `geometry.plc_screen`) that the gate refuses `relevel_after` times in a
     row means the STATE's tilt is wrong (a 0.05 deg instrument against a tilt drifted on weak
     UWB geometry): the filter re-levels, as a start would (counter ``relevel``): the tilt and
     rate blocks of P are reset to their start sigmas, their cross-covariances dropped, the
     rate zeroed, and the same reading applied without the gate.
(M5) Odometry of the crawlers (left, right forward speeds, gauge B):
         advance  (v_l + v_r) / 2 = v . f + n,    f = R e_x:  dh/ddv = f^T, dh/ddtheta = (f x v)^T
         no side slip       0     = v . l + n,    l = R e_y:  likewise
         yaw rate (v_r - v_l) / B = w_z + n                    dh/ddw = e_z^T
(M6) Standstill (from the PLC: both tracks below `still_mps`; or detected from the data when
     there is no PLC: the position moved less than `detect_still_m` over the last
     `detect_still_s`): v = 0, w = 0 (zero-velocity update).

The pose reported (`PoseEstimate`) is (p, heading/pitch/roll of R) with 1-sigma from P: x, y, z
from the dp block, the angles through their Jacobian G = d(h, p, r)/d dtheta (numerical, as in
`roadtwin.geometry.pose.pose_covariance`): Cov(h, p, r) = G P_theta G^T.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roadtwin.errors import GeometryError
from roadtwin.geometry.gating import NIS_THRESHOLD_1DOF, TdoaOutlierGate
from roadtwin.geometry.kalman import cv_process_noise, cv_transition, kf_update
from roadtwin.geometry.mckf import DEFAULT_SIGMA, mckf_update
from roadtwin.geometry.pose import euler_from_rotation, rigid_fit, rotation_from_euler
from roadtwin.geometry.roadway import Roadway, Station, station

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int_]

#: Error-state layout: dp, dv, dtheta, dw, db.
IP, IV, IT, IW, IB = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 14)
N_ERR = 14

#: Variance of M3's tilt-bound rows (rad^2): ~0 (a projection, 0.006 deg), finite for the solve.
TILT_PROJECTION_VAR_RAD2 = 1e-8

#: Inputs a pose can name (`PoseEstimate.inputs`).
INPUT_UWB = "uwb"
INPUT_FLOOR = "floor"
INPUT_ROADWAY = "roadway"
INPUT_INCLINOMETER = "inclinometer"
INPUT_ODOMETRY = "odometry"
INPUT_STANDSTILL_PLC = "standstill_plc"
INPUT_STANDSTILL_DETECTED = "standstill_detected"
INPUTS = (INPUT_UWB, INPUT_FLOOR, INPUT_ROADWAY, INPUT_INCLINOMETER, INPUT_ODOMETRY,
          INPUT_STANDSTILL_PLC, INPUT_STANDSTILL_DETECTED)  # fmt: skip


@dataclass(frozen=True)
class FilterParams:
    """Tuning of the machine filter; one place for every default (units in the names)."""

    #: TOA noise of one reception (m): the locator's sigma (DW1000 class, line of sight).
    sigma_toa_m: float = 0.05
    #: White-acceleration PSD (m^2/s^3): a roadheader reaches 0.1 m/s within ~2 s (the paper
    #: lab's stop-and-go): sqrt(q * 1 s) = 0.1 m/s per second.
    accel_psd: float = 1e-2
    #: Angular-acceleration PSD (rad^2/s^3): a turn of a few degrees over several seconds
    #: (sqrt(q * 1 s) = 10 mrad/s = 0.6 deg/s of rate change per second: the paper lab's
    #: station changes, 6 deg in 5 s). 1e-5 gives smoother angles but a sigma that no longer
    #: covers the lag in such a turn (Monte Carlo: heading error / sigma RMS 2.4 against 1.1).
    angular_accel_psd: float = 1e-4
    #: Inclinometer bias random walk (rad^2/s): ~0.01 deg drift per minute.
    bias_psd: float = 1e-12
    #: Initial 1-sigma of the inclinometer bias (rad): 0.1 deg, an instrument zeroed at its
    #: installation (the simulated one: 0.05 / -0.03 deg). Under NLOS the UWB tilt can be
    #: biased by more for minutes (the paper lab: roll +0.8 deg over 75 s with a 0.5 deg
    #: prior): a wider prior lets the bias absorb the UWB's error.
    bias_sigma0_rad: float = np.radians(0.1)
    #: Inclinometer white noise (rad): 0.02 deg is the simulated instrument; 0.05 deg allows
    #: for vibration while cutting.
    inclinometer_sigma_rad: float = np.radians(0.05)
    #: Odometry noise: advance and side slip (m/s), yaw rate (rad/s): crawlers slip. A skid-
    #: steered crawler's yaw rate from its tracks' speed difference is the weakest of these
    #: (the tracks slip sideways in a turn): 0.5 deg/s. At 0.2 deg/s the lab's heading sigma
    #: covered the error at 2 sigma in 75 % of the epochs (heading RMSE 0.26 deg); at 0.5,
    #: in 90 % (0.25 deg; tests/bench/bench_pose_filter.py --only lab).
    odometry_speed_sigma_mps: float = 0.01
    odometry_yaw_sigma_rad_s: float = np.radians(0.5)
    #: Floor unevenness and sinkage under the machine (m).
    floor_sigma_m: float = 0.03
    #: Inside-the-roadway pseudo-measurement (m).
    inside_sigma_m: float = 0.02
    #: With a roadway: the machine's pitch relative to the floor's grade and its roll stay
    #: within this (deg; M3's active set). A crawler on a floor tilts by a few degrees.
    max_tilt_deg: float = 10.0
    #: Standstill: both tracks below this (m/s) (the PLC simulator's still threshold x 5).
    still_mps: float = 0.01
    #: Zero-velocity update noise (m/s, rad/s).
    zupt_sigma_mps: float = 0.002
    zupt_sigma_rad_s: float = np.radians(0.02)
    #: Zero-velocity update of a standstill detected from the data (m/s, rad/s): weak.
    detected_zupt_sigma_mps: float = 0.01
    detected_zupt_sigma_rad_s: float = np.radians(0.2)
    #: Standstill detected from the data: the position moved less than detect_still_m over
    #: the last detect_still_s (1.5 cm/s; a standing machine's position jitters by ~1 cm).
    detect_still_m: float = 0.03
    detect_still_s: float = 2.0
    detect_still_share: float = 0.9
    #: Bounds of the rates (a roadheader trams at <= 0.15 m/s and turns at a few deg/s).
    max_speed_mps: float = 0.5
    max_rate_rad_s: float = np.radians(10.0)
    #: MCKF kernel bandwidth (whitened units) and iterated-EKF iterations per UWB epoch.
    kernel_sigma: float = DEFAULT_SIGMA
    iterations: int = 2
    #: Share of an epoch's rows the kernel keeps (weight >= 1/2) below which the epoch
    #: contradicts the filter and is not applied.
    contradict_share: float = 0.5
    #: Restart from the data after this long without a consistent UWB epoch (s).
    reinit_after_s: float = 2.0
    #: Restart from the data at the next epoch when a body tag is this far outside the roadway
    #: (m): the machine cannot leave it, so the state is wrong (a prediction that ran on
    #: through contradicting epochs took the lab machine 2 m under the floor in 3 s).
    outside_restart_m: float = 0.3
    #: Re-level (M4) after this many inclinometer readings in a row refused by the gate.
    relevel_after: int = 3
    #: Initial 1-sigma of a (re)started state: position (m), velocity (m/s), attitude (rad),
    #: rate (rad/s). The start's own fit decides the first epoch; these only keep P finite.
    init_pos_sigma_m: float = 0.5
    init_vel_sigma_mps: float = 0.05
    init_att_sigma_rad: float = np.radians(5.0)
    init_rate_sigma_rad_s: float = np.radians(0.5)
    #: A (re)start assumes the machine stands nearly level: pitch, roll ~ N(0, this^2) (rad).
    start_tilt_sigma_rad: float = np.radians(5.0)
    #: Heading seeds of a start on a roadway, relative to the axis (deg).
    seed_headings_deg: tuple[float, ...] = (0.0, 180.0)
    #: Gauss-Newton iterations of a (re)start.
    init_iterations: int = 8
    #: Spacing of the roadway seeds of a start (m of chainage), within seed_window_m of the
    #: median chainage of the anchors that heard the epoch.
    seed_spacing_m: float = 2.0
    seed_window_m: float = 6.0
    #: A start stops trying seeds once one keeps this share of the rows; a failed start is
    #: retried after start_retry_s (a start costs up to a few hundred updates).
    start_accept_share: float = 0.9
    start_retry_s: float = 0.5


DEFAULT_PARAMS = FilterParams()

#: Linearisations of the inclinometer update when the filter re-levels (M4).
RELEVEL_ITERATIONS = 3

#: Prior variance of each frame's nuisance offset beta (m^2), diffuse (tight.py's value).
BETA_PRIOR_VAR_M2 = 1.0e4
#: eq. 20's relative threshold of the robust solve (the error state's step: centimetres, so
#: 1e-4 stops within microns) and of its Huber stage (`mckf_update(huber_eps=)`), only the
#: Gaussian stage's start.
SOLVE_EPS = 1e-4
HUBER_START_EPS = 1e-3
#: The robust solve relinearises (iterated EKF, up to FilterParams.iterations) only after a
#: step that moved a body tag by this much or more (m).
RELINEARISE_STEP_M = 0.01
#: Point sets whose stationing a filter remembers (the origin and the tags of a state or two).
STATION_MEMO = 8
#: Frames heard by this many anchors are updated in the TOA domain (tight.py's rule).
TOA_DOMAIN_MIN_ANCHORS = 2
#: A kernel weight at or above this counts the row as kept (the tracker's lock-in watch).
KEPT_WEIGHT = 0.5


class UwbFrames(NamedTuple):
    """One epoch's TDOA frames, padded: tag (F,) body-tag index; t_s (F,) frame time;
    anchors (F, M, 3) reference first; d (F, M-1) d_i = |w - a_i| - |w - a_0|; valid (F, M-1)."""

    tag: IntArray
    t_s: FloatArray
    anchors: FloatArray
    d: FloatArray
    valid: BoolArray


class UwbResult(NamedTuple):
    """What an epoch did: rows (TDOAs) offered, passed by the gate, kept by the kernel;
    applied: the state was updated; contradicts: the epoch was not applied (flag);
    reinit: the state was (re)started from this epoch; rms_m: RMS TOA residual of the kept
    rows at the new state (NaN when none)."""

    rows: int
    gated: int
    kept: int
    applied: bool
    contradicts: bool
    reinit: bool
    rms_m: float


@dataclass
class PoseEstimate:
    """The filter's pose at t_s: p (3), heading/pitch/roll (deg), sigma_m (3), sigma_deg (3),
    bias_deg (2) the inclinometer bias estimate, speed_mps, inputs (names, INPUTS order)."""

    t_s: float
    p: FloatArray
    heading_deg: float
    pitch_deg: float
    roll_deg: float
    sigma_m: FloatArray
    sigma_deg: FloatArray
    bias_deg: FloatArray
    speed_mps: float
    inputs: list[str] = field(default_factory=list)


def _row_median(values: FloatArray, mask: BoolArray) -> FloatArray:
    """The median of each row's ``values`` where ``mask`` (0 for a row with none): the
    middle of the sorted kept values (mean of the two middle ones for an even count)."""
    v = np.sort(np.where(mask, values, np.inf), axis=1)  # the kept values first
    n = mask.sum(axis=1)
    rows = np.arange(v.shape[0])
    mid = 0.5 * (v[rows, np.maximum((n - 1) // 2, 0)] + v[rows, n // 2])
    return np.where(n > 0, mid, 0.0)


def skew(v: FloatArray) -> FloatArray:
    """[v]x (3, 3): [v]x u = v x u."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def exp_so3(v: FloatArray) -> FloatArray:
    """exp([v]x) by Rodrigues: I + sin t / t K + (1 - cos t) / t^2 K^2, t = |v|."""
    t = float(np.linalg.norm(v))
    K = skew(v)
    if t < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(t) / t * K + (1.0 - np.cos(t)) / t**2 * (K @ K)


def log_so3(R: FloatArray) -> FloatArray:
    """The rotation vector v with exp([v]x) = R (|v| < pi)."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    t = float(np.arccos(c))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if t < 1e-9:
        return 0.5 * w
    if np.pi - t < 1e-6:  # near pi: from the symmetric part
        B = (R + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / np.sqrt(max(B[k, k], 1e-300))
        return t * axis
    return t / (2.0 * np.sin(t)) * w


def tilt_jacobian(R: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(pitch, roll) (rad) of R and their Jacobian (2, 3) wrt the world-frame small rotation
    dtheta (module docstring, M4)."""
    u = R.T @ np.array([0.0, 0.0, 1.0])  # up in the body
    rho2 = u[1] ** 2 + u[2] ** 2
    rho = np.sqrt(max(rho2, 1e-300))
    n2 = u @ u
    pitch = np.arctan2(u[0], rho)
    roll = np.arctan2(u[1], u[2])
    dp_du = np.array([rho2, -u[0] * u[1], -u[0] * u[2]]) / (n2 * rho)
    dr_du = np.array([0.0, u[2], -u[1]]) / max(rho2, 1e-300)
    du = R.T @ skew(np.array([0.0, 0.0, 1.0]))  # du/ddtheta = R^T [e_z]x
    return np.array([pitch, roll]), np.stack([dp_du @ du, dr_du @ du])


def euler_sigma_deg(R: FloatArray, P_theta: FloatArray) -> FloatArray:
    """1-sigma of (heading, pitch, roll) in degrees: G P_theta G^T, G numerical (central
    differences of `euler_from_rotation` under small world-frame rotations, wrapped)."""
    step = 1e-6
    G = np.empty((3, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = step
        hp = np.array(euler_from_rotation(exp_so3(e) @ R))
        hm = np.array(euler_from_rotation(exp_so3(-e) @ R))
        G[:, i] = ((hp - hm + 180.0) % 360.0 - 180.0) / (2 * step)
    C = G @ P_theta @ G.T
    return np.sqrt(np.clip(np.diag(C), 0.0, None))


class MachinePoseFilter:
    """The filter of one machine (module docstring). body (K, 3) tag positions in the body
    frame; roadway / origin_height_m enable M2-M3 (the floor needs both); track_gauge_m enables
    the yaw rate of M5. Call in time order: `update_uwb`, `update_inclinometer`,
    `update_odometry`, `update_standstill`, `pose` (each predicts to its t_s first; a t_s
    earlier than the state's is refused with GeometryError).

    Attributes: initialised, t_s, p, v, R, w, b, P (14, 14); counters (dict name -> int);
    gate (the TDOA outlier gate, per body tag); used (inputs used since the last `pose`)."""

    def __init__(
        self,
        body_m: ArrayLike,
        params: FilterParams = DEFAULT_PARAMS,
        roadway: Roadway | None = None,
        origin_height_m: float | None = None,
        track_gauge_m: float | None = None,
    ) -> None:
        b = np.asarray(body_m, dtype=float)
        if b.ndim != 2 or b.shape[1] != 3 or b.shape[0] < 3:
            raise GeometryError(f"body must be (K >= 3, 3), got {b.shape}")
        self.body = b
        #: The body tags' largest lever arm (m): how far an attitude step moves a tag.
        self._lever_m = float(np.max(np.linalg.norm(b, axis=1)))
        self.params = params
        self.roadway = roadway
        self._stations: dict[bytes, Station] = {}
        self.origin_height_m = origin_height_m
        self.track_gauge_m = track_gauge_m
        self.gate = TdoaOutlierGate(b.shape[0])
        self.initialised = False
        self.t_s = float("nan")
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.R = np.eye(3)
        self.w = np.zeros(3)
        self.b = np.zeros(2)
        self.P = np.eye(N_ERR)
        self.last_consistent_s = float("nan")
        self.track: list[tuple[float, FloatArray]] = []
        self.last_share = 1.0
        self.next_start_s = float("nan")
        self.used: set[str] = set()
        self.counters: dict[str, int] = {k: 0 for k in (
            "uwb_epochs", "uwb_applied", "uwb_contradicts", "reinit", "outside_restart",
            "rate_clipped",
            "inclinometer_used", "inclinometer_rejected", "odometry_used", "odometry_rejected",
            "standstill_plc", "standstill_detected", "floor_used", "inside_used", "tilt_projected",
            "relevel")}  # fmt: skip
        #: inclinometer readings refused by the gate in a row (M4's re-levelling)
        self.incl_refused_in_row = 0

    # ------------------------------------------------------------------------------------
    # prediction (P1-P3)
    # ------------------------------------------------------------------------------------

    def predict(self, t_s: float) -> None:
        """Propagate to t_s (P1-P3); before the start it only sets the time."""
        if not self.initialised:
            self.t_s = float(t_s) if not np.isfinite(self.t_s) else max(self.t_s, float(t_s))
            return
        dt = float(t_s) - self.t_s
        if dt < -1e-9:
            raise GeometryError(f"time going backwards: {t_s} < {self.t_s}")
        if dt <= 0:
            return
        pr = self.params
        self.p = self.p + self.v * dt  # p <- p + v dt
        self.R = exp_so3(self.w * dt) @ self.R  # R <- exp([w dt]x) R
        F = np.eye(N_ERR)
        Fcv = cv_transition(dt)  # [[I, dt I], [0, I]]
        F[0:6, 0:6] = Fcv  # (dp, dv)
        F[6:12, 6:12] = Fcv  # (dtheta, dw)
        Q = np.zeros((N_ERR, N_ERR))
        Q[0:6, 0:6] = cv_process_noise(dt, pr.accel_psd)
        Q[6:12, 6:12] = cv_process_noise(dt, pr.angular_accel_psd)
        Q[IB, IB] = pr.bias_psd * dt * np.eye(2)
        self.P = F @ self.P @ F.T + Q  # P <- F P F^T + Q
        self.t_s = float(t_s)

    # ------------------------------------------------------------------------------------
    # helpers
    # ------------------------------------------------------------------------------------

    def _inject(self, dx: FloatArray) -> None:
        """Add an error-state correction to the nominal state (R <- exp([dtheta]x) R)."""
        self.p = self.p + dx[IP]
        self.v = self.v + dx[IV]
        self.R = exp_so3(dx[IT]) @ self.R
        self.w = self.w + dx[IW]
        self.b = self.b + dx[IB]

    def _bound_rates(self) -> None:
        """|v| <= max_speed, |w| <= max_rate (clip, count)."""
        pr = self.params
        sp = float(np.linalg.norm(self.v))
        rt = float(np.linalg.norm(self.w))
        if sp > pr.max_speed_mps:
            self.v *= pr.max_speed_mps / sp
            self.counters["rate_clipped"] += 1
        if rt > pr.max_rate_rad_s:
            self.w *= pr.max_rate_rad_s / rt
            self.counters["rate_clipped"] += 1

    def _station(self, points: FloatArray) -> Station:
        """`roadway.station` of ``points``, memoised on their exact values: an epoch asks it
        for the same state's origin and tags several times (floor, inside, tilt, flags)."""
        assert self.roadway is not None
        key = np.asarray(points, dtype=float).tobytes()
        st = self._stations.get(key)
        if st is None:
            if len(self._stations) >= STATION_MEMO:
                self._stations.clear()
            st = self._stations[key] = station(self.roadway, points)
        return st

    def _kf(self, y: FloatArray, H: FloatArray, Rm: FloatArray) -> FloatArray:
        """Plain Kalman update of the error state (prior 0): returns the per-row NIS-free
        correction and updates P (Joseph form)."""
        res = kf_update(np.zeros((1, N_ERR)), self.P[None], y[None], H[None], Rm[None])
        self.P = res.P[0]
        return res.x[0]

    def _tag_world(self, k: IntArray, tau: FloatArray) -> tuple[FloatArray, FloatArray]:
        """w_k = R b_k + p - v tau (F, 3) and the lever arms R b_k (F, 3)."""
        rb = self.body[k] @ self.R.T
        return rb + self.p - tau[:, None] * self.v, rb

    # ------------------------------------------------------------------------------------
    # roadway (M2, M3)
    # ------------------------------------------------------------------------------------

    def _floor_rows(self) -> tuple[FloatArray, FloatArray, FloatArray] | None:
        if self.roadway is None or self.origin_height_m is None:
            return None
        st = self._station(self.p)
        g = np.tan(st.design_grade_rad[0])
        psi = st.design_heading_rad[0]
        H = np.zeros((1, N_ERR))
        H[0, IP] = [-g * np.cos(psi), -g * np.sin(psi), 1.0]  # d(z - f(x, y))/ddp
        y = np.array([self.origin_height_m - st.vertical_m[0]])  # z = h0: y = h0 - (z - f)
        return y, H, np.array([[self.params.floor_sigma_m**2]])

    def apply_floor(self) -> bool:
        """M2 once (used by the UWB epoch; public for tests)."""
        rows = self._floor_rows()
        if rows is None or not self.initialised:
            return False
        self._inject(self._kf(*rows))
        self.counters["floor_used"] += 1
        self.used.add(INPUT_FLOOR)
        return True

    def _tag_excess(self) -> tuple[FloatArray, FloatArray, Station] | None:
        """How far each body tag is outside the roadway's cross-section (m; (K, 4): beyond the
        left wall, the right wall, the roof, under the floor; <= 0 inside), its lever arm
        R b (K, 3) and its station; None without a roadway."""
        rw = self.roadway
        if rw is None:
            return None
        w, rb = self._tag_world(np.arange(self.body.shape[0]), np.zeros(self.body.shape[0]))
        st = self._station(w)
        e, vz = st.transverse_m, st.vertical_m
        excess = np.stack([e - rw.width_m / 2, -rw.width_m / 2 - e, vz - rw.height_m, -vz], 1)
        return excess, rb, st

    def tilt_margin_deg(self) -> float:
        """How far the state's tilt is inside max_tilt_deg (deg): the least of
        max_tilt - |pitch - grade| and max_tilt - |roll| (M3); inf without a roadway."""
        rw = self.roadway
        if rw is None:
            return float("inf")
        ang, _ = tilt_jacobian(self.R)
        grade = float(self._station(self.p).design_grade_rad[0])
        tilt = np.degrees(np.abs(ang - np.array([grade, 0.0])))
        return float(self.params.max_tilt_deg - np.max(tilt))

    def outside_m(self) -> float:
        """The farthest a body tag is outside the roadway (m; 0 inside or without one)."""
        got = self._tag_excess()
        return 0.0 if got is None else max(float(np.max(got[0])), 0.0)

    def _inside_rows(self) -> tuple[FloatArray, FloatArray, FloatArray] | None:
        got = self._tag_excess()
        if got is None:
            return None
        excess_k, rb, st = got
        ys, Hs = [], []
        for k in range(rb.shape[0]):
            psi, g = st.design_heading_rad[k], np.tan(st.design_grade_rad[k])
            left = np.array([-np.sin(psi), np.cos(psi), 0.0])  # de/dw
            up = np.array([-g * np.cos(psi), -g * np.sin(psi), 1.0])  # dv/dw
            dw = np.hstack([np.eye(3), np.zeros((3, 3)), -skew(rb[k])])  # dw/d(dp, dv, dtheta)
            for excess, grad in zip(excess_k[k], (left, -left, up, -up), strict=True):
                if excess > 0:
                    h = np.zeros(N_ERR)
                    h[0:9] = grad @ dw
                    ys.append(-excess)  # target: excess 0
                    Hs.append(h)
        if not ys:
            return None
        m = len(ys)
        return np.array(ys), np.array(Hs), self.params.inside_sigma_m**2 * np.eye(m)

    def _tilt_rows(self) -> tuple[FloatArray, FloatArray, FloatArray] | None:
        """M3's tilt bound: the machine stands on the floor, so its tilt relative to the
        floor's grade (pitch) and to level (roll) stays within max_tilt_deg (active set)."""
        if self.roadway is None:
            return None
        ang, J = tilt_jacobian(self.R)
        ref = np.array([self._station(self.p).design_grade_rad[0], 0.0])
        lim = np.radians(self.params.max_tilt_deg)
        ys, Hs = [], []
        for i in range(2):
            excess = abs(ang[i] - ref[i]) - lim
            if excess > 0:
                h = np.zeros(N_ERR)
                h[IT] = np.sign(ang[i] - ref[i]) * J[i]
                ys.append(-excess)
                Hs.append(h)
        if not ys:
            return None
        # a projection onto the bound (R -> 0; P is kept by apply_inside)
        return np.array(ys), np.array(Hs), TILT_PROJECTION_VAR_RAD2 * np.eye(len(ys))

    def apply_inside(self) -> bool:
        """M3: pull tags outside the roadway back to its boundary, and a tilt beyond
        max_tilt_deg back to it (active sets).

        The tilt is projected (the state moved to the bound as the KF update with P's
        weighting would) but P is kept: the bound says where the tilt cannot be, not where it
        is. Applied as a measurement every epoch it shrank the tilt's sigma to ~1 deg at the
        bound, and the UWB rows that would pull the tilt back were then refused as
        contradicting: live, a lab start without the PLC stood at the 10 deg bound with a sigma
        of 1.2 deg for 30 s (the truth level) (Simon 2010, Kalman filtering with state
        constraints, sec. 2.3: estimate projection)."""
        if not self.initialised:
            return False
        rows, tilt = self._inside_rows(), self._tilt_rows()
        if rows is None and tilt is None:
            return False
        if rows is not None:
            self._inject(self._kf(*rows))
        if tilt is not None:
            P = self.P.copy()
            self._inject(self._kf(*tilt))
            self.P = P
            self.counters["tilt_projected"] += 1
        self.counters["inside_used"] += 1
        self.used.add(INPUT_ROADWAY)
        return True

    # ------------------------------------------------------------------------------------
    # UWB (M1)
    # ------------------------------------------------------------------------------------

    def _toa_system(
        self, fr: UwbFrames, use: BoolArray, t_epoch: float, beta: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
        """Rows of the epoch at the current nominal state: residuals y (F*M,), Jacobian
        H (F*M, 14 + F), covariance (F*M, F*M), rows used (F*M,). use (F, M): the anchors that
        take part. A frame heard by >= TOA_DOMAIN_MIN_ANCHORS is in the TOA domain (M rows,
        its offset beta_f); a smaller one gives its M-1 TDOAs with their correlated covariance
        sigma^2 (I + 1 1^T) (`roadtwin.geometry.tdoa.frame_covariance`; the locator does
        the same: with 4-5 anchors no single anchor can be out-voted within a frame)."""
        Fn, M = fr.anchors.shape[0], fr.anchors.shape[1]
        tau = t_epoch - fr.t_s
        w, rb = self._tag_world(fr.tag, tau)
        diff = w[:, None, :] - fr.anchors  # (F, M, 3)
        rng = np.maximum(np.linalg.norm(diff, axis=-1), 1e-6)
        u = diff / rng[..., None]
        rho = np.concatenate([np.zeros((Fn, 1)), fr.d], axis=1)
        Hr = np.zeros((Fn, M, N_ERR + Fn))
        Hr[..., IP] = u
        Hr[..., IV] = -tau[:, None, None] * u
        Hr[..., IT] = np.cross(rb[:, None, :], u)  # d|w - a|/ddtheta = (R b x u)^T
        toa = use.sum(axis=1) >= TOA_DOMAIN_MIN_ANCHORS
        var = self.params.sigma_toa_m**2
        y = np.zeros((Fn, M))
        H = np.zeros((Fn, M, N_ERR + Fn))
        Rm = np.zeros((Fn * M, Fn * M))
        rows = np.zeros((Fn, M), bool)
        for f in range(Fn):
            blk = slice(f * M, (f + 1) * M)
            if toa[f]:
                rows[f] = use[f]
                y[f] = rho[f] - rng[f] - beta[f]  # rho_i - (|w - a_i| + beta_f)
                H[f] = Hr[f]
                H[f, :, N_ERR + f] = 1.0
                Rm[blk, blk] = var * np.eye(M)
            else:
                rows[f, 1:] = use[f, 1:]
                y[f, 1:] = fr.d[f] - (rng[f, 1:] - rng[f, 0])  # d_i - (R_i - R_0), eq. 1
                H[f, 1:] = Hr[f, 1:] - Hr[f, :1]
                Rm[blk, blk] = var * (np.eye(M) + np.outer(rows[f], rows[f]))
        flat = rows.reshape(-1)
        Hf = np.where(flat[:, None], H.reshape(Fn * M, -1), 0.0)
        yf = np.where(flat, y.reshape(-1), 0.0)
        Rm = np.where(flat[:, None] & flat[None, :], Rm, 0.0)
        idx = np.flatnonzero(~flat)
        Rm[idx, idx] = 1.0  # unused rows: unit variance, H = 0 (padding)
        return yf, Hf, Rm, flat

    def _gate(self, fr: UwbFrames, t_epoch: float) -> BoolArray:
        """The locator's TDOA gate on every row at the prior: returns use (F, M)."""
        Fn, M = fr.anchors.shape[0], fr.anchors.shape[1]
        tau = t_epoch - fr.t_s
        w, rb = self._tag_world(fr.tag, tau)
        diff = w[:, None, :] - fr.anchors
        rng = np.maximum(np.linalg.norm(diff, axis=-1), 1e-6)
        u = diff / rng[..., None]
        Hr = np.zeros((Fn, M, N_ERR))
        Hr[..., IP] = u
        Hr[..., IV] = -tau[:, None, None] * u
        Hr[..., IT] = np.cross(rb[:, None, :], u)
        Hd = Hr[:, 1:] - Hr[:, :1]  # TDOA row i: d range_i - d range_0
        resid = fr.d - (rng[:, 1:] - rng[:, :1])
        s = np.einsum("fki,ij,fkj->fk", Hd, self.P, Hd) + 2 * self.params.sigma_toa_m**2
        ok = np.zeros((Fn, M - 1), bool)
        fi, ki = np.nonzero(fr.valid)
        ok[fi, ki] = self.gate.check(
            fr.t_s[fi], fr.tag[fi], fr.anchors[fi, 0], fr.anchors[fi, ki + 1], fr.d[fi, ki],
            resid[fi, ki], s[fi, ki],
        )  # fmt: skip
        use = np.concatenate([ok.any(axis=1, keepdims=True), ok], axis=1)
        return use

    def _robust_solve(
        self, fr: UwbFrames, use: BoolArray, t_epoch: float, iterations: int, P0: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """Iterated MCKF of the epoch from the current nominal state with prior covariance P0.
        Returns (dx (14,), P (14, 14), weights of the rows (F*M,), rows used (F*M,),
        TOA residuals at the answer (F*M,)). The nominal state is left as it was."""
        Fn = fr.anchors.shape[0]
        pr = self.params
        saved = (self.p.copy(), self.v.copy(), self.R.copy(), self.w.copy(), self.b.copy())
        w0, _ = self._tag_world(fr.tag, t_epoch - fr.t_s)
        rng0 = np.linalg.norm(w0[:, None, :] - fr.anchors, axis=-1)
        rho = np.concatenate([np.zeros((Fn, 1)), fr.d], axis=1)
        off = np.where(use, rho - rng0, np.nan)
        beta0 = _row_median(off, use)  # each frame's offset: the median over its anchors
        n = N_ERR + Fn
        Pa = np.zeros((n, n))
        Pa[:N_ERR, :N_ERR] = P0
        Pa[N_ERR:, N_ERR:] = BETA_PRIOR_VAR_M2 * np.eye(Fn)
        dx = np.zeros(n)
        res = None
        y = np.zeros(0)
        flat_use = use.reshape(-1)
        for _ in range(max(iterations, 1)):
            # nominal at the prior (+) dx
            self.p, self.v, self.R, self.w, self.b = (a.copy() for a in saved)
            self._inject(dx[:N_ERR])
            y, H, Rm_i, flat_use = self._toa_system(fr, use, t_epoch, beta0 + dx[N_ERR:])
            z = y + H @ dx  # linearised at x_i: z - h(x_i) + H (x_i - x_prior)
            # the kernel weighs the measurements only: the prior (the filter's own state) is
            # kept whole, so an epoch that contradicts it cannot drag it; the Huber stage only
            # places the Gaussian one's start: loosely converged, from the last answer
            res = mckf_update(np.zeros((1, n)), Pa[None], z[None], H[None], Rm_i[None],
                              pr.kernel_sigma, start="huber", prior_weight_floor=1.0,
                              eps=SOLVE_EPS, huber_eps=HUBER_START_EPS,
                              huber_from=dx[None])  # fmt: skip
            step = res.x[0] - dx
            dx = res.x[0]
            # a step that moves every body tag by under RELINEARISE_STEP_M leaves a
            # linearisation error of ~ step^2 / (2 range): microns, not worth another pass
            moved = np.linalg.norm(step[IP]) + self._lever_m * np.linalg.norm(step[IT])
            if moved < RELINEARISE_STEP_M:
                break
        assert res is not None
        self.p, self.v, self.R, self.w, self.b = (a.copy() for a in saved)
        tmp = self.p, self.v, self.R, self.w, self.b
        self._inject(dx[:N_ERR])
        y_after, _, _, _ = self._toa_system(fr, use, t_epoch, beta0 + dx[N_ERR:])
        self.p, self.v, self.R, self.w, self.b = tmp
        weights = res.weights[0, n:]
        return dx[:N_ERR], res.P[0, :N_ERR, :N_ERR], weights, flat_use, y_after

    def update_uwb(self, t_s: float, frames: UwbFrames) -> UwbResult:
        """M1: one epoch of the body tags' frames, dated t_s (>= every frame's t). A state that
        leaves a body tag more than outside_restart_m outside the roadway is wrong: the next
        epoch restarts from the data (counted ``outside_restart``)."""
        r = self._update_uwb(t_s, frames)
        if self.initialised and self.outside_m() > self.params.outside_restart_m:
            self.last_consistent_s = -np.inf
            self.counters["outside_restart"] += 1
        return r

    def _update_uwb(self, t_s: float, frames: UwbFrames) -> UwbResult:
        self.counters["uwb_epochs"] += 1
        fr = UwbFrames(*(np.asarray(a) for a in frames))
        if fr.tag.size == 0:
            return UwbResult(0, 0, 0, False, False, False, float("nan"))
        rows = int(fr.valid.sum())
        stale = (not np.isfinite(self.last_consistent_s)) or (
            t_s - self.last_consistent_s > self.params.reinit_after_s)
        if not self.initialised or stale:
            if np.isfinite(self.next_start_s) and t_s < self.next_start_s:
                return UwbResult(rows, 0, 0, False, False, False, float("nan"))
            return self._start(t_s, fr, rows)
        self.predict(t_s)
        self.apply_floor()
        use = self._gate(fr, t_s)
        gated = int(use[:, 1:].sum())
        if gated == 0:
            self.counters["uwb_contradicts"] += 1
            return UwbResult(rows, 0, 0, False, True, False, float("nan"))
        dx, P, wts, flat_use, y_after = self._robust_solve(fr, use, t_s, self.params.iterations,
                                                           self.P)  # fmt: skip
        kept = int(np.sum(flat_use & (wts >= KEPT_WEIGHT)))
        heard = fr.valid.sum(axis=1) + 1
        offered = int(np.sum(np.where(heard >= TOA_DOMAIN_MIN_ANCHORS, heard, heard - 1)))
        self.last_share = kept / max(offered, 1)
        if kept < self.params.contradict_share * offered:
            self.counters["uwb_contradicts"] += 1
            return UwbResult(rows, gated, kept, False, True, False, float("nan"))
        self._inject(dx)
        self.P = 0.5 * (P + P.T)
        self._bound_rates()
        self.apply_inside()
        self.last_consistent_s = float(t_s)
        self.counters["uwb_applied"] += 1
        self.used.add(INPUT_UWB)
        self._watch_still(t_s)
        k = flat_use & (wts >= KEPT_WEIGHT)
        rms = float(np.sqrt(np.mean(y_after[k] ** 2))) if np.any(k) else float("nan")
        return UwbResult(rows, gated, kept, True, False, False, rms)

    # ------------------------------------------------------------------------------------
    # (re)start
    # ------------------------------------------------------------------------------------

    def _seeds(self, fr: UwbFrames) -> list[tuple[FloatArray, FloatArray]]:
        """(p, R) starting points: the rigid fit of per-tag snapshot fixes (Chan-Taylor, per
        frame of >= 4 non-coplanar anchors) and, with a roadway, points on its floor every
        seed_spacing_m along the axis near the anchors, heading along and against the axis."""
        from roadtwin.geometry.taylor import chan_taylor  # only a start needs it

        out: list[tuple[FloatArray, FloatArray]] = []
        K = self.body.shape[0]
        world = np.full((K, 3), np.nan)
        for f in range(fr.tag.size):
            heard = np.concatenate([[True], fr.valid[f]])
            if heard.sum() < 4 or np.isfinite(world[fr.tag[f]]).all():
                continue
            anc = fr.anchors[f][heard]
            try:
                fix = chan_taylor(anc[None], fr.d[f][fr.valid[f]][None])
            except GeometryError:
                continue
            pos = np.asarray(fix.pos)[0]
            if np.all(np.isfinite(pos)):
                world[fr.tag[f]] = pos
        fit = rigid_fit(world[None], self.body)
        if fit.valid[0]:
            out.append((fit.t[0].copy(), fit.R[0].copy()))
        rw = self.roadway
        if rw is not None:
            h0 = self.origin_height_m if self.origin_height_m is not None else rw.height_m / 3
            anc = fr.anchors.reshape(-1, 3)
            mid = float(np.median(station(rw, anc).chainage_m))  # the tags are near the anchors
            half = self.params.seed_window_m
            lo, hi = max(mid - half, 0.0), min(mid + half, rw.length_m)
            sp = self.params.seed_spacing_m
            for s in np.arange(lo, hi + sp / 2, sp):
                pt = point_on_floor(rw, s, h0)
                psi = float(station(rw, pt).design_heading_rad[0])
                for hd in self.params.seed_headings_deg:
                    out.append((pt, rotation_from_euler(np.degrees(psi) + hd, 0.0, 0.0)))
        return out

    def _level_rows(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """A start's tilt prior: pitch = 0, roll = 0 with 1-sigma start_tilt_sigma_rad (a
        machine on a roadway floor stands nearly level; M4's model without the bias)."""
        ang, J = tilt_jacobian(self.R)
        H = np.zeros((2, N_ERR))
        H[:, IT] = J
        return -ang, H, self.params.start_tilt_sigma_rad**2 * np.eye(2)

    def _start(self, t_s: float, fr: UwbFrames, rows: int) -> UwbResult:
        """(Re)start from this epoch alone: every seed is solved by the iterated robust update
        with a wide prior, with the floor (M2) at every step; the one keeping most rows
        (then the least residual) wins, if it keeps at least contradict_share of them."""
        pr = self.params
        seeds = self._seeds(fr)
        if not seeds:
            return UwbResult(rows, 0, 0, False, False, False, float("nan"))
        P0 = np.diag(np.concatenate([
            np.full(3, 4.0), np.full(3, pr.init_vel_sigma_mps**2), np.full(3, np.radians(60) ** 2),
            np.full(3, pr.init_rate_sigma_rad_s**2), np.full(2, pr.bias_sigma0_rad**2)]))  # fmt: skip
        Fn = fr.anchors.shape[0]
        use = np.concatenate([np.ones((Fn, 1), bool), fr.valid], axis=1)
        use &= use[:, 1:].any(axis=1, keepdims=True)
        best: tuple[float, float, FloatArray, FloatArray] | None = None
        keep_b = self.b.copy()
        heard = fr.valid.sum(axis=1) + 1
        offered = int(np.sum(np.where(heard >= TOA_DOMAIN_MIN_ANCHORS, heard, heard - 1)))
        for p0, R0 in seeds:
            if best is not None and best[0] >= pr.start_accept_share * offered:
                break  # a start that keeps (nearly) every row: no need to try the others
            self.p, self.v, self.R, self.w, self.b = p0.copy(), np.zeros(3), R0.copy(), \
                np.zeros(3), keep_b.copy()
            fu, wts = np.zeros(0, bool), np.zeros(0)
            for it in range(pr.init_iterations):
                if it == 2 and best is not None:
                    k = fu & (wts >= KEPT_WEIGHT)
                    if k.sum() < 0.5 * best[0]:
                        break  # far behind the best seed so far: not worth refining
                self.P = P0.copy()
                fl = self._floor_rows()
                if fl is not None:
                    self._inject(self._kf(*fl))
                self._inject(self._kf(*self._level_rows()))
                dx, _, wts, fu, y_after = self._robust_solve(fr, use, t_s, 1, self.P)
                self._inject(dx)
                if np.linalg.norm(dx[IP]) < 1e-5 and np.linalg.norm(dx[IT]) < 1e-6:
                    break
            k = fu & (wts >= KEPT_WEIGHT)
            score = float(k.sum())
            rms = float(np.sqrt(np.mean(y_after[k] ** 2))) if np.any(k) else np.inf
            if best is None or (score, -rms) > (best[0], -best[1]):
                best = (score, rms, self.p.copy(), self.R.copy())
        assert best is not None
        if best[0] < pr.contradict_share * offered:
            self.initialised = False
            self.next_start_s = float(t_s) + pr.start_retry_s
            return UwbResult(rows, 0, int(best[0]), False, True, False, float("nan"))
        self.p, self.R = best[2], best[3]
        self.v, self.w = np.zeros(3), np.zeros(3)
        self.P = np.diag(np.concatenate([
            np.full(3, pr.init_pos_sigma_m**2), np.full(3, pr.init_vel_sigma_mps**2),
            np.full(3, pr.init_att_sigma_rad**2), np.full(3, pr.init_rate_sigma_rad_s**2),
            np.full(2, pr.bias_sigma0_rad**2)]))  # fmt: skip
        self.t_s = float(t_s)
        self.initialised = True
        self.counters["reinit"] += 1
        # the same epoch once more as a normal update, so P reflects it
        self.gate = TdoaOutlierGate(self.body.shape[0])
        self.last_consistent_s = float(t_s)
        r = self.update_uwb(t_s, fr)
        return UwbResult(r.rows, r.gated, r.kept, r.applied, r.contradicts, True, r.rms_m)

    # ------------------------------------------------------------------------------------
    # PLC (M4-M6)
    # ------------------------------------------------------------------------------------

    def update_inclinometer(self, t_s: float, pitch_deg: float, roll_deg: float) -> bool:
        """M4; False (counted) when not started or gated out (chi^2(1) per angle)."""
        if not self.initialised:
            return False
        self.predict(t_s)
        ang, J = tilt_jacobian(self.R)
        H = np.zeros((2, N_ERR))
        H[:, IT] = J
        H[:, IB] = np.eye(2)
        z = np.radians([pitch_deg, roll_deg])
        y = z - (ang + self.b)
        y = (y + np.pi) % (2 * np.pi) - np.pi
        Rm = self.params.inclinometer_sigma_rad**2 * np.eye(2)
        S = H @ self.P @ H.T + Rm
        if np.any(y**2 / np.diag(S) > NIS_THRESHOLD_1DOF):
            self.incl_refused_in_row += 1
            if self.incl_refused_in_row < self.params.relevel_after:
                self.counters["inclinometer_rejected"] += 1
                return False
            self._relevel()
            for _ in range(RELEVEL_ITERATIONS - 1):  # iterated: the tilt moves a long way
                self._inject(self._kf_tilt(z, H, Rm, commit=False))
        self.incl_refused_in_row = 0
        self._inject(self._kf_tilt(z, H, Rm))
        self.counters["inclinometer_used"] += 1
        self.used.add(INPUT_INCLINOMETER)
        return True

    def _kf_tilt(self, z: FloatArray, H: FloatArray, Rm: FloatArray,
                 commit: bool = True) -> FloatArray:
        """M4's correction at the current tilt: dx of the KF update (P updated when commit;
        an iteration of the re-levelling only moves the linearisation point)."""
        ang, J = tilt_jacobian(self.R)
        H[:, IT] = J
        y = z - (ang + self.b)
        y = (y + np.pi) % (2 * np.pi) - np.pi
        if commit:
            return self._kf(y, H, Rm)
        S = H @ self.P @ H.T + Rm
        return self.P @ H.T @ np.linalg.solve(S, y)

    def _relevel(self) -> None:
        """M4's re-levelling: the tilt and rate as uncertain as at a start, the rate zeroed
        (heading's variance and the position/velocity blocks are kept)."""
        pr = self.params
        self.counters["relevel"] += 1
        self.w = np.zeros(3)
        for blk, sigma in ((IT, pr.init_att_sigma_rad), (IW, pr.init_rate_sigma_rad_s)):
            keep = self.P[blk, blk].copy()
            self.P[blk, :] = 0.0
            self.P[:, blk] = 0.0
            self.P[blk, blk] = np.diag(np.maximum(np.diag(keep), sigma**2))
        self.P[IT, IT] += np.radians(30.0) ** 2 * np.diag([1.0, 1.0, 0.0])  # tilt: wide open

    def update_odometry(self, t_s: float, left_mps: float, right_mps: float) -> bool:
        """M5 (and M6 when both tracks stand); False when not started or gated out."""
        if not self.initialised:
            return False
        self.predict(t_s)
        pr = self.params
        f, lft = self.R[:, 0], self.R[:, 1]
        ys, Hs, vs = [], [], []
        h = np.zeros(N_ERR)
        h[IV], h[IT] = f, np.cross(f, self.v)
        ys.append((left_mps + right_mps) / 2 - f @ self.v)
        Hs.append(h)
        vs.append(pr.odometry_speed_sigma_mps**2)
        h = np.zeros(N_ERR)
        h[IV], h[IT] = lft, np.cross(lft, self.v)
        ys.append(-lft @ self.v)
        Hs.append(h)
        vs.append(pr.odometry_speed_sigma_mps**2)
        if self.track_gauge_m:
            h = np.zeros(N_ERR)
            h[IW.start + 2] = 1.0
            ys.append((right_mps - left_mps) / self.track_gauge_m - self.w[2])
            Hs.append(h)
            vs.append(pr.odometry_yaw_sigma_rad_s**2)
        y, H, Rm = np.array(ys), np.array(Hs), np.diag(vs)
        S = H @ self.P @ H.T + Rm
        if np.any(y**2 / np.diag(S) > NIS_THRESHOLD_1DOF):
            self.counters["odometry_rejected"] += 1
            return False
        self._inject(self._kf(y, H, Rm))
        self._bound_rates()
        self.counters["odometry_used"] += 1
        self.used.add(INPUT_ODOMETRY)
        if max(abs(left_mps), abs(right_mps)) < pr.still_mps:
            self.update_standstill(t_s, detected=False)
        return True

    def update_standstill(self, t_s: float, detected: bool = False) -> bool:
        """M6: v = 0, w = 0."""
        if not self.initialised:
            return False
        self.predict(t_s)
        pr = self.params
        H = np.zeros((6, N_ERR))
        H[0:3, IV] = np.eye(3)
        H[3:6, IW] = np.eye(3)
        y = -np.concatenate([self.v, self.w])
        # a detected standstill is a guess from the data: weak, so the position can still
        # follow the tags when the machine moves off (and the detection then ends)
        sv, sw = ((pr.detected_zupt_sigma_mps, pr.detected_zupt_sigma_rad_s) if detected
                  else (pr.zupt_sigma_mps, pr.zupt_sigma_rad_s))  # fmt: skip
        Rm = np.diag([sv**2] * 3 + [sw**2] * 3)
        self._inject(self._kf(y, H, Rm))
        name = INPUT_STANDSTILL_DETECTED if detected else INPUT_STANDSTILL_PLC
        self.counters["standstill_detected" if detected else "standstill_plc"] += 1
        self.used.add(name)
        return True

    def _watch_still(self, t_s: float) -> None:
        """Keep the positions of the last detect_still_s of consistent UWB epochs."""
        self.track.append((float(t_s), self.p.copy()))
        while len(self.track) > 2 and t_s - self.track[1][0] >= self.params.detect_still_s:
            self.track.pop(0)

    def standstill_detected(self, t_s: float) -> bool:
        """True when the data say the machine stands: over the last detect_still_s the
        position moved less than detect_still_m from where it is now (the position, not the
        velocity: a zero-velocity update holds the velocity at zero, the position still
        follows the tags), and the last UWB epoch kept at least detect_still_share of its
        rows (a machine moving off shows first as rows that no longer fit the held pose)."""
        tr = self.track
        if not tr or t_s - tr[0][0] < self.params.detect_still_s:
            return False
        if self.last_share < self.params.detect_still_share:
            return False  # the last epoch's rows did not all fit: maybe it moves off
        move = max(float(np.linalg.norm(p - self.p)) for _, p in tr)
        return move < self.params.detect_still_m

    # ------------------------------------------------------------------------------------
    # output
    # ------------------------------------------------------------------------------------

    def pose(self, clear_inputs: bool = True) -> PoseEstimate:
        """The current pose with its 1-sigma and the inputs used since the last call."""
        h, p, r = (float(a) for a in euler_from_rotation(self.R))
        sig_p = np.sqrt(np.clip(np.diag(self.P)[IP], 0.0, None))
        sig_a = euler_sigma_deg(self.R, self.P[IT, IT])
        inputs = [n for n in INPUTS if n in self.used]
        if clear_inputs:
            self.used = set()
        return PoseEstimate(self.t_s, self.p.copy(), h, p, r, sig_p, sig_a,
                            np.degrees(self.b), float(np.linalg.norm(self.v)), inputs)  # fmt: skip


def point_on_floor(roadway: Roadway, chainage_m: float, height_m: float) -> FloatArray:
    """The point height_m above the floor on the centreline at chainage_m (3,)."""
    from roadtwin.geometry.roadway import point_at

    return point_at(roadway, chainage_m, 0.0, height_m)[0]
