"""The constant-velocity filter against filterpy's KalmanFilter, the oracle."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from services.common.config import TrackerConfig
from services.common.geodesy import destination, haversine_m
from services.common.schemas import Observation
from services.tracker.kalman import (
    H,
    Noise,
    initial,
    predict,
    predict_update,
    process_noise,
    transition,
)
from services.tracker.twins import TwinTable

NOISE = Noise(sigma_h_m=15.0, sigma_v_m=22.5, sigma_vel_ms=2.0, accel_ms2=3.0)


def oracle(z0: np.ndarray) -> KalmanFilter:
    kf = KalmanFilter(dim_x=6, dim_z=6)
    kf.H = H.copy()
    kf.R = NOISE.R()
    kf.x = np.linalg.inv(H) @ z0
    kf.P = np.linalg.inv(H) @ kf.R @ np.linalg.inv(H).T
    return kf


def test_equal_to_filterpy_on_a_random_sequence() -> None:
    rng = np.random.default_rng(7)
    z0 = rng.normal(size=6) * 10
    kf = oracle(z0)
    x, P = initial(z0, NOISE.R())
    np.testing.assert_allclose(x, kf.x, rtol=0, atol=1e-12)
    for _ in range(500):
        dt = float(rng.uniform(0.05, 5.0))
        z = rng.normal(size=6) * 50
        kf.F = transition(dt)
        kf.Q = process_noise(dt, NOISE.accel_ms2)
        kf.predict()
        kf.update(z)
        x, P = predict_update(x, P, z, dt, NOISE)
        np.testing.assert_allclose(x, kf.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(P, kf.P, rtol=0, atol=1e-9)


def test_prediction_moves_position_by_velocity() -> None:
    x = np.array([0.0, 10.0, 0.0, -5.0, 100.0, 1.0])
    x2, P2 = predict(x, np.eye(6), 2.0, 3.0)
    assert x2 == pytest.approx([20.0, 10.0, -10.0, -5.0, 102.0, 1.0])
    assert np.all(np.diag(P2) > 1.0)  # uncertainty grows


def test_measurement_matrix_picks_position_then_velocity() -> None:
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    assert H @ x == pytest.approx([1.0, 3.0, 5.0, 2.0, 4.0, 6.0])


def test_twin_smooths_noisy_positions_of_a_moving_aircraft() -> None:
    """On a straight 120 m/s flight with 15 m noise the twin is nearer the truth than the data."""
    rng = np.random.default_rng(1)
    table = TwinTable(TrackerConfig())
    raw_err, twin_err = [], []
    for k in range(120):
        t = 1_000.0 + k
        lat, lon = destination(47.0, 8.0, 60.0, 120.0 * k)
        n_lat, n_lon = destination(lat, lon, rng.uniform(0, 360), abs(rng.normal(0, 15.0)))
        table.observe(Observation(t=t, id="ABC123", source="adsb", lat=float(n_lat), lon=float(n_lon),
                                  alt_m=10_000.0, gs_ms=120.0, track_deg=60.0, stations=["s"], rx_t=t))
        if k >= 20:
            tw = table.twin_at(table.twins["ABC123"], t)
            raw_err.append(float(haversine_m(n_lat, n_lon, lat, lon)))
            twin_err.append(float(haversine_m(tw.lat, tw.lon, lat, lon)))
    raw_rmse = float(np.sqrt(np.mean(np.square(raw_err))))
    twin_rmse = float(np.sqrt(np.mean(np.square(twin_err))))
    assert twin_rmse < 0.7 * raw_rmse, (twin_rmse, raw_rmse)


def test_telemetry_and_grid_observations_fuse_into_one_twin() -> None:
    from services.common.schemas import Telemetry

    table = TwinTable(TrackerConfig())
    table.register_drone("d1", "EC0001")
    table.observe(Observation(t=10.0, id="EC0001", source="ec", lat=47.0, lon=8.0, alt_m=500.0,
                              gs_ms=10.0, track_deg=90.0, stations=["s"], rx_t=10.5))
    table.observe_telemetry(Telemetry(t=10.2, drone="d1", lat=47.0, lon=8.00003, alt_m=500.0,
                                      ve=10.0, vn=0.0, vu=0.0))
    assert list(table.twins) == ["EC0001"]
    twin = table.twins["EC0001"]
    assert twin.drone == "d1" and twin.source == "telemetry" and twin.updates == 2
    # An observation older than what the twin holds is refused, not fused backwards.
    assert not table.observe(Observation(t=10.1, id="EC0001", source="ec", lat=47.0, lon=8.0,
                                         alt_m=500.0, gs_ms=10.0, track_deg=90.0, rx_t=10.6))


def test_twins_expire_after_the_timeout() -> None:
    table = TwinTable(TrackerConfig(timeout_s=5.0))
    table.observe(Observation(t=0.0, id="A", source="adsb", lat=47.0, lon=8.0, alt_m=1.0,
                              gs_ms=0.0, track_deg=0.0))
    assert table.expire(4.0) == []
    assert table.expire(5.5) == ["A"] and not table.twins
