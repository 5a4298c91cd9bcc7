"""Constant-velocity Kalman filter of one twin, in a local east-north-up frame.

State ``[e, ve, n, vn, u, vu]`` (ordered by dimension, as filterpy's
``Q_discrete_white_noise(..., order_by_dim=True)`` expects); the measurement
is position and velocity ``[e, n, u, ve, vn, vu]``. ``R`` comes from the
source's EC error times the dilution of precision (ALGORITHM.md section 2).

Plain numpy on purpose: filterpy's ``KalmanFilter`` is the reference model
and the tests' oracle (equal to 1e-9), and these same formulas are what a
batched form over many twins vectorises.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise

# Rows of the state picked by each measurement component.
H = np.zeros((6, 6))
for _row, _col in enumerate((0, 2, 4, 1, 3, 5)):
    H[_row, _col] = 1.0
_I6 = np.eye(6)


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
    return np.kron(np.eye(3), np.array([[1.0, dt], [0.0, 1.0]]))


def process_noise(dt: float, accel_ms2: float) -> np.ndarray:
    return Q_discrete_white_noise(dim=2, dt=dt, var=accel_ms2 ** 2, block_size=3,
                                  order_by_dim=True)


def initial(z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: N803
    """From the first measurement: ``x = H^-1 z``, ``P = H^-1 R H^-T`` (H is a permutation)."""
    return H.T @ np.asarray(z, dtype=float), H.T @ R @ H


def predict(x: np.ndarray, P: np.ndarray, dt: float, accel_ms2: float  # noqa: N803
            ) -> tuple[np.ndarray, np.ndarray]:
    """State and covariance ``dt`` seconds later."""
    if dt <= 0:
        return x.copy(), P.copy()
    F = transition(dt)
    return F @ x, F @ P @ F.T + process_noise(dt, accel_ms2)


def update(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray  # noqa: N803
           ) -> tuple[np.ndarray, np.ndarray]:
    """Fuse a measurement (Joseph form of the covariance, as filterpy does)."""
    y = np.asarray(z, dtype=float) - H @ x
    PHT = P @ H.T
    S = H @ PHT + R
    K = PHT @ np.linalg.inv(S)
    x = x + K @ y
    I_KH = _I6 - K @ H
    return x, I_KH @ P @ I_KH.T + K @ R @ K.T


def predict_update(x: np.ndarray, P: np.ndarray, z: np.ndarray, dt: float, noise: Noise  # noqa: N803
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Advance by ``dt`` seconds, then fuse the measurement ``z``."""
    x, P = predict(x, P, dt, noise.accel_ms2)
    return update(x, P, z, noise.R())
