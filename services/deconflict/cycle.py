"""One deconfliction cycle over every protected drone: the functional core of the service.

The live service (zenoh in, signed commands out) and the fast-time simulator
call the same function with the same plain data, so what is measured in
simulation is what runs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from services.common.config import DeconflictConfig
from services.common.schemas import DroneInfo, FlightInfo, Twin
from services.deconflict.policy import DroneState, Response, Transition, step


@dataclass(frozen=True)
class Outcome:
    drone: str
    me: Twin
    state: DroneState
    transitions: list[Transition]
    responses: list[Response]


def fresh_twins(twins: list[Twin], cfg: DeconflictConfig, now: float) -> list[Twin]:
    """Twins measured recently enough to act on."""
    return [tw for tw in twins if now - tw.t_meas <= cfg.twin_max_age_s]


def cycle(states: dict[str, DroneState], twins: list[Twin], drones: dict[str, DroneInfo],
          flight_of: Callable[[str], FlightInfo | None], cfg: DeconflictConfig, now: float,
          on_error: Callable[[str, Exception], None] | None = None) -> list[Outcome]:
    """Advance every protected drone that has a twin; ``states`` is updated in place.

    A drone whose step raises is reported to ``on_error`` and skipped, so that one
    drone's failure never leaves the others unprotected.
    """
    out = []
    by_drone = {tw.drone: tw for tw in twins if tw.drone}
    for drone_id, drone in drones.items():
        me = by_drone.get(drone_id)
        if me is None:
            continue
        others = [tw for tw in twins if tw.drone != drone_id and tw.id != drone.transponder]
        state = states.get(drone_id, DroneState(since=now))
        try:
            state, transitions, responses = step(state, me, others, drone, flight_of(drone_id), cfg, now)
        except Exception as exc:  # noqa: BLE001 - isolation is the point
            if on_error is None:
                raise
            on_error(drone_id, exc)
            continue
        states[drone_id] = state
        out.append(Outcome(drone_id, me, state, transitions, responses))
    return out
