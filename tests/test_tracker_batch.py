"""The batched constant-velocity filter against filterpy's KalmanFilter, the oracle."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from services.tracker import batch

H_FULL = np.zeros((6, 6))
for _row, _col in enumerate((0, 2, 4, 1, 3, 5)):
    H_FULL[_row, _col] = 1.0
H_POS = H_FULL[:3]


def oracle(z0: np.ndarray, R: np.ndarray, H: np.ndarray, P0: np.ndarray) -> KalmanFilter:  # noqa: N803
    kf = KalmanFilter(dim_x=6, dim_z=H.shape[0])
    kf.H = H.copy()
    kf.R = R
    kf.x = z0.copy()
    kf.P = P0.copy()
    return kf


def F(dt: float) -> np.ndarray:  # noqa: N802
    return np.kron(np.eye(3), np.array([[1.0, dt], [0.0, 1.0]]))


@pytest.mark.parametrize("with_velocity", [True, False])
def test_batch_equals_filterpy_for_many_twins_to_1e9(with_velocity: bool) -> None:
    rng = np.random.default_rng(11)
    n, steps = 40, 150
    sig_h = rng.uniform(2, 30, n)
    sig_v = rng.uniform(3, 45, n)
    sig_vel = rng.uniform(0.3, 5, n)
    accel = rng.uniform(0.5, 6, n)
    has_vel = np.full(n, with_velocity)
    r_pos = np.stack([sig_h ** 2, sig_h ** 2, sig_v ** 2], axis=1)
    r_vel = np.repeat((sig_vel ** 2)[:, None], 3, axis=1)
    z = rng.normal(size=(n, 3, 2)) * 30
    x, P = batch.initial(z, r_pos, r_vel, has_vel)
    filters = []
    for i in range(n):
        x6, P6 = batch.to_6(x[i], P[i])
        H = H_FULL if with_velocity else H_POS
        R = np.diag(np.concatenate([r_pos[i], r_vel[i]]))[: H.shape[0], : H.shape[0]]
        filters.append(oracle(x6, R, H, P6))
    for _ in range(steps):
        dt = rng.uniform(0.05, 5.0, n)
        z = rng.normal(size=(n, 3, 2)) * 40
        x, P = batch.predict(x, P, dt, accel)
        x, P = batch.update(x, P, z, r_pos, r_vel, has_vel)
        for i, kf in enumerate(filters):
            kf.F = F(dt[i])
            kf.Q = Q_discrete_white_noise(dim=2, dt=dt[i], var=accel[i] ** 2, block_size=3,
                                          order_by_dim=True)
            kf.predict()
            zi = z[i].reshape(6)
            kf.update(zi[[0, 2, 4, 1, 3, 5]][: kf.dim_z])
            x6, P6 = batch.to_6(x[i], P[i])
            np.testing.assert_allclose(x6, kf.x, rtol=0, atol=1e-9)
            np.testing.assert_allclose(P6, kf.P, rtol=0, atol=1e-9)


def test_mixed_rows_in_one_batch_match_their_own_oracles() -> None:
    """Rows with and without velocity measured, in the same vectorised call."""
    rng = np.random.default_rng(5)
    has_vel = np.array([True, False, True, False])
    r_pos = np.full((4, 3), 100.0)
    r_vel = np.full((4, 3), 4.0)
    z = rng.normal(size=(4, 3, 2))
    x, P = batch.initial(z, r_pos, r_vel, has_vel)
    x, P = batch.predict(x, P, np.full(4, 1.0), np.full(4, 2.0))
    z2 = rng.normal(size=(4, 3, 2)) * 10
    xb, Pb = batch.update(x, P, z2, r_pos, r_vel, has_vel)
    for i in range(4):
        one = batch.update(x[i:i + 1], P[i:i + 1], z2[i:i + 1], r_pos[i:i + 1], r_vel[i:i + 1],
                           has_vel[i:i + 1])
        np.testing.assert_allclose(xb[i], one[0][0], atol=1e-12)
        np.testing.assert_allclose(Pb[i], one[1][0], atol=1e-12)
    # Position only: an unmeasured velocity starts at 0 and is learnt from positions.
    assert x[1, 0, 1] == 0.0 and P[1, 0, 2] > 1e3


def test_prediction_moves_position_by_velocity_and_grows_uncertainty() -> None:
    x = np.array([[[0.0, 10.0], [0.0, -5.0], [100.0, 1.0]]])
    P = np.array([[[1.0, 0.0, 1.0]] * 3])
    x2, P2 = batch.predict(x, P, np.array([2.0]), np.array([3.0]))
    assert x2[0, :, 0] == pytest.approx([20.0, -10.0, 102.0])
    assert np.all(P2[0, :, 0] > 1.0)
