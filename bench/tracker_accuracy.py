"""Position RMSE of twins against raw reports on the bundled real trajectories.

15 m noise per horizontal axis; prints both RMSEs with 0 s and 1 s delay, at
the recording's 10 s rate (recorded speeds measured) and resampled to 1 Hz
(positions only). The last line is the 1 s-delay ratio twin/raw at 10 s.

    python bench/tracker_accuracy.py
"""

from __future__ import annotations

from services.sim.feed import read_recording
from services.sim.tracking_accuracy import evaluate, resample


def main() -> None:
    points = read_recording(None)
    one_hz = resample(points, 1.0)
    ratio = None
    for name, pts, kw in (("10 s, speeds measured", points, {}),
                          ("1 Hz, positions only", one_hz, {"warm_up": 10, "velocity": False})):
        for delay in (0.0, 1.0):
            r = evaluate(pts, noise_m=15.0, delay_s=delay, **kw)
            print(f"{name:<22} delay {delay:.0f} s: raw RMSE {r.raw_rmse_m:7.1f} m, "
                  f"twin RMSE {r.twin_rmse_m:6.1f} m ({r.reports} reports, {r.aircraft} aircraft)")
            if ratio is None and delay == 1.0:
                ratio = r.twin_rmse_m / r.raw_rmse_m
    print(f"twin/raw RMSE at 1 s delay (10 s rate): {ratio:.3f}")


if __name__ == "__main__":
    main()
