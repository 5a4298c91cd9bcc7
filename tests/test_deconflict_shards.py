"""Deconflict shards (services/deconflict/shards.py, services/common/shards.py): which drones a
shard commands, the halo it hears, and a drone handed from one shard to the other mid-manoeuvre
with its whole state and a higher epoch. The services' shells are called directly here (their
handler, cycle and replication, with the records one publishes delivered to the other); the
same over real processes is tests/test_deconflict_shards_live.py."""

from __future__ import annotations

import math
import time

import pytest

from services.common.config import Settings
from services.common.geodesy import region_of
from services.common.keys import Keys
from services.common.registry import RegistryView
from services.common.schemas import (
    Command,
    DroneInfo,
    DroneStateRecord,
    FlightInfo,
    Twin,
    TwinBatch,
    Waypoint,
    decode,
    encode,
)
from services.common.shards import Ownership, halo_regions, tile_corner
from services.deconflict.failover import decode_state, encode_state
from services.deconflict.policy import DroneState
from services.deconflict.service import Deconflict
from services.deconflict.shards import DroneOwnership, Wait, must_wait, take_epoch

TILE = 0.01
LAT = 47.405
WEST, EAST = region_of(LAT, 8.505, TILE), region_of(LAT, 8.515, TILE)


def test_tile_names_read_back_and_a_halo_is_the_ring_of_tiles_within_reach() -> None:
    assert (WEST, EAST) == ("n47p4e008p5", "n47p4e008p51")
    assert tile_corner("n47p4e008p51") == (47.4, 8.51) and tile_corner("s01p5w012p25") == (-1.5, -12.25)
    with pytest.raises(ValueError, match="not a region tile"):
        tile_corner("n47e008; drop")
    ring = halo_regions({WEST}, 500.0, TILE)
    assert EAST in ring and WEST not in ring and len(ring) == 8  # 500 m reaches only the neighbours
    assert len(halo_regions({WEST}, 1_500.0, TILE)) == 24  # a second ring: 1.1 km tiles
    assert halo_regions({"n47e008"}, 12_000.0, 1.0) == {
        region_of(47 + a, 8 + b) for a in (-1, 0, 1) for b in (-1, 0, 1)} - {"n47e008"}


def test_a_shard_keeps_of_a_neighbouring_region_only_what_its_halo_reaches() -> None:
    import numpy as np

    from services.common.shards import within_halo

    keep = within_halo(np.array([47.5, 47.5, 47.5, 48.05, 48.2, 47.5]), np.array([8.5, 9.1, 9.3, 8.5, 8.5, 7.95]),
                       {"n47e008"}, 12_000.0, 1.0)
    assert keep.tolist() == [True, True, False, True, False, True]  # 12 km: 0.16 deg of longitude here
    assert within_halo(np.array([10.0]), np.array([-179.95]), {"n10e179"}, 12_000.0, 1.0).tolist() == [True]
    d = shard([WEST])
    near = drone_twin(1000.0, 8.513)  # 225 m into the east tile: within the 500 m halo
    far = Twin(**{**{f: getattr(near, f) for f in near.__struct_fields__}, "id": "FAR", "lon": 8.519, "drone": None})
    d.handle(Keys().twin(EAST), encode(TwinBatch(t=1000.0, region=EAST, twins=[near, far])))
    assert [tw.id for tw in d.batches[EAST].twins] == ["EC1"]
    d.handle(Keys().twin("n48e009"), encode(TwinBatch(t=1000.0, region="n48e009", twins=[far])))
    assert "n48e009" not in d.batches, "a region beyond the halo is not kept at all"


def test_a_drone_changes_shard_once_it_has_held_the_new_region_and_not_before() -> None:
    own = DroneOwnership(Ownership(frozenset({WEST})), hold_s=1.0)
    assert own.update(0.0, {"d1": WEST}, {"d1"}) == ({"d1"}, set())  # first sight: at once
    # Along the border: to and fro every half second, never held a second: stays.
    for k in range(1, 8):
        assert own.update(k * 0.5, {"d1": EAST if k % 2 else WEST}, {"d1"}) == (set(), set())
    # In the east since 3.5 s: handed over a second later.
    assert own.update(4.4, {"d1": EAST}, {"d1"}) == (set(), set()) and own.mine == {"d1"}
    assert own.update(4.5, {"d1": EAST}, {"d1"}) == (set(), {"d1"}) and own.mine == set()
    # Not heard any more: it keeps its last region; unregistered: forgotten.
    assert own.update(6.0, {}, {"d1"}) == (set(), set()) and own.where["d1"][0] == EAST
    other = DroneOwnership(Ownership(frozenset(), shard=(1, 2)))
    assert other.own.owns("n47p4e008p51") == (not Ownership(frozenset(), shard=(0, 2)).owns("n47p4e008p51"))
    own.update(7.0, {"d2": WEST}, {"d2"})
    assert "d1" not in own.where and own.mine == {"d2"}
    assert own.update(8.0, {}, set()) == (set(), {"d2"})


def test_epochs_rise_over_every_owner_and_waits_are_bounded() -> None:
    assert take_epoch(100, None) == 100 and take_epoch(100, 200) == 201 and take_epoch(300, 200) == 300
    # d2 about to act on a pair with d1 (another shard's, the smaller id): waits for d1's owner
    # to publish after it first wanted to act; never d1 for d2; never past the bound.
    assert must_wait("d2", {"d1"}, {"d1": 9.9}, None, 10.0, 0.5)
    assert must_wait("d2", {"d1"}, {"d1": 9.9}, Wait(10.0, {"d1": 9.9}), 10.2, 0.5)
    assert not must_wait("d2", {"d1"}, {"d1": 10.1}, Wait(10.0, {"d1": 9.9}), 10.2, 0.5)
    assert not must_wait("d2", {"d1"}, {"d1": 9.9}, Wait(10.0, {"d1": 9.9}), 10.5, 0.5)
    # The partner's owner's clock ahead: a record already held (14.9) is no decision, however
    # late its stamp looks here; a newer one is. Behind: a newer record stamped before the wait
    # began (9.6) is not yet the decision; the bound still ends the wait.
    assert must_wait("d2", {"d1"}, {"d1": 14.9}, None, 10.0, 0.5)
    assert must_wait("d2", {"d1"}, {"d1": 14.9}, Wait(10.0, {"d1": 14.9}), 10.2, 0.5)
    assert not must_wait("d2", {"d1"}, {"d1": 15.1}, Wait(10.0, {"d1": 14.9}), 10.2, 0.5)
    assert must_wait("d2", {"d1"}, {"d1": 9.6}, Wait(10.0, {"d1": 9.4}), 10.2, 0.5)
    assert not must_wait("d2", {"d1"}, {"d1": 9.6}, Wait(10.0, {"d1": 9.4}), 10.5, 0.5)
    assert must_wait("d2", {"d1"}, {}, Wait(10.0, {}), 10.2, 0.5)  # no record yet: nothing decided
    assert not must_wait("d1", {"d2"}, {"d2": 0.0}, None, 10.0, 0.5)
    assert not must_wait("d2", {"d1"}, {"d1": 0.0}, None, 10.0, 0.0)


# -- two shards' shells --------------------------------------------------------------------
def shard(regions: list[str]) -> Deconflict:
    d = Deconflict(Settings(security={"command_secret": "s" * 32}, grid={"tile_deg": TILE},
                            deconflict={"regions": regions, "halo_m": 500.0, "handoff_hold_s": 1.0}))
    d.failover.started = 0.0
    return d


def drone_twin(t: float, lon: float) -> Twin:
    return Twin(t=t, id="EC1", lat=LAT, lon=lon, alt_m=100, ve=10, vn=0, vu=0, sigma_h_m=2, sigma_v_m=3,
                t_meas=t, source="telemetry", region=region_of(LAT, lon, TILE), drone="d1")


class Fabric:
    """What the two shells publish, delivered to both (as zenoh would)."""

    def __init__(self, *shells: Deconflict, skew: dict[int, float] | None = None) -> None:
        self.shells, self.keys, self.seen = shells, Keys(), []
        self.skew = skew or {}
        """Each shell's clock ahead of the fabric's by this much (its host's clock error)."""

    def put(self, key: str, payload: bytes) -> None:
        self.seen.append((key, payload))
        for d in self.shells:
            d.handle(key, payload)

    def twin(self, tw: Twin) -> None:
        self.put(self.keys.twin(tw.region), encode(TwinBatch(t=tw.t, region=tw.region, twins=[tw])))

    def step(self, registry: RegistryView, now: float) -> None:
        for k, d in enumerate(self.shells):
            mine = now + self.skew.get(k, 0.0)
            role, puts = d.role(mine)
            if role == "active":
                puts += d.cycle(registry, mine) + d.replicate(mine)
            for key, payload in puts:
                self.put(key, payload)


def test_a_drone_crossing_the_border_is_handed_over_with_its_state_and_a_higher_epoch() -> None:
    keys = Keys()
    registry = RegistryView(keys)
    registry.drones["d1"] = DroneInfo(id="d1", operator="o", transponder="EC1", registration="r1")
    registry.flights["f1"] = FlightInfo(id="f1", drone="d1", operator="o", speed_ms=10.0, route=[
        Waypoint(lat=LAT, lon=8.503, alt_m=100), Waypoint(lat=LAT, lon=8.53, alt_m=100)])
    a, b = shard([WEST]), shard([EAST])
    assert a.group != b.group and a.hears == sorted({WEST} | halo_regions({WEST}, 500.0, TILE))
    net = Fabric(a, b)
    t0 = 1_000_000.0
    lon_at = lambda t: 8.508 + (t - t0) * 10.0 / (111_320 * math.cos(math.radians(LAT)))  # noqa: E731
    # An intruder head-on from the east, closest 30 s on, the drone crossing the border at 15 s
    # (its twin flies straight on: no autopilot here, so the conflict stays).
    metres = 111_320 * math.cos(math.radians(LAT))

    def intruder(t: float) -> Twin:
        lon = 8.508 + (900.0 - 20.0 * (t - t0)) / metres
        return Twin(t=t, id="INTR", lat=LAT, lon=lon, alt_m=100, ve=-20, vn=0, vu=0, sigma_h_m=5, sigma_v_m=5,
                    t_meas=t, source="adsb", region=region_of(LAT, lon, TILE))

    def hear(t: float) -> None:
        tws = [drone_twin(t, lon_at(t)), intruder(t)]
        for region in {tw.region for tw in tws}:
            net.put(keys.twin(region), encode(TwinBatch(t=t, region=region, twins=[
                tw for tw in tws if tw.region == region])))

    hear(t0)
    net.step(registry, t0)
    assert "d1" in a.owner.mine and "d1" not in b.owner.mine
    a_epoch = a.drone_epoch["d1"]
    crossed = None
    t = t0
    while t < t0 + 40.0 and "d1" not in b.owner.mine:
        t += 0.2
        if crossed is None and drone_twin(t, lon_at(t)).region == EAST:
            crossed = t
        hear(t)
        net.step(registry, t)
        assert not ("d1" in a.owner.mine and "d1" in b.owner.mine), "two owners at once"
    assert crossed is not None and "d1" in b.owner.mine and "d1" not in a.states
    assert 1.0 <= t - crossed <= 1.0 + 0.2 + 1e-6, "handed over once it held the new region a second"
    got = b.states["d1"]
    last = decode_state(max((decode(p, DroneStateRecord) for k, p in net.seen if k == keys.drone_state("d1")
                             and decode(p, DroneStateRecord).instance == a.instance), key=lambda r: r.t).state)
    assert got.level == "manoeuvring" and got.manoeuvre_start is not None and got.plan is not None, got
    kept = ("manoeuvre_start", "reference_heading", "resume_waypoint", "side", "kind", "last_manoeuvre_t",
            "last_risk_t", "leg")
    assert {f: getattr(got, f) for f in kept} == {f: getattr(last, f) for f in kept}, "its last owner's state"
    assert b.drone_epoch["d1"] > a_epoch
    # Its new owner's records and heartbeats carry the new epoch; the old owner sends nothing more.
    b.next_status = 0.0
    before = len(net.seen)
    net.step(registry, t + 0.2)
    later = net.seen[before:]
    beats = [decode(p, Command) for k, p in later if k == keys.heartbeat("d1")]
    assert beats and all(c.epoch == b.drone_epoch["d1"] for c in beats)
    recs = [decode(p, DroneStateRecord) for k, p in net.seen if k == keys.drone_state("d1")]
    assert recs[-1].instance == b.instance and recs[-1].epoch == b.drone_epoch["d1"]
    assert not [r for r in recs if r.instance == a.instance and r.t > t - 0.2]


def test_an_owner_lets_a_drone_go_when_a_newer_epoch_of_another_instance_holds_it() -> None:
    registry = RegistryView(Keys())
    registry.drones["d1"] = DroneInfo(id="d1", operator="o", transponder="EC1", registration="r1")
    a = shard([WEST])
    net = Fabric(a)
    net.twin(drone_twin(1000.0, 8.505))
    net.step(registry, 1000.0)
    assert "d1" in a.owner.mine
    taker = DroneStateRecord(t=1000.1, drone="d1", instance="elsewhere", epoch=a.drone_epoch["d1"] + 1,
                             state=encode_state(DroneState(level="advisory")))
    older = DroneStateRecord(t=1000.2, drone="d1", instance="stale", epoch=a.drone_epoch["d1"] - 1,
                             state=encode_state(DroneState()))
    a.handle(Keys().drone_state("d1"), encode(older))
    assert "d1" in a.owner.mine, "an older epoch takes nothing"
    from services.common.auth import command_seq

    ahead = DroneStateRecord(t=1000.3, drone="d1", instance="liar", epoch=command_seq(time.time() + 3600),
                             state=encode_state(DroneState(level="advisory")))
    a.handle(Keys().drone_state("d1"), encode(ahead))
    assert "d1" in a.owner.mine and a.mirror["d1"].instance != "liar", "an epoch from the future is refused"
    a.handle(Keys().drone_state("d1"), encode(taker))
    assert "d1" not in a.owner.mine and "d1" not in a.states
    assert decode_state(a.mirror["d1"].state).level == "advisory"


@pytest.mark.parametrize("west_skew_s", [0.0, -0.3, 0.3])
def test_two_shards_in_the_same_cycle_the_second_waits_for_the_first_decision(west_skew_s: float) -> None:
    """d1 (west shard) and d2 (east shard) head-on across the border; the east shard runs first
    in each step, so it is about to decide before the west one has: d2 waits (not to the bound)
    for d1's published decision, then holds its route while d1 avoids: one decision for the pair,
    through the services' own wiring (published states and their stamps, services/deconflict/service.py).
    The same with the west host's clock 0.3 s behind or ahead (far worse than NTP leaves). With
    the stamps compared only with the owner's earlier stamp, 0.3 s behind took d1's next record,
    from before the west had seen the conflict, and d2 manoeuvred too. (Compared only with the
    east host's clock, as before, these cases pass: ahead, the west also predicts ahead and d1
    decides first; the unit test above holds the record-already-held case. Skew of a second
    or more moves each host's whole picture: the west then decides a second off.)"""
    keys = Keys()
    registry = RegistryView(keys)
    metres = 111_320 * math.cos(math.radians(LAT))
    for k, (drone, lon_a, lon_b) in enumerate((("d1", 8.503, 8.517), ("d2", 8.517, 8.503)), start=1):
        registry.drones[drone] = DroneInfo(id=drone, operator="o", transponder=f"EC{k}", registration=f"r{k}",
                                           max_speed_ms=15.0)
        registry.flights[f"f{k}"] = FlightInfo(id=f"f{k}", drone=drone, operator="o", speed_ms=10.0, route=[
            Waypoint(lat=LAT, lon=lon_a, alt_m=100), Waypoint(lat=LAT, lon=lon_b, alt_m=100)])
    west, east = shard([WEST]), shard([EAST])
    net = Fabric(east, west, skew={1: west_skew_s})  # the east shard steps first: it would decide first
    t0 = 2_000_000.0

    def hear(t: float) -> None:
        tws = []
        for k, (drone, lon0, ve) in enumerate((("d1", 8.505, 10.0), ("d2", 8.515, -10.0)), start=1):
            lon = lon0 + ve * (t - t0) / metres
            tws.append(Twin(t=t, id=f"EC{k}", lat=LAT, lon=lon, alt_m=100, ve=ve, vn=0, vu=0, sigma_h_m=2,
                            sigma_v_m=3, t_meas=t, source="telemetry", region=region_of(LAT, lon, TILE), drone=drone))
        for region in {tw.region for tw in tws}:
            net.put(keys.twin(region), encode(TwinBatch(t=t, region=region, twins=[tw for tw in tws
                                                                                    if tw.region == region])))

    waited, levels, t = [], set(), t0
    while t < t0 + 30.0 and west.states.get("d1", DroneState()).level != "manoeuvring":
        hear(t)
        net.step(registry, t)
        if east.waiting:
            waited.append(t - east.waiting["d2"].since)
        levels.add(east.states.get("d2", DroneState()).level)
        t += 0.2
    assert west.states["d1"].level == "manoeuvring", "d1 never decided"
    for _ in range(25):  # five seconds on: d2 has d1's plan and needs nothing
        hear(t)
        net.step(registry, t)
        levels.add(east.states.get("d2", DroneState()).level)
        t += 0.2
    # Without the wait (coord_wait_s 0) d2, stepped first, turns first and d1 later: both.
    assert "manoeuvring" not in levels, levels
    assert (waited or west_skew_s) and max(waited, default=0.0) < 0.5, waited  # only until d1's decision came
