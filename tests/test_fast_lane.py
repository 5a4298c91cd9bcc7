"""The fast lane: twins updated near a registered drone go out at once, and deconflict
cycles the drones near them at once, without waiting for the stagger slot."""

from __future__ import annotations

import queue
import time

import numpy as np
import pytest

from services.common.config import DeconflictConfig, Settings, TrackerConfig
from services.common.geodesy import destination
from services.common.keys import Keys
from services.common.registry import RegistryView
from services.common.schemas import (
    DecodeError,
    DroneInfo,
    FlightInfo,
    ObsBatch,
    Observation,
    Telemetry,
    Twin,
    TwinBatch,
    Waypoint,
    decode,
    encode,
)
from services.common.session import to_queue
from services.deconflict.cycle import cycle
from services.deconflict.policy import DroneState
from services.deconflict.service import Deconflict
from services.tracker.service import Tracker
from services.tracker.twins import TwinTable, nearest_first
from tests.stack import Stack

T = 1_000.0


def obs(ident: str, lat: float, lon: float, t: float = T) -> Observation:
    return Observation(t=t, id=ident, source="adsb", lat=lat, lon=lon, alt_m=600.0, gs_ms=20.0,
                       track_deg=270.0, stations=["s"], rx_t=t)


def test_near_drones_picks_only_twins_within_the_radius_of_a_registered_drone() -> None:
    table = TwinTable(TrackerConfig())
    table.register_drone("d1", "EC0001")
    table.observe_telemetry(Telemetry(t=T, drone="d1", lat=47.4, lon=8.5, alt_m=600.0, ve=8.0, vn=0.0, vu=0.0))
    near_lat, near_lon = destination(47.4, 8.5, 90.0, 2_000.0)
    far_lat, far_lon = destination(47.4, 8.5, 90.0, 5_000.0)
    table.observe_batch([obs("NEAR01", float(near_lat), float(near_lon)), obs("FAR001", float(far_lat), float(far_lon))])
    drone_ident = next(i for i in table.index if i != "NEAR01" and i != "FAR001")
    got = table.near_drones({"NEAR01", "FAR001", drone_ident, "UNKNOWN"}, 3_000.0, T + 0.1)
    assert [(region, list(cols.ids)) for region, cols in got.items()] == [("n47e008", ["NEAR01"])]
    assert table.near_drones({"NEAR01"}, 1_000.0, T + 0.1) == {}


def flight(drone: str, lat: float, lon: float) -> FlightInfo:
    end = destination(lat, lon, 90.0, 3_000.0)
    return FlightInfo(id=f"f-{drone}", drone=drone, operator="o", state="Activated", speed_ms=8.0,
                      route=[Waypoint(lat=lat, lon=lon, alt_m=600.0),
                             Waypoint(lat=float(end[0]), lon=float(end[1]), alt_m=600.0)])


def twin(ident: str, lat: float, lon: float, ve: float, t: float, drone: str | None = None) -> Twin:
    return Twin(t=t, id=ident, lat=lat, lon=lon, alt_m=600.0, ve=ve, vn=0.0, vu=0.0, sigma_h_m=3.0,
                sigma_v_m=3.0, t_meas=t, source="telemetry" if drone else "adsb", region="n47e008",
                drone=drone)


def test_a_fast_cycle_resolves_a_new_threat_of_a_quiet_drone_outside_its_stagger_slot() -> None:
    cfg = DeconflictConfig(resolve_hz=0.2)  # 25 slots: a quiet drone is looked at every 5 s
    drones = {"d1": DroneInfo(id="d1", operator="o", transponder="EC0001", max_speed_ms=15.0)}
    flights = {"d1": flight("d1", 47.4, 8.5)}
    ilat, ilon = destination(47.4, 8.5, 90.0, 700.0)  # head-on, conflict in ~23 s: not urgent
    twins = [twin("drone:d1", 47.4, 8.5, 8.0, T, "d1"), twin("INTR01", float(ilat), float(ilon), -20.0, T)]
    slotted = [bool(cycle({}, twins, drones, flights.get, cfg, T + k * 0.2)) for k in range(25)]
    assert 1 <= sum(slotted) < 5, slotted                    # stepped only on its slot(s)
    k = slotted.index(False)
    states: dict[str, DroneState] = {}
    [out] = cycle(states, twins, drones, flights.get, cfg, T + k * 0.2, stagger=False)
    assert out.responses and out.responses[0].type == "reposition" and "INTR01" in out.responses[0].reason


def test_deconflict_merges_newer_fast_lane_twins_and_finds_the_drones_near_them() -> None:
    settings = Settings(security={"command_secret": "s" * 32})
    d = Deconflict(settings)
    keys = Keys()
    d.handle(keys.twin("n47e008"), encode(TwinBatch(t=T, region="n47e008", twins=[
        twin("drone:d1", 47.4, 8.5, 8.0, T, "d1"), twin("INTR01", 47.4, 8.52, -20.0, T)])))
    d.handle(keys.twin_urgent("n47e008"), encode(TwinBatch(t=T + 0.05, region="n47e008", twins=[
        twin("INTR01", 47.4, 8.519, -20.0, T + 0.05)])))
    merged = {tw.id: tw for tw in d.twins(T + 0.1)}
    assert merged["INTR01"].t_meas == T + 0.05 and merged["drone:d1"].t_meas == T
    registry = RegistryView(keys)
    registry.drones["d1"] = DroneInfo(id="d1", operator="o", transponder="EC0001")
    d.shard_step(registry, list(merged.values()), T + 0.1)  # the drones it commands: here all
    assert d.near_urgent(registry, list(merged.values()), 3_000.0) == {"d1"}
    assert d.urgent_pending == []                        # each fast-lane twin looked at once
    # The next batch catches up: the overlay entry goes.
    d.handle(keys.twin("n47e008"), encode(TwinBatch(t=T + 0.2, region="n47e008", twins=[
        twin("drone:d1", 47.4, 8.5, 8.0, T + 0.2, "d1"), twin("INTR01", 47.4, 8.518, -20.0, T + 0.2)])))
    assert {tw.id: tw.t_meas for tw in d.twins(T + 0.3)}["INTR01"] == T + 0.2 and "INTR01" not in d.urgent


def test_nearest_first_takes_every_report_of_an_aircraft_near_a_drone_first_in_order() -> None:
    near_lat, near_lon = (float(v) for v in destination(47.4, 8.5, 90.0, 2_000.0))
    far_lat, far_lon = (float(v) for v in destination(47.4, 8.5, 90.0, 9_000.0))
    reports = [obs("FAR001", far_lat, far_lon, T), obs("NEAR01", far_lat, far_lon + 0.001, T),  # far now,
               obs("FAR002", far_lat, far_lon, T + 0.1), obs("NEAR01", near_lat, near_lon, T + 0.2)]  # near later
    near, rest = nearest_first(reports, np.array([47.4]), np.array([8.5]), 3_000.0)
    assert [(o.id, o.t) for o in near] == [("NEAR01", T), ("NEAR01", T + 0.2)]
    assert [o.id for o in rest] == ["FAR001", "FAR002"]
    assert nearest_first(reports, np.empty(0), np.empty(0), 3_000.0) == ([], reports)


def test_tracker_holds_queued_batches_and_sends_the_near_twins_through_the_fast_lane(stack: Stack) -> None:
    """A shard's held batches are fused together, the reports near a drone first and
    published at once on the fast lane (only those); a telemetry message that arrives after
    held batches is fused after them. A real router and sessions."""
    stack.start("router", "router")
    t0 = time.time()  # the shard predicts its twins to the clock
    settings = Settings(zenoh={"connect": [stack.endpoint]})
    tracker = Tracker(settings)
    tracker.table.register_drone("d1", "EC0001")
    tracker.handle(Keys().telemetry("d1"), encode(
        Telemetry(t=t0, drone="d1", lat=47.4, lon=8.5, alt_m=600.0, ve=8.0, vn=0.0, vu=0.0)))
    got: queue.Queue = queue.Queue()
    with stack.session() as pub, stack.session() as sub, \
            sub.declare_subscriber(Keys().twin_urgent(), to_queue(got)):
        time.sleep(0.5)
        tracker.session, tracker.was_active = pub, True
        far = [obs(f"F{i:05d}", 47.4 + 0.001 * (i % 50), 8.7 + 0.001 * (i // 50), t0 + 0.1) for i in range(1500)]
        near_lat, near_lon = (float(v) for v in destination(47.4, 8.5, 90.0, 1_500.0))
        keys = Keys()
        tracker.handle(keys.obs("n47e008"), encode(ObsBatch(t=t0 + 0.1, region="n47e008", obs=far[:1000])))
        tracker.handle(keys.obs("n47e008"), encode(ObsBatch(t=t0 + 0.1, region="n47e008", obs=[
            *far[1000:], obs("INTR01", near_lat, near_lon, t0 + 0.1)])))
        assert len(tracker.table) == 1 and tracker.pending_obs == 1501     # held, not fused yet
        assert tracker.pending_due()                                        # the inbox is empty
        tracker.handle(keys.telemetry("d1"), encode(            # flushes what was held first
            Telemetry(t=t0 + 0.2, drone="d1", lat=47.4, lon=8.5001, alt_m=600.0, ve=8.0, vn=0.0, vu=0.0)))
        assert len(tracker.table) == 1502 and tracker.pending == []
        _k, payload, _kind = got.get(timeout=5)
        assert [tw.id for tw in decode(payload, TwinBatch).twins] == ["INTR01"]
        with pytest.raises(queue.Empty):
            got.get(timeout=0.5)


def test_a_report_the_filter_refuses_costs_only_itself() -> None:
    """Held batches are fused together; should one report raise, the others are fused one
    by one and only that one is counted and dropped (the shard goes on)."""
    tracker = Tracker(Settings())
    fuse = tracker.table.observe_batch

    def refusing(group: list[Observation]) -> int:
        if any(o.id == "BAD001" for o in group):
            raise ValueError("refused")
        return fuse(group)

    tracker.table.observe_batch = refusing  # type: ignore[method-assign]
    keys = Keys()
    for ident in ("GOOD01", "BAD001", "GOOD02"):
        tracker.handle(keys.obs("n47e008"), encode(ObsBatch(t=T, region="n47e008", obs=[obs(ident, 47.4, 8.6)])))
    tracker.fuse_pending()
    assert set(tracker.table.index) == {"GOOD01", "GOOD02"} and tracker.pending == []


def test_a_batch_with_a_report_out_of_range_is_refused_whole_and_counted() -> None:
    """The schema bounds latitude, longitude and time: such a batch (ingest never makes one)
    is refused at decoding, naming the field, and the shard fuses nothing of it."""
    tracker = Tracker(Settings())
    bad = obs("BAD001", 47.4, 8.6)
    bad.lat = 95.0
    payload = encode(ObsBatch(t=T, region="n47e008", obs=[obs("GOOD01", 47.4, 8.6), bad]))
    with pytest.raises(DecodeError, match=r"obs\[1\]\.lat"):
        decode(payload, ObsBatch)
    tracker.handle(Keys().obs("n47e008"), payload)
    tracker.fuse_pending()
    assert tracker.pending == [] and len(tracker.table) == 0


def test_a_batch_that_waited_past_the_bound_is_shed_undecoded_and_counted() -> None:
    """A shard that fell behind skips the observation batches that waited in its inbox past
    ``tracker.queue_wait_s`` (by their arrival on this host, never by the sender's clock), and
    fuses the fresh ones: the next reports bring it back to now, a backlog would not. (The
    running shard's subscriber stamps arrivals, session.to_stamped_queue: every stack test's
    tracker takes its observations through it.)"""
    from services.tracker.service import SHED

    tracker = Tracker(Settings())
    keys = Keys()
    before = SHED._value.get()
    t0 = time.time()
    stale = encode(ObsBatch(t=t0, region="n47e008", obs=[obs("STALE1", 47.4, 8.6, t0)]))
    fresh = encode(ObsBatch(t=t0, region="n47e008", obs=[obs("FRESH1", 47.4, 8.7, t0)]))
    tracker.handle(keys.obs("n47e008"), stale, time.time() - 1.5)
    tracker.handle(keys.obs("n47e008"), fresh, time.time() - 0.2)
    tracker.handle(keys.obs("n47e008"), b"not even json", time.time() - 5.0)  # shed before decoding
    tracker.fuse_pending()
    assert set(tracker.table.index) == {"FRESH1"}
    assert SHED._value.get() - before == 2
    # Its twin batches say it is behind (deconflict then calls none of the region's drones
    # protected), for SHEDDING_HOLD_S after the last drop.
    from services.tracker.service import SHEDDING_HOLD_S

    tracker.started = time.time() - 60.0  # past the election's grace: the active publisher
    now = time.time()
    batches = [decode(p, TwinBatch) for k, p in tracker.cycle(now) if k == keys.twin("n47e008")]
    assert [b.shedding for b in batches] == [True] and [tw.id for tw in batches[0].twins] == ["FRESH1"]
    later = [decode(p, TwinBatch) for k, p in tracker.cycle(now + SHEDDING_HOLD_S + 0.1)
             if k == keys.twin("n47e008")]
    assert [b.shedding for b in later] == [False]
