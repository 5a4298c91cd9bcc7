"""Is the autopilot's position usable? Telemetry as untrusted input (pure).

An autopilot says where it is in GLOBAL_POSITION_INT (lat, lon in 1e-7 degrees,
alt in mm, velocities in cm/s). Before its EKF has a position it sends
lat 0, lon 0 (seen on ArduCopter SITL while it boots; MAVLink's message
definition gives no "unknown" value for them, only INT32_MAX for unknown
fields in newer messages), and a corrupt or hostile link can carry anything.
A position is refused when it is out of range, a sentinel (INT32_MAX, 0/0),
when GPS_RAW_INT says there is no 3D fix (``fix_type`` < 3, MAVLink's
GPS_FIX_TYPE), when ArduPilot's EKF_STATUS_REPORT says the filter has no
absolute horizontal position (EKF_POS_HORIZ_ABS, ardupilotmega.xml), or when
it implies a speed past ``max_speed_ms`` from the last good one. After a jump,
``REACQUIRE`` positions that agree with each other (and not with the old one)
are taken as the new truth: an autopilot whose position really changed (a
reboot, a GPS glitch corrected) is not locked out for good.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from services.common.geodesy import haversine_scalar_m

INT32_MAX = 2**31 - 1
GPS_FIX_3D = 3
EKF_POS_HORIZ_ABS = 16
REACQUIRE = 3
MIN_DT_S = 0.05
"""Positions closer in time are not checked for implied speed (their noise dominates)."""


def raw_problem(lat_e7: int, lon_e7: int, alt_mm: int, vx: int, vy: int, vz: int) -> str:
    """'' when the raw GLOBAL_POSITION_INT fields can be a position, else why not."""
    if INT32_MAX in (lat_e7, lon_e7, alt_mm) or -INT32_MAX - 1 in (lat_e7, lon_e7):
        return "sentinel value (INT32_MAX): no position"
    if lat_e7 == 0 and lon_e7 == 0:
        return "lat 0, lon 0: no position fix yet"
    if not (-90e7 <= lat_e7 <= 90e7 and -180e7 <= lon_e7 <= 180e7):
        return f"out of range (lat {lat_e7 / 1e7}, lon {lon_e7 / 1e7})"
    if not -1_000_000 <= alt_mm <= 30_000_000:
        return f"altitude out of range ({alt_mm / 1000.0} m)"
    if max(abs(vx), abs(vy)) > 40_000 or abs(vz) > 20_000:
        return "velocity out of range"
    return ""


@dataclass
class PositionCheck:
    max_speed_ms: float = 120.0
    fix_type: int | None = None
    """From GPS_RAW_INT, where the autopilot sends it."""
    ekf_flags: int | None = None
    """From EKF_STATUS_REPORT (ArduPilot)."""
    last_good: tuple[float, float, float, float] | None = None
    """(t, lat, lon, alt)."""
    candidates: list[tuple[float, float, float, float]] = field(default_factory=list)
    refused: int = 0
    problem: str = "no position yet"

    def check(self, t: float, lat_e7: int, lon_e7: int, alt_mm: int, vx: int, vy: int, vz: int) -> bool:
        """True when this position may be published; else ``problem`` says why."""
        problem = raw_problem(lat_e7, lon_e7, alt_mm, vx, vy, vz)
        if not problem and self.fix_type is not None and self.fix_type < GPS_FIX_3D:
            problem = f"GPS fix type {self.fix_type}: no 3D fix"
        if not problem and self.ekf_flags is not None and not self.ekf_flags & EKF_POS_HORIZ_ABS:
            problem = "EKF has no absolute horizontal position"
        if problem:
            return self._refuse(problem)
        here = (t, lat_e7 / 1e7, lon_e7 / 1e7, alt_mm / 1000.0)
        if self.last_good is not None and not self._plausible(self.last_good, here):
            if self.candidates and not self._plausible(self.candidates[-1], here):
                self.candidates = []
            self.candidates.append(here)
            if len(self.candidates) < REACQUIRE:
                return self._refuse("implausible jump from the last good position")
        self.candidates = []  # plausible, or several agree with each other: the position really moved
        self.last_good = here
        self.problem = ""
        return True

    def _plausible(self, a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> bool:
        dt = b[0] - a[0]
        if dt < MIN_DT_S:
            dt = MIN_DT_S
        d = math.hypot(haversine_scalar_m(a[1], a[2], b[1], b[2]), b[3] - a[3])
        return d / dt <= self.max_speed_ms

    def _refuse(self, problem: str) -> bool:
        self.refused += 1
        self.problem = problem
        return False
