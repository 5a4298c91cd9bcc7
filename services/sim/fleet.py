"""Every autopilot of a fast-time run as arrays: the fleet's kinematic state, battery and
mission progress held as columns and stepped in one vectorised pass.

:class:`services.sim.autopilot.FlightLogic` stays the one home of what an autopilot does. A
vehicle whose next ticks the logic would spend flying to a fixed point (AUTO along its mission,
GUIDED to its destination, RTL, a hold) is flown here as a row of arrays: the mission's next
item, the step (:func:`step_many`), the battery. Everything else (a takeoff, LAND, a sinking
LOITER, a vehicle on the ground, a touchdown) ticks through its logic, one by one. A logic is
brought up to date before anything reads or commands it (:meth:`Autopilots.editing`) and its
row re-read after, so the two never disagree about a vehicle.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from services.common.geodesy import haversine_m
from services.sim.autopilot import GROUND_M, FlightLogic, drained
from services.sim.kinematics import MODEL_COLUMNS, Fleet, step_many

ONE_BY_ONE, MISSION, STEADY = 0, 1, 2
"""How a row is flown: through its logic; along its mission as arrays; to a fixed point as arrays."""


class Autopilots:
    """The fleet's autopilots: ``fleet`` holds every vehicle's state (always current), the
    logics hold the rest (current once :meth:`editing` or :meth:`logic` hands them out)."""

    def __init__(self, logics: list[FlightLogic]) -> None:
        self.logics = logics
        n = len(logics)
        self.fleet = Fleet.of([lg.state for lg in logics], [lg.model for lg in logics])
        self.battery = np.array([lg.battery_v for lg in logics], dtype=float)
        self.ground = np.zeros(n)
        self.way = np.zeros(n, np.int8)
        self.target = np.zeros((n, 3))
        self.speed = np.zeros(n)
        self.current = np.zeros(n, np.int64)
        self.last = np.zeros(n, np.int64)
        self.loop = np.zeros(n, bool)
        self.waypoints = np.zeros((n, max([len(lg.mission) for lg in logics] + [1]), 3))
        self.reached = np.array([lg.accept_radius_m for lg in logics], dtype=float).reshape(n)
        self.behind = np.zeros(n, bool)
        """Rows whose logic's state, battery and mission item lag the arrays."""
        for i in range(n):
            self._read(i)

    # -- the logics, kept in step with the rows -------------------------------------------
    def logic(self, i: int) -> FlightLogic:
        """Vehicle ``i``'s logic, brought up to date (to read; :meth:`editing` to change it)."""
        if self.behind[i]:
            lg = self.logics[i]
            lg.state = self.fleet.state(i)
            lg.battery_v, lg.current = float(self.battery[i]), int(self.current[i])
            self.behind[i] = False
        return self.logics[i]

    @contextmanager
    def editing(self, i: int) -> Iterator[FlightLogic]:
        """Vehicle ``i``'s logic to command or change; its row is re-read after."""
        try:
            yield self.logic(i)
        finally:
            self._read(i)

    def _read(self, i: int) -> None:
        """Row ``i`` from its logic: the state, and how it is flown from now on."""
        lg, f = self.logics[i], self.fleet
        s = lg.state
        f.lat[i], f.lon[i], f.alt[i], f.ve[i], f.vn[i], f.vu[i] = s.lat, s.lon, s.alt_m, s.ve, s.vn, s.vu
        self.battery[i], self.ground[i], self.current[i] = lg.battery_v, lg.ground_alt, lg.current
        self.behind[i] = False
        self.way[i] = ONE_BY_ONE
        if lg.may_settle():
            return  # a takeoff, or a multirotor at the ground: its logic decides each tick
        if lg.flying_mission() and lg.takeoff_alt is None:
            if len(lg.mission) > self.waypoints.shape[1]:
                grown = np.zeros((len(self.logics), len(lg.mission), 3))
                grown[:, :self.waypoints.shape[1]] = self.waypoints
                self.waypoints = grown
            self.waypoints[i, :len(lg.mission)] = lg.mission
            self.last[i], self.loop[i] = len(lg.mission) - 1, lg.loop
            self.way[i], self.speed[i] = MISSION, lg.speed_ms or lg.cruise_ms
            return
        steady = lg.steady_target()
        if steady is not None:
            self.way[i], self.target[i], self.speed[i] = STEADY, steady[0], steady[1]

    # -- one tick ---------------------------------------------------------------------------
    def tick(self, dt: float, now: float = 0.0) -> None:
        """Every vehicle ``dt`` seconds on: :meth:`FlightLogic.tick`, for all at once."""
        f = self.fleet
        n = len(self.logics)
        flying = self.way != ONE_BY_ONE
        mission = np.flatnonzero(self.way == MISSION)
        if len(mission):  # FlightLogic.prepare: the next mission item once this one is reached
            cur = self.current[mission]
            wp = self.waypoints[mission, cur]
            gap = np.hypot(haversine_m(f.lat[mission], f.lon[mission], wp[:, 0], wp[:, 1]), f.alt[mission] - wp[:, 2])
            hit = gap <= self.reached[mission]
            cur = np.where(hit & (cur < self.last[mission]), cur + 1,
                           np.where(hit & self.loop[mission], 0, cur))
            self.current[mission] = cur
            self.target[mission] = self.waypoints[mission, cur]
        one_by_one = np.flatnonzero(~flying).tolist()
        for i in one_by_one:
            lg = self.logic(i)
            move = lg.prepare()
            if move is None:
                lg.grounded(now)
                self._read(i)
                continue
            target, speed = move
            self.target[i] = target if target is not None else (lg.state.lat, lg.state.lon, lg.state.alt_m)
            self.speed[i] = speed
            flying[i] = True
        rows = np.flatnonzero(flying)
        if len(rows) == n:
            step_many(f, self.target[:, 0], self.target[:, 1], self.target[:, 2], self.speed, dt)
        elif len(rows):
            part = Fleet(*(getattr(f, c)[rows] for c in ("lat", "lon", "alt", "ve", "vn", "vu")),
                         *(getattr(f, c)[rows] for c in MODEL_COLUMNS))
            tg = self.target[rows]
            step_many(part, tg[:, 0], tg[:, 1], tg[:, 2], self.speed[rows], dt)
            for c in ("lat", "lon", "alt", "ve", "vn", "vu"):
                getattr(f, c)[rows] = getattr(part, c)
        self.battery[rows] = drained(self.battery[rows], dt)
        self.behind[rows] = True
        # FlightLogic.settle: the rows flown one by one, and any row that came down to the ground.
        down = (f.alt <= self.ground + GROUND_M) & (f.vu <= 0) & (f.min_speed == 0) & (self.way != ONE_BY_ONE)
        for i in sorted({*one_by_one, *np.flatnonzero(down).tolist()}):
            if not self.behind[i]:
                continue  # grounded above: not flown this tick
            lg = self.logic(i)
            lg.settle(now)
            self._read(i)

    def tick_one_by_one(self, dt: float, now: float = 0.0) -> None:
        """Every vehicle through its own :meth:`FlightLogic.tick` (``bench/fasttime.py``'s
        baseline: the same flight, one Python tick per vehicle)."""
        for i in range(len(self.logics)):
            self.logic(i).tick(dt, now)
        f, lgs = self.fleet, self.logics
        cols = np.array([(lg.state.lat, lg.state.lon, lg.state.alt_m, lg.state.ve, lg.state.vn, lg.state.vu,
                          lg.battery_v, lg.ground_alt, lg.current) for lg in lgs], dtype=float).reshape(-1, 9)
        f.lat, f.lon, f.alt, f.ve, f.vn, f.vu = (cols[:, c].copy() for c in range(6))
        self.battery, self.ground, self.current = cols[:, 6].copy(), cols[:, 7].copy(), cols[:, 8].astype(np.int64)
        self.behind[:] = False
        self.way[:] = ONE_BY_ONE  # (each row then flown one by one, until an edit reads it again)
