"""Conformance monitoring: is each flying drone where its flight was accepted to be?

ASTM F3548-21 asks a USS to watch each of its Activated operational intents and to declare
one Nonconforming when the aircraft leaves its volumes, and Contingent when it cannot be
brought back or is no longer known (F3548 sections 4.4 and 5; InterUSS's Flight Blender does
the same from its telemetry). Here, pure functions over the registry's flights and the
tracker's twins; deconflict publishes what changes (``Conformance``) and the api makes it the
flight's state, notifying its operator, the traffic operator and the operators of the
flights the drone now threatens.

Rules (``[conformance]`` in the configuration):

- A twin is inside when, for a volume active now (``time_slack_s`` either side), it is
  within the volume's shape and altitudes widened by ``tolerance + sigma_k * sigma`` (the
  twin's own uncertainty: a drone is not blamed for the tracker's doubt).
- Outside for ``nonconforming_after_s``: Nonconforming. Inside again for
  ``conforming_after_s``: Activated, but only a flight the monitor itself made
  Nonconforming (an operator's own declaration stands until the operator changes it).
- Not heard (no telemetry nor grid report measured) for ``contingent_after_s``, or never
  heard for ``unheard_after_s`` after the monitor first saw the flight flying: Contingent
  (F3548 allows only Ended after it). Said only while the tracker of the drone's region is
  publishing: with the tracker dead or frozen, or this instance cut off, the silence is the
  service's, not the drone's (the drone is alerted unprotected for that, not made Contingent).
- Drone-class tracks (a registered drone's transponder, or a broadcast Remote ID) that no
  flying flight accounts for are said to the region's traffic operator after
  ``unknown_after_s``, again every ``unknown_repeat_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

from services.common.config import ConformanceConfig
from services.common.extents import outside_by
from services.common.schemas import FLYING_STATES, Conformance, FlightInfo, Twin, UnknownDrone

WATCHED = ("Activated", "Nonconforming")
"""A Contingent flight can only end (F3548): there is nothing more to judge."""
RESAY_S = 2.0
"""A verdict the registry does not yet show is published again this often (a lost put, an
api restarting); the api applies it once."""


@dataclass
class Watch:
    """What the monitor remembers of one flight."""

    first_seen: float
    outside_since: float | None = None
    inside_since: float | None = None
    made_nonconforming: bool = False
    said: str = ""
    """The state the monitor last published for it ("" none yet) ..."""
    said_t: float = 0.0
    """... and when: said again after ``RESAY_S`` while the registry does not show it."""


@dataclass
class Placement:
    inside: bool
    outside_h_m: float
    outside_v_m: float
    why: str


def placement(flight: FlightInfo, twin: Twin, now: float, cfg: ConformanceConfig) -> Placement:
    """Whether the twin is inside any of the flight's volumes active now, with the tolerance."""
    tol_h = cfg.tolerance_h_m + cfg.sigma_k * max(twin.sigma_h_m, 0.0)
    tol_v = cfg.tolerance_v_m + cfg.sigma_k * max(twin.sigma_v_m, 0.0)
    active = [e for e in flight.extents if e.t0 - cfg.time_slack_s <= now <= e.t1 + cfg.time_slack_s]
    if not active:
        ended = all(e.t1 + cfg.time_slack_s < now for e in flight.extents)
        return Placement(False, 0.0, 0.0, "its volumes have ended" if ended else "its volumes have not begun")
    best_h, best_v = math.inf, math.inf
    for e in active:
        h, v = outside_by(e, twin.lat, twin.lon, twin.alt_m)
        if h <= tol_h and v <= tol_v:
            return Placement(True, 0.0, 0.0, "inside its volumes")
        if max(h - tol_h, 0.0) + max(v - tol_v, 0.0) < max(best_h, 0.0) + max(best_v, 0.0):
            best_h, best_v = h - tol_h, v - tol_v
    out_h, out_v = max(best_h, 0.0), max(best_v, 0.0)
    parts = ([f"{out_h:.0f} m outside horizontally"] if out_h > 0 else []) + \
        ([f"{out_v:.0f} m outside vertically"] if out_v > 0 else [])
    return Placement(False, out_h, out_v, " and ".join(parts) + f" (tolerance {tol_h:.0f} m, {tol_v:.0f} m)")


class Tracked(Protocol):
    """Which regions are tracked now: a set of names, or :class:`TrackedRegions`."""

    def __contains__(self, region: object) -> bool: ...

    def __bool__(self) -> bool: ...


@dataclass
class ConformanceMonitor:
    cfg: ConformanceConfig
    watches: dict[str, Watch] = field(default_factory=dict)
    heard: dict[str, float] = field(default_factory=dict)
    """Drone -> newest measurement time of its twin seen (any age)."""
    unknown_since: dict[str, float] = field(default_factory=dict)
    unknown_said: dict[str, float] = field(default_factory=dict)

    def hear(self, twins) -> None:
        """Drones' twins: "not heard" is about their newest measurement."""
        for tw in twins:
            if tw.drone and tw.t_meas > self.heard.get(tw.drone, 0.0):
                self.heard[tw.drone] = tw.t_meas

    def update(self, now: float, flights: list[FlightInfo], twins: dict[str, Twin],
               regions: dict[str, str], tracking: Tracked | None = None) -> list[Conformance]:
        """The verdicts that change a flight's state. ``twins``: each drone's fresh twin;
        ``regions``: where each drone was last seen (for the key); ``tracking``: the regions
        whose tracker is publishing now (``in``; true when any is; None: all), the only ones
        where a drone can be said not heard."""
        out: list[Conformance] = []
        live = {f.id for f in flights if f.state in FLYING_STATES}
        for ident in list(self.watches):
            if ident not in live:
                del self.watches[ident]
        for flight in flights:
            if flight.state not in WATCHED:
                continue
            watch = self.watches.setdefault(flight.id, Watch(first_seen=now))
            if flight.state == "Activated" and watch.said == "Nonconforming" and now - watch.said_t > 3 * RESAY_S:
                watch.made_nonconforming, watch.said = False, ""  # made Activated again by its operator
            region = regions.get(flight.drone)
            seeing = tracking is None or (region in tracking if region else bool(tracking))
            verdict = self._judge(flight, watch, twins.get(flight.drone), now, seeing)
            if verdict is not None:
                state, reason, where, place = verdict
                if watch.said == state and now - watch.said_t < RESAY_S:
                    continue
                watch.said, watch.said_t = state, now
                watch.made_nonconforming = state == "Nonconforming"
                tw = where
                out.append(Conformance(
                    t=now, flight=flight.id, drone=flight.drone, operator=flight.operator, state=state,
                    previous=flight.state, reason=reason, region=regions.get(flight.drone, "unknown"),
                    lat=tw.lat if tw else 0.0, lon=tw.lon if tw else 0.0, alt_m=tw.alt_m if tw else 0.0,
                    speed_ms=math.hypot(tw.ve, tw.vn) if tw else 0.0,
                    outside_h_m=place.outside_h_m if place else 0.0,
                    outside_v_m=place.outside_v_m if place else 0.0))
        return out

    def _judge(self, flight: FlightInfo, watch: Watch, twin: Twin | None, now: float, seeing: bool = True
               ) -> tuple[str, str, Twin | None, Placement | None] | None:
        heard = self.heard.get(flight.drone)
        if seeing and heard is None and now - watch.first_seen >= self.cfg.unheard_after_s:
            return ("Contingent", f"the drone has not been heard since its flight began "
                                  f"({now - watch.first_seen:.0f} s): no telemetry nor grid report", None, None)
        if seeing and heard is not None and now - heard >= self.cfg.contingent_after_s:
            return ("Contingent", f"the drone has not been heard for {now - heard:.0f} s: "
                                  "no telemetry nor grid report", None, None)
        if twin is None or not flight.extents:
            return None
        place = placement(flight, twin, now, self.cfg)
        if place.inside:
            watch.outside_since = None
            watch.inside_since = watch.inside_since or now
            if flight.state == "Nonconforming" and watch.made_nonconforming and \
                    now - watch.inside_since >= self.cfg.conforming_after_s:
                return "Activated", "back inside its volumes", twin, place
            return None
        watch.inside_since = None
        watch.outside_since = watch.outside_since or now
        if flight.state == "Activated" and now - watch.outside_since >= self.cfg.nonconforming_after_s:
            return "Nonconforming", f"the drone left its volumes: {place.why}", twin, place
        return None

    def unknown(self, now: float, twins: list[Twin], flying_drones: set[str]) -> list[UnknownDrone]:
        """Drone-class tracks that no flying flight accounts for."""
        out: list[UnknownDrone] = []
        seen: set[str] = set()
        for tw in twins:
            if tw.drone:
                if tw.drone in flying_drones:
                    continue
                why = f"registered drone {tw.drone} is heard flying with no Activated flight"
            elif tw.source == "rid":
                why = "a drone broadcasting Remote ID with no registered drone or flight"
            else:
                continue
            if tw.drone and tw.source == "telemetry" and math.hypot(tw.ve, tw.vn) < 1.0 and abs(tw.vu) < 0.5:
                continue  # its own telemetry, standing still: on the ground with its link agent up
            seen.add(tw.id)
            since = self.unknown_since.setdefault(tw.id, now)
            if now - since < self.cfg.unknown_after_s:
                continue
            if now - self.unknown_said.get(tw.id, -math.inf) < self.cfg.unknown_repeat_s:
                continue
            self.unknown_said[tw.id] = now
            out.append(UnknownDrone(t=now, track=tw.id, region=tw.region, lat=tw.lat, lon=tw.lon,
                                    alt_m=tw.alt_m, speed_ms=math.hypot(tw.ve, tw.vn), source=tw.source,
                                    reason=why, drone=tw.drone or "", callsign=tw.callsign))
        for ident in set(self.unknown_since) - seen:
            del self.unknown_since[ident]
            self.unknown_said.pop(ident, None)
        return out
