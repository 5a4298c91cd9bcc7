"""Constant-velocity Kalman filter of one twin, in a local east-north-up frame.

State ``[e, ve, n, vn, u, vu]`` (ordered by dimension, as filterpy's
``Q_discrete_white_noise(..., order_by_dim=True)`` expects); the measurement
is position and velocity ``[e, n, u, ve, vn, vu]``. ``R`` comes from the
source's EC error times the dilution of precision (ALGORITHM.md section 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

# Rows of the state picked by each measurement component.
H = np.zeros((6, 6))
for _row, _col in enumerate((0, 2, 4, 1, 3, 5)):
    H[_row, _col] = 1.0


@dataclass(frozen=True)
class Noise:
    """Measurement and process noise of one source kind."""

    sigma_h_m: float
    sigma_v_m: float
    sigma_vel_ms: float
    accel_ms2: float

    def R(self) -> np.ndarray:  # noqa: N802 - the filter's own name
        return np.diag([self.sigma_h_m ** 2, self.sigma_h_m ** 2, self.sigma_v_m ** 2,
                        self.sigma_vel_ms ** 2, self.sigma_vel_ms ** 2, self.sigma_vel_ms ** 2])


def transition(dt: float) -> np.ndarray:
    block = np.array([[1.0, dt], [0.0, 1.0]])
    return np.kron(np.eye(3), block)


def process_noise(dt: float, accel_ms2: float) -> np.ndarray:
    return Q_discrete_white_noise(dim=2, dt=dt, var=accel_ms2 ** 2, block_size=3,
                                  order_by_dim=True)


def new_filter(z: np.ndarray, noise: Noise) -> KalmanFilter:
    """Initial state from the first measurement: ``x = H^-1 z``, ``P = H^-1 R H^-T``."""
    kf = KalmanFilter(dim_x=6, dim_z=6)
    kf.H = H.copy()
    R = noise.R()
    kf.x = H.T @ np.asarray(z, dtype=float)
    kf.P = H.T @ R @ H
    kf.R = R
    return kf


def predict_update(kf: KalmanFilter, z: np.ndarray, dt: float, noise: Noise) -> None:
    """Advance by ``dt`` seconds, then fuse the measurement ``z``."""
    if dt > 0:
        kf.F = transition(dt)
        kf.Q = process_noise(dt, noise.accel_ms2)
        kf.predict()
    kf.update(np.asarray(z, dtype=float), R=noise.R())


def predicted(kf: KalmanFilter, dt: float, accel_ms2: float) -> tuple[np.ndarray, np.ndarray]:
    """State and covariance ``dt`` ahead, leaving the filter untouched."""
    if dt <= 0:
        return kf.x.copy(), kf.P.copy()
    F = transition(dt)
    return F @ kf.x, F @ kf.P @ F.T + process_noise(dt, accel_ms2)
