"""Twins against real recorded trajectories (the bundled OpenSky extract), 15 m noise, 1 s delay."""

from __future__ import annotations

from services.sim.feed import read_recording
from services.sim.tracking_accuracy import evaluate, resample


def test_twins_beat_one_second_old_reports_at_the_recordings_10s_rate() -> None:
    result = evaluate(read_recording(None), noise_m=15.0, delay_s=1.0)
    print(f"\n{result}")
    assert result.aircraft >= 30 and result.reports > 1500
    # The raw report is 1 s old (an airliner flies ~230 m in it); the twin is predicted.
    assert result.twin_rmse_m < 0.25 * result.raw_rmse_m


def test_twins_beat_one_second_old_reports_at_1hz_positions_only() -> None:
    result = evaluate(resample(read_recording(None), 1.0), noise_m=15.0, delay_s=1.0, warm_up=10,
                      velocity=False)
    print(f"\n{result}")
    assert result.reports > 20_000
    assert result.twin_rmse_m < 0.25 * result.raw_rmse_m


def test_twins_beat_fresh_1hz_reports_too() -> None:
    """No delay: at 1 Hz the twin smooths the noise, turns included (adaptive process noise)."""
    result = evaluate(resample(read_recording(None), 1.0), noise_m=15.0, delay_s=0.0, warm_up=10,
                      velocity=False)
    print(f"\n{result}")
    assert result.twin_rmse_m < 0.9 * result.raw_rmse_m
