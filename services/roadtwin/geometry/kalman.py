"""Linear Kalman filter, batched over tags (paper section 2.2 part 2, eq. 8-11).

Model (paper eq. 8-10):

    x_k = F_{k-1} x_{k-1} + q_{k-1},   E[q q^T] = Q   (the paper's J)
    z_k = H_k x_k + r_k,               E[r r^T] = R

One cycle:

    predict (eq. 11):  x = F x;  P = F P F^T + Q
    update:            y = z - H x;  S = H P H^T + R;  K = P H^T S^-1;  x = x + K y
                       P = (I - K H) P (I - K H)^T + K R K^T      (Joseph form, then re-symmetrised)

Shapes (T = tags, n = state size, m = measurement size; T = 1 is fine):
    x (T, n); P (T, n, n); z (T, m); H (T, m, n) or (m, n); R (T, m, m) or (m, m);
    F (T, n, n) or (n, n); Q (T, n, n) or (n, n).

Pure functions `kf_predict` / `kf_update` are the core; `KalmanFilter` is a thin stateful
wrapper with filterpy's interface (`predict(F, Q)`, `update(z, R, H)`) that keeps the prior,
the innovation, S, K and the Mahalanobis distance of the last step for gating and telemetry.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roadtwin.errors import GeometryError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: log(2 pi), for the Gaussian log-likelihood of the innovation.
_LOG_2PI = float(np.log(2.0 * np.pi))


# --------------------------------------------------------------------------------------------
# constant-velocity model
# --------------------------------------------------------------------------------------------


def cv_transition(dt_s: float | ArrayLike, dim: int = 3) -> FloatArray:
    """Constant-velocity transition matrix for the state [p (dim), v (dim)].

        F = [[I, dt I],
             [0,    I]]          (p_k = p_{k-1} + dt v_{k-1};  v_k = v_{k-1})

    dt_s: scalar -> F (2 dim, 2 dim); array (T,) -> F (T, 2 dim, 2 dim).
    """
    dt = np.asarray(dt_s, dtype=float)
    n = 2 * dim
    F = np.broadcast_to(np.eye(n), (*dt.shape, n, n)).copy()
    idx = np.arange(dim)
    F[..., idx, dim + idx] = dt[..., None]  # upper-right block dt I
    return F


def cv_process_noise(
    dt_s: float | ArrayLike, accel_psd: float | ArrayLike, dim: int = 3
) -> FloatArray:
    """Process noise of the continuous white-noise-acceleration model, state [p, v].

    The acceleration is white noise of power spectral density q (accel_psd, m^2/s^3, per axis);
    integrating it over dt gives (Bar-Shalom, Li, Kirubarajan 2001, sec. 6.2.2):

        Q = q [[dt^3/3 I, dt^2/2 I],
               [dt^2/2 I, dt     I]]

    dt_s, accel_psd: scalars or arrays broadcastable to (T,). Returns (2 dim, 2 dim) or
    (T, 2 dim, 2 dim).
    """
    dt = np.asarray(dt_s, dtype=float)
    q = np.asarray(accel_psd, dtype=float)
    dt, q = np.broadcast_arrays(dt, q)
    n = 2 * dim
    Q = np.zeros((*dt.shape, n, n))
    idx = np.arange(dim)
    Q[..., idx, idx] = (q * dt**3 / 3.0)[..., None]  # position block q dt^3/3
    Q[..., idx, dim + idx] = (q * dt**2 / 2.0)[..., None]  # cross blocks q dt^2/2
    Q[..., dim + idx, idx] = (q * dt**2 / 2.0)[..., None]
    Q[..., dim + idx, dim + idx] = (q * dt)[..., None]  # velocity block q dt
    return Q


# --------------------------------------------------------------------------------------------
# shape helpers
# --------------------------------------------------------------------------------------------


def _as_state(x: ArrayLike, P: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Check x (T, n), P (T, n, n); return float copies."""
    x = np.array(x, dtype=float)
    P = np.array(P, dtype=float)
    if x.ndim != 2 or P.ndim != 3 or P.shape != (x.shape[0], x.shape[1], x.shape[1]):
        raise GeometryError(f"need x (T, n) and P (T, n, n), got {x.shape} and {P.shape}")
    return x, P


def _batch(a: ArrayLike, T: int, tail: tuple[int, ...], name: str) -> FloatArray:
    """Broadcast a per-tag matrix given as (*tail) or (T, *tail) to (T, *tail)."""
    a = np.asarray(a, dtype=float)
    if a.shape == tail:
        return np.broadcast_to(a, (T, *tail))
    if a.shape == (T, *tail):
        return a
    raise GeometryError(f"{name} has shape {a.shape}, expected {tail} or {(T, *tail)}")


def symmetrise(P: FloatArray) -> FloatArray:
    """(P + P^T) / 2 over the last two axes: removes the rounding asymmetry of a product."""
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def measurement_arrays(
    x: FloatArray, z: ArrayLike, H: ArrayLike, R: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Validate and broadcast z (T, m), H (T, m, n), R (T, m, m) against x (T, n)."""
    T, n = x.shape
    z = np.asarray(z, dtype=float)
    if z.ndim != 2 or z.shape[0] != T:
        raise GeometryError(f"z has shape {z.shape}, expected (T={T}, m)")
    m = z.shape[1]
    return z, _batch(H, T, (m, n), "H"), _batch(R, T, (m, m), "R")


def joseph_update(P: FloatArray, K: FloatArray, H: FloatArray, R: FloatArray) -> FloatArray:
    """P = (I - K H) P (I - K H)^T + K R K^T, re-symmetrised (valid for any gain K)."""
    n = P.shape[-1]
    I_KH = np.eye(n) - K @ H  # I - K H
    Pn = I_KH @ P @ np.swapaxes(I_KH, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)
    return symmetrise(Pn)


# --------------------------------------------------------------------------------------------
# pure predict / update
# --------------------------------------------------------------------------------------------


def kf_predict(
    x: ArrayLike, P: ArrayLike, F: ArrayLike, Q: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Prediction step (paper eq. 11): x = F x;  P = F P F^T + Q.

    x (T, n); P (T, n, n); F, Q (n, n) or (T, n, n). Returns new (x, P).
    """
    x, P = _as_state(x, P)
    T, n = x.shape
    F = _batch(F, T, (n, n), "F")
    Q = _batch(Q, T, (n, n), "Q")
    x_new = np.einsum("tij,tj->ti", F, x)  # x = F x            (eq. 11)
    P_new = F @ P @ np.swapaxes(F, -1, -2) + Q  # P = F P F^T + Q
    return x_new, symmetrise(P_new)


class KFUpdate(NamedTuple):
    """Result of one Kalman update, batched over T tags.

    x (T, n), P (T, n, n): posterior. y (T, m): innovation z - H x_prior. S (T, m, m): its
    covariance. K (T, n, m): gain. nis (T,): y^T S^-1 y (normalised innovation squared, chi^2
    with m dof under the model). mahalanobis (T,): sqrt(nis) (filterpy's convention).
    log_likelihood (T,): log N(y; 0, S).
    """

    x: FloatArray
    P: FloatArray
    y: FloatArray
    S: FloatArray
    K: FloatArray
    nis: FloatArray
    mahalanobis: FloatArray
    log_likelihood: FloatArray


def innovation(
    x: FloatArray, P: FloatArray, z: FloatArray, H: FloatArray, R: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """y = z - H x;  S = H P H^T + R;  nis = y^T S^-1 y.  Shapes as in `kf_update`."""
    y = z - np.einsum("tij,tj->ti", H, x)  # y = z - H x
    S = symmetrise(H @ P @ np.swapaxes(H, -1, -2) + R)  # S = H P H^T + R
    nis = np.einsum("ti,ti->t", y, np.linalg.solve(S, y[..., None])[..., 0])  # y^T S^-1 y
    return y, S, nis


def kf_update(x: ArrayLike, P: ArrayLike, z: ArrayLike, H: ArrayLike, R: ArrayLike) -> KFUpdate:
    """Kalman measurement update with Joseph-form covariance.

    x (T, n); P (T, n, n); z (T, m); H (m, n) or (T, m, n); R (m, m) or (T, m, m).
    """
    x, P = _as_state(x, P)
    z, H, R = measurement_arrays(x, z, H, R)
    y, S, nis = innovation(x, P, z, H, R)
    HP = H @ P  # H P = (P H^T)^T since P is symmetric
    K = np.swapaxes(np.linalg.solve(S, HP), -1, -2)  # K = P H^T S^-1   (S symmetric)
    x_new = x + np.einsum("tij,tj->ti", K, y)  # x = x + K y
    P_new = joseph_update(P, K, H, R)  # P = (I-KH) P (I-KH)^T + K R K^T
    _, logdet = np.linalg.slogdet(S)
    loglik = -0.5 * (nis + logdet + z.shape[1] * _LOG_2PI)  # log N(y; 0, S)
    return KFUpdate(x_new, P_new, y, S, K, nis, np.sqrt(nis), loglik)


# --------------------------------------------------------------------------------------------
# stateful wrapper
# --------------------------------------------------------------------------------------------


class KalmanFilter:
    """Batched linear Kalman filter with filterpy's interface.

    x0 (T, n) or (n,); P0 (T, n, n) or (n, n). F, Q, H, R are defaults used when `predict` /
    `update` are called without them (shapes as in the module docstring).

    After `predict`: x_prior, P_prior. After `update`: x_post, P_post, y, S, K, nis,
    mahalanobis, log_likelihood (rows of tags not updated hold NaN in y / nis).
    """

    def __init__(
        self,
        x0: ArrayLike,
        P0: ArrayLike,
        F: ArrayLike | None = None,
        Q: ArrayLike | None = None,
        H: ArrayLike | None = None,
        R: ArrayLike | None = None,
    ) -> None:
        x0 = np.asarray(x0, dtype=float)
        P0 = np.asarray(P0, dtype=float)
        x = np.atleast_2d(x0)
        P = P0[None] if P0.ndim == 2 else P0
        self.x, self.P = _as_state(x, np.broadcast_to(P, (x.shape[0], *P.shape[-2:])))
        self.F = F
        self.Q = Q
        self.H = H
        self.R = R
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
        T = self.x.shape[0]
        self.y: FloatArray | None = None
        self.S: FloatArray | None = None
        self.K: FloatArray | None = None
        self.nis = np.full(T, np.nan)
        self.mahalanobis = np.full(T, np.nan)
        self.log_likelihood = np.full(T, np.nan)
        #: the full result of the last core update (rows = the tags updated), or None
        self.last_result: KFUpdate | None = None

    @property
    def n_tags(self) -> int:
        return int(self.x.shape[0])

    def predict(self, F: ArrayLike | None = None, Q: ArrayLike | None = None) -> None:
        """x = F x; P = F P F^T + Q for every tag (eq. 11)."""
        F = self.F if F is None else F
        Q = self.Q if Q is None else Q
        if F is None or Q is None:
            raise GeometryError("predict needs F and Q (as arguments or filter defaults)")
        self.x, self.P = kf_predict(self.x, self.P, F, Q)
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()

    def _resolve(
        self, z: ArrayLike, R: ArrayLike | None, H: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        H = self.H if H is None else H
        R = self.R if R is None else R
        if H is None or R is None:
            raise GeometryError("update needs H and R (as arguments or filter defaults)")
        z = np.asarray(z, dtype=float)
        if z.ndim == 1:  # a single tag's measurement given as (m,)
            z = z[None, :]
        return measurement_arrays(self.x, z, H, R)

    def _core(
        self, x: FloatArray, P: FloatArray, z: FloatArray, H: FloatArray, R: FloatArray
    ) -> KFUpdate:
        return kf_update(x, P, z, H, R)

    def update(
        self,
        z: ArrayLike,
        R: ArrayLike | None = None,
        H: ArrayLike | None = None,
        active: ArrayLike | None = None,
    ) -> None:
        """Measurement update. z (T, m); `active` (T,) bool selects the tags that have a
        measurement this step (the others keep their prior)."""
        z, H, R = self._resolve(z, R, H)
        T = self.n_tags
        act = np.ones(T, bool) if active is None else np.asarray(active, bool)
        idx = np.flatnonzero(act)
        m, n = z.shape[1], self.x.shape[1]
        self.y = np.full((T, m), np.nan)
        self.S = np.full((T, m, m), np.nan)
        self.K = np.zeros((T, n, m))
        self.nis = np.full(T, np.nan)
        self.mahalanobis = np.full(T, np.nan)
        self.log_likelihood = np.full(T, np.nan)
        if idx.size:
            res = self._core(self.x[idx], self.P[idx], z[idx], H[idx], R[idx])
            self.last_result = res
            self.x[idx] = res.x
            self.P[idx] = res.P
            self.y[idx] = res.y
            self.S[idx] = res.S
            self.K[idx] = res.K
            self.nis[idx] = res.nis
            self.mahalanobis[idx] = res.mahalanobis
            self.log_likelihood[idx] = res.log_likelihood
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
