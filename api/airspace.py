"""Fair airspace: what one flight, and one operator, may take (pure checks over extents).

One submission blocked everyone (the UTM issue): any operator picked its own priority up to
100, a circle could be 1,000 km in radius, altitudes defaulted to -8,000..100,000 m and a
missing end time meant the year 2100. Here every volume must end and stay within the limits
of ``[airspace]``, an operator holds at most so many flights and so much area at once, and the
priority is the policy's: operators file at ``normal_priority`` and higher only when an admin
has granted them more (``max_priority``, for example emergency services). Each refusal names
the field and the limit (``airspace.<name>``) it meets.
"""

from __future__ import annotations

from services.common.config import AirspaceConfig
from services.common.extents import FOREVER, area_m2, span_m
from services.common.schemas import Extent

NO_LOWER, NO_UPPER = -8000.0, 100_000.0
"""What api.models.Volume4D.extent puts for an altitude not given."""


class PolicyRefusal(ValueError):
    """A submission over a limit: ``loc`` is the field, the message names the limit."""

    def __init__(self, loc: tuple, message: str) -> None:
        super().__init__(message)
        self.loc = loc


def allowed_priority(role: str, granted: int | None, cfg: AirspaceConfig) -> int:
    """The highest priority this operator may file at."""
    if role == "admin":
        return 100
    return cfg.normal_priority if granted is None else max(granted, cfg.normal_priority)


def check_priority(requested: int, role: str, granted: int | None, cfg: AirspaceConfig,
                   loc: tuple = ("body", "priority")) -> None:
    top = allowed_priority(role, granted, cfg)
    if requested > top:
        raise PolicyRefusal(loc, f"priority {requested} is above what this operator may file ({top}: "
                                 "airspace.normal_priority, or the operator's max_priority an admin grants)")


def check_volumes(extents: list[Extent], now: float, cfg: AirspaceConfig, field: str = "volumes") -> None:
    """Every volume within the limits; raises the first refusal."""
    if len(extents) > cfg.max_volumes:
        raise PolicyRefusal(("body", field), f"{len(extents)} volumes, over airspace.max_volumes "
                                             f"({cfg.max_volumes})")
    for i, e in enumerate(extents):
        at = ("body", field, i)
        if e.t1 >= FOREVER:
            raise PolicyRefusal((*at, "time_end"), "every volume must end: time_end is required")
        if e.t1 - e.t0 > cfg.max_duration_s:
            raise PolicyRefusal((*at, "time_end"), f"the volume lasts {e.t1 - e.t0:.0f} s, over "
                                                   f"airspace.max_duration_s ({cfg.max_duration_s:.0f})")
        if e.t0 - now > cfg.max_ahead_s:
            raise PolicyRefusal((*at, "time_start"), f"the volume starts {e.t0 - now:.0f} s ahead, over "
                                                     f"airspace.max_ahead_s ({cfg.max_ahead_s:.0f})")
        if e.alt_lo <= NO_LOWER or e.alt_hi >= NO_UPPER:
            side = "altitude_lower" if e.alt_lo <= NO_LOWER else "altitude_upper"
            raise PolicyRefusal((*at, "volume", side), f"{side} is required")
        if e.alt_lo < cfg.min_altitude_m or e.alt_hi > cfg.max_altitude_m:
            side = "altitude_lower" if e.alt_lo < cfg.min_altitude_m else "altitude_upper"
            raise PolicyRefusal((*at, "volume", side),
                                f"altitudes must be within airspace.min_altitude_m and max_altitude_m "
                                f"({cfg.min_altitude_m:.0f}..{cfg.max_altitude_m:.0f} m W84)")
        if e.alt_hi - e.alt_lo > cfg.max_altitude_span_m:
            raise PolicyRefusal((*at, "volume", "altitude_upper"),
                                f"the volume spans {e.alt_hi - e.alt_lo:.0f} m of altitude, over "
                                f"airspace.max_altitude_span_m ({cfg.max_altitude_span_m:.0f})")
        if e.center is not None and e.radius_m > cfg.max_radius_m:
            raise PolicyRefusal((*at, "volume", "outline_circle", "radius"),
                                f"radius {e.radius_m:.0f} m, over airspace.max_radius_m ({cfg.max_radius_m:.0f})")
        if e.center is None:
            if len(e.polygon) > cfg.max_vertices:
                raise PolicyRefusal((*at, "volume", "outline_polygon", "vertices"),
                                    f"{len(e.polygon)} vertices, over airspace.max_vertices ({cfg.max_vertices})")
            if span_m(e) > cfg.max_side_m:
                raise PolicyRefusal((*at, "volume", "outline_polygon"),
                                    f"the polygon spans {span_m(e):.0f} m, over airspace.max_side_m "
                                    f"({cfg.max_side_m:.0f})")


def held_km2(extents: list[Extent]) -> float:
    return sum(area_m2(e) for e in extents) / 1e6


def check_held(live_flights: int, held: float, new_km2: float, cfg: AirspaceConfig,
               replacing: bool) -> None:
    """An operator's airspace at once: ``live_flights`` and ``held`` km^2 besides this flight
    (``new_km2``)."""
    if not replacing and live_flights + 1 > cfg.max_live_flights:
        raise PolicyRefusal(("body",), f"the operator has {live_flights} flights not ended, "
                                       f"airspace.max_live_flights is {cfg.max_live_flights}")
    total = held + new_km2
    if total > cfg.max_held_km2:
        raise PolicyRefusal(("body", "volumes"), f"the operator would hold {total:.1f} km^2 of volumes at once, "
                                                 f"over airspace.max_held_km2 ({cfg.max_held_km2:.0f})")
