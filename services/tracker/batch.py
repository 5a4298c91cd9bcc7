"""The constant-velocity Kalman filter of many twins at once, in closed form.

The model separates by axis: F, Q, the initial P and R are block diagonal
with one 2x2 block per axis (position, velocity), and position (and, when the
source reports it, velocity) is measured directly. So the 6x6 filter of one
twin is exactly three 2x2 filters, and a 2x2 filter has closed-form inverse,
gain and Joseph update. Here they run elementwise over arrays of shape
``(n, 3)``: no matrix products, no Python loop over twins. Equal to filterpy's
``KalmanFilter`` (6x6, Joseph form) to 1e-9 (tests/test_tracker_batch.py).

Shapes: ``x`` is ``(n, 3, 2)`` (axis; position, velocity); ``P`` is
``(n, 3, 3)`` (axis; the symmetric block's ``pp, pv, vv``).
"""

from __future__ import annotations

import numpy as np


def predict(x: np.ndarray, P: np.ndarray, dt: np.ndarray, accel: np.ndarray  # noqa: N803
            ) -> tuple[np.ndarray, np.ndarray]:
    """x and P ``dt`` later (``dt``, ``accel``: ``(n,)``); white-noise acceleration Q.

    Q per axis is filterpy's ``Q_discrete_white_noise(2, dt, var)``:
    ``var * [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]``.
    """
    dt = np.maximum(dt, 0.0)[:, None]
    var = (accel * accel)[:, None]
    vel = x[..., 1]
    pv, vv = P[..., 1], P[..., 2]
    dt2 = dt * dt
    out_x = np.empty_like(x)
    out_p = np.empty_like(P)
    out_x[..., 0], out_p[..., 0] = _position(x, P, dt, var)
    out_x[..., 1] = vel
    out_p[..., 1] = pv + dt * vv + var * dt2 * dt * 0.5
    out_p[..., 2] = vv + var * dt2
    return out_x, out_p


def predict_position(x: np.ndarray, P: np.ndarray, dt: np.ndarray, accel: np.ndarray  # noqa: N803
                     ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`predict`'s position ``(n, 3)`` and its variance ``(n, 3)`` alone: what a snapshot
    of the twins publishes, without the rest of the state and covariance."""
    return _position(x, P, np.maximum(dt, 0.0)[:, None], (accel * accel)[:, None])


def _position(x: np.ndarray, P: np.ndarray, dt: np.ndarray, var: np.ndarray  # noqa: N803
              ) -> tuple[np.ndarray, np.ndarray]:
    dt2 = dt * dt
    return (x[..., 0] + dt * x[..., 1],
            P[..., 0] + 2.0 * dt * P[..., 1] + dt2 * P[..., 2] + var * dt2 * dt2 * 0.25)


def update(x: np.ndarray, P: np.ndarray, z: np.ndarray, r_pos: np.ndarray,  # noqa: N803
           r_vel: np.ndarray, has_vel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fuse measurements ``z`` ``(n, 3, 2)`` with variances ``r_pos``, ``r_vel`` ``(n, 3)``.

    Rows where ``has_vel`` is False measure position only (``z[..., 1]`` ignored).
    """
    pp, pv, vv = P[..., 0], P[..., 1], P[..., 2]
    yp = z[..., 0] - x[..., 0]
    yv = z[..., 1] - x[..., 1]
    full = has_vel[:, None]

    # Position and velocity measured: S = P + R, K = P S^-1.
    s00, s11 = pp + r_pos, vv + r_vel
    det = s00 * s11 - pv * pv
    i00, i01, i11 = s11 / det, -pv / det, s00 / det
    k00 = pp * i00 + pv * i01
    k01 = pp * i01 + pv * i11
    k10 = pv * i00 + vv * i01
    k11 = pv * i01 + vv * i11
    if has_vel.all():
        rv = r_vel
        out_x = np.empty_like(x)
        out_x[..., 0] = x[..., 0] + k00 * yp + k01 * yv
        out_x[..., 1] = x[..., 1] + k10 * yp + k11 * yv
    else:
        # Position only: S = pp + r, K = [pp, pv] / S.
        sp = pp + r_pos
        k00 = np.where(full, k00, pp / sp)
        k10 = np.where(full, k10, pv / sp)
        k01 = np.where(full, k01, 0.0)
        k11 = np.where(full, k11, 0.0)
        rv = np.where(full, r_vel, 0.0)
        yv = np.where(full, yv, 0.0)
        out_x = np.empty_like(x)
        out_x[..., 0] = x[..., 0] + k00 * yp + k01 * yv
        out_x[..., 1] = x[..., 1] + k10 * yp + k11 * yv

    # Joseph form, as filterpy: P' = (I - K H) P (I - K H)^T + K R K^T.
    a00, a01, a10, a11 = 1.0 - k00, -k01, -k10, 1.0 - k11
    m00 = a00 * pp + a01 * pv
    m01 = a00 * pv + a01 * vv
    m10 = a10 * pp + a11 * pv
    m11 = a10 * pv + a11 * vv
    out_p = np.empty_like(P)
    out_p[..., 0] = m00 * a00 + m01 * a01 + k00 * k00 * r_pos + k01 * k01 * rv
    out_p[..., 1] = m00 * a10 + m01 * a11 + k00 * k10 * r_pos + k01 * k11 * rv
    out_p[..., 2] = m10 * a10 + m11 * a11 + k10 * k10 * r_pos + k11 * k11 * rv
    return out_x, out_p


def initial(z: np.ndarray, r_pos: np.ndarray, r_vel: np.ndarray, has_vel: np.ndarray,
            unknown_vel_var: float = 1e4) -> tuple[np.ndarray, np.ndarray]:
    """``x = H^-1 z``, ``P = H^-1 R H^-T``; an unmeasured velocity starts at 0 with a wide variance."""
    x = z.copy()
    x[..., 1] = np.where(has_vel[:, None], z[..., 1], 0.0)
    P = np.zeros(z.shape[:-1] + (3,))
    P[..., 0] = r_pos
    P[..., 2] = np.where(has_vel[:, None], r_vel, unknown_vel_var)
    return x, P


def to_6(x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One twin's (3, 2) and (3, 3) as filterpy's 6-vector and 6x6 (order by dimension)."""
    x6 = x.reshape(6).copy()
    P6 = np.zeros((6, 6))
    for axis in range(3):
        i = 2 * axis
        P6[i, i], P6[i, i + 1], P6[i + 1, i + 1] = P[axis]
        P6[i + 1, i] = P6[i, i + 1]
    return x6, P6
