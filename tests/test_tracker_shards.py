"""Tracker shards as real processes: failover under load, and handoff at a region border."""

from __future__ import annotations

import queue
import signal
import socket
import threading
import time

import numpy as np
import pytest

from services.common.geodesy import KT, destination
from services.common.keys import Keys
from services.common.schemas import TwinBatch, decode
from services.ingest.parse import format_record
from tests.stack import Stack


class Fleet(threading.Thread):
    """Straight-flying aircraft reported over UDP at 1 Hz (bounded: stops with the test)."""

    def __init__(self, port: int, n: int, lat0: float, lon0: float, spread_deg: float,
                 speed_ms: float = 150.0, track: float | None = None, seconds: float = 60.0) -> None:
        super().__init__(daemon=True)
        rng = np.random.default_rng(2)
        self.port = port
        self.start_lat = lat0 + rng.uniform(0, spread_deg, n)
        self.start_lon = lon0 + rng.uniform(0, spread_deg, n)
        self.tracks = np.full(n, track) if track is not None else rng.uniform(0, 360, n)
        self.speed = speed_ms
        self.ids = [f"F{i:05X}" for i in range(n)]
        self.stop = threading.Event()
        self.seconds = seconds
        self.sent = 0

    def run(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t0 = time.time()
        while not self.stop.is_set() and time.time() - t0 < self.seconds:
            now = time.time()
            lat, lon = destination(self.start_lat, self.start_lon, self.tracks, self.speed * (now - t0))
            lines = [format_record(now, ident, "ADB", la, lo, 20000, tr, self.speed / KT, ident)
                     for ident, la, lo, tr in zip(self.ids, lat, lon, self.tracks, strict=True)]
            for i in range(0, len(lines), 50):
                sock.sendto("\n".join(lines[i:i + 50]).encode(), ("127.0.0.1", self.port))
            self.sent += len(lines)
            self.stop.wait(max(0.0, 1.0 - (time.time() - now)))
        sock.close()


def subscribe_timed(session, key: str) -> tuple[queue.Queue, object]:
    """Twin batches with their arrival time."""
    q: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(
        key, lambda sample: q.put_nowait((time.time(), sample.payload.to_bytes())))
    return q, sub


def batches(q: queue.Queue) -> list[tuple[float, TwinBatch]]:
    out = []
    while True:
        try:
            arrived, payload = q.get_nowait()
        except queue.Empty:
            return out
        out.append((arrived, decode(payload, TwinBatch)))


@pytest.mark.timeout(120)
def test_standby_takes_over_within_2s_of_a_sigkill_under_load(stack: Stack) -> None:
    stack.start("router", "router")
    stack.start("ingest", "ingest")
    stack.start("active", "tracker", "--regions", "n47e008")
    time.sleep(1.0)
    stack.start("standby", "tracker", "--regions", "n47e008")
    session = stack.session()
    q, sub = subscribe_timed(session, Keys().twin("n47e008"))
    fleet = Fleet(stack.udp_port, 2000, 47.3, 8.3, 0.4, seconds=40)
    fleet.start()
    try:
        deadline = time.time() + 20
        while time.time() < deadline and "became active" not in stack.log("active"):
            time.sleep(0.2)
        time.sleep(6.0)
        before = batches(q)
        assert before, "no twins before the kill"
        last_ids = {tw.id: tw.updates for tw in before[-1][1].twins}
        assert len(last_ids) == 2000
        assert "became active" not in stack.log("standby")  # a standby until the kill
        t_kill = time.time()
        stack.stop("active", signal.SIGKILL)
        time.sleep(5.0)
        after = batches(q)
    finally:
        fleet.stop.set()
        fleet.join()
        sub.undeclare()
    assert after, "no twins after the kill"
    first_after = after[0][0]
    gap = first_after - max(before[-1][0], t_kill)
    print(f"\nfailover gap after SIGKILL: {gap:.3f} s; {len(last_ids)} twins; "
          f"{fleet.sent} reports sent")
    assert gap < 2.0
    gaps = np.diff([t for t, _ in after])
    assert gaps.max() < 1.0  # and they keep flowing at the publish rate
    twins_after = {tw.id: tw.updates for tw in after[-1][1].twins}
    assert set(twins_after) >= set(last_ids)  # no track lost
    assert all(twins_after[i] >= n for i, n in last_ids.items())  # none restarted cold
    assert "became active" in stack.log("standby")


@pytest.mark.timeout(90)
def test_a_twin_crossing_into_another_shards_region_keeps_its_state(stack: Stack) -> None:
    stack.start("router", "router")
    stack.start("ingest", "ingest")
    stack.start("west", "tracker", "--regions", "n47e008")
    stack.start("east", "tracker", "--regions", "n47e009")
    session = stack.session()
    west_q, s1 = subscribe_timed(session, Keys().twin("n47e008"))
    east_q, s2 = subscribe_timed(session, Keys().twin("n47e009"))
    time.sleep(1.5)
    # Eastbound at 300 m/s, 2.4 km west of 9 E: it crosses after ~8 s.
    lat, lon = destination(47.5, 9.0, 270.0, 2400.0)
    fleet = Fleet(stack.udp_port, 1, float(lat), float(lon), 0.0, speed_ms=300.0, track=90.0,
                  seconds=16)
    fleet.start()
    fleet.join()
    time.sleep(0.5)
    west = [b for _t, b in batches(west_q) if b.twins]
    east = [b for _t, b in batches(east_q) if b.twins]
    s1.undeclare()
    s2.undeclare()
    assert west and east
    last_west = west[-1].twins[0]
    first_east = east[0].twins[0]
    print("\nwest updates:", [b.twins[0].updates for b in west][-5:],
          "east updates:", [b.twins[0].updates for b in east][:8])
    assert last_west.id == first_east.id == "F00000"
    # Continued, not restarted: the handed-over state (a cold twin would have 1 update).
    assert first_east.updates >= last_west.updates >= 5
    assert first_east.sigma_h_m < 10.0
    assert abs(first_east.ve - 300.0) < 5.0


def test_one_publish_per_period_even_after_a_late_cycle() -> None:
    """A late cycle used to leave the next slot at 'now': two batches 1 ms apart."""
    from services.common.runtime import next_slot as next_publish_after

    assert next_publish_after(10.0, 0.2, 10.05) == 10.2  # on time: one period on
    late = next_publish_after(10.0, 0.2, 10.5)  # the cycle ran 0.5 s late
    assert late == 10.7  # a full period from now, not at once
    slots, t, scheduled = [], 10.0, 10.0
    for cost in (0.01, 0.6, 0.01, 0.01, 0.3, 0.01):  # publish times with some slow cycles
        t = max(t, scheduled) + cost
        slots.append(t)
        scheduled = next_publish_after(scheduled, 0.2, t)
    gaps = [b - a for a, b in zip(slots, slots[1:], strict=False)]
    assert min(gaps) >= 0.2 - 1e-9, gaps


def test_the_active_shard_says_what_it_tracks_each_cycle_and_a_standby_says_nothing() -> None:
    """Its batches cannot say it of a region without twins; a standby speaking would keep a
    frozen active's regions looking tracked."""
    from services.common.config import Settings
    from services.common.schemas import Tracking
    from services.tracker.service import Tracker

    tracker = Tracker(Settings(tracker={"shard": "1/2"}))
    tracker.started = 0.0
    key = Keys().tracking("shard-1-of-2")
    puts = dict(tracker.cycle(100.0))
    status = decode(puts[key], Tracking)
    assert (status.group, status.shard, status.regions, status.shedding, status.twins) == (
        "shard-1-of-2", "1/2", [], False, 0)
    tracker.shed_t = 99.5  # it dropped observation batches half a second ago
    assert decode(dict(tracker.cycle(100.0))[key], Tracking).shedding
    tracker.election.join("0")  # an older member of the group: this one stands by
    assert key not in dict(tracker.cycle(100.2))
    named = Tracker(Settings(tracker={"regions": ["n47e009", "n47e008"]}))
    named.started = 0.0
    status = decode(dict(named.cycle(100.0))[Keys().tracking("n47e008+n47e009")], Tracking)
    assert (status.regions, status.shard) == (["n47e008", "n47e009"], "")


def test_the_status_says_what_was_taken_from_each_ingest_by_its_clock_and_lets_old_entries_go() -> None:
    """Deconflict holds this against what ingest says it sent (FeedWatch): only batches taken
    count (not another shard's region, not a backlog shed undecoded), the newest per region."""
    from services.common.config import Settings
    from services.common.schemas import HEARD_KEPT_S, ObsBatch, Observation, encode
    from services.tracker.service import Tracker

    keys = Keys()
    tracker = Tracker(Settings(tracker={"regions": ["n47e008"]}))
    ob = Observation(t=40.0, id="4B1A2F", source="adsb", lat=47.5, lon=8.5, alt_m=900, gs_ms=60,
                     track_deg=0)

    def put(t: float, region: str = "n47e008", instance: str = "i1", arrived: float | None = None) -> None:
        tracker.handle(keys.obs(region), encode(ObsBatch(t=t, region=region, obs=[ob], instance=instance)),
                       arrived)

    put(50.0)
    put(49.0)  # an older batch arriving late lowers nothing
    put(51.0, region="n46e007")  # not this shard's
    put(52.0, instance="i2")
    put(60.0, arrived=time.time() - 5.0)  # waited past queue_wait_s: shed undecoded, not taken
    now = time.time()
    assert tracker.status(now).heard == {"i1": {"n47e008": 50.0}, "i2": {"n47e008": 52.0}}
    assert tracker.heard_lately(now + HEARD_KEPT_S + 1.0) == {}  # ingest instances silent that long


def test_a_region_traffic_has_left_is_never_read_not_fed() -> None:
    """Ingest's last batch to a region stays in its statuses for FEED_KEPT_S; deconflict holds a
    tracker status to an ingest status received a second or more before it. So the tracker must
    list that batch longer: with equal spans, every region traffic left read "not fed" for about a
    second, ten seconds after (seen in a suite run). Walked over 15 s at the statuses' rates."""
    from services.common.config import DeconflictConfig, Settings
    from services.common.schemas import (
        FEED_KEPT_S,
        HEARD_KEPT_S,
        ObsBatch,
        Observation,
        Surveillance,
        encode,
    )
    from services.common.shards import Ownership
    from services.deconflict.protection import FeedWatch
    from services.tracker.service import Tracker

    assert FEED_KEPT_S + 2 * DeconflictConfig().tracker_max_age_s < HEARD_KEPT_S
    keys = Keys()
    tracker = Tracker(Settings())
    ob = Observation(t=40.0, id="4B1A2F", source="adsb", lat=47.5, lon=8.5, alt_m=900, gs_ms=60, track_deg=0)
    sent = time.time()  # ingest's last batch there: the aircraft left the region
    tracker.handle(keys.obs("n47e008"), encode(ObsBatch(t=sent, region="n47e008", obs=[ob], instance="i1")))
    reports, starved = [], []
    for k in range(int(15 / 0.05)):
        t = sent + k * 0.05
        if k % 5 == 0:  # ingest, four times a second: the region listed while within FEED_KEPT_S
            reports.append((t, Surveillance(t=t, instance="i1", stations=[],
                                            published={"n47e008": sent} if t - sent <= FEED_KEPT_S else {})))
        status = (t, tracker.status(t), Ownership.of(["*"], ""))
        watch = FeedWatch(t, {"i1": reports}, [status], 1.5, DeconflictConfig().tracker_max_age_s)
        if watch.starved:
            starved.append(round(t - sent, 2))
    assert starved == [], starved


def test_telemetry_stamped_ahead_of_the_trackers_clock_is_refused_and_counted() -> None:
    """A link agent whose clock is ahead: its telemetry would look fresh when old and put the
    drone behind itself on its track; refused (``future``), as ingest refuses a station's."""
    from services.common.config import Settings
    from services.common.schemas import Telemetry, encode
    from services.tracker.service import REJECTED, Tracker

    keys = Keys()
    tracker = Tracker(Settings())
    before = REJECTED.labels("future")._value.get()

    def tel(t: float) -> bytes:
        return encode(Telemetry(t=t, drone="d1", lat=47.4, lon=8.5, alt_m=600, ve=10, vn=0, vu=0))

    tracker.handle(keys.telemetry("d1"), tel(time.time() + 2.0))
    assert "drone:d1" not in tracker.table.index and REJECTED.labels("future")._value.get() == before + 1
    tracker.handle(keys.telemetry("d1"), tel(time.time() + 0.2))  # within the tolerance
    assert "drone:d1" in tracker.table.index


def test_telemetry_under_another_drones_key_is_refused_and_each_refusal_said_once(caplog) -> None:
    """A link agent's certificate lets it publish under its own drone's key only; the payload
    could still name another drone (a stolen certificate, a bug) and move that drone's twin:
    refused (``wrong_key``), as deconflict refuses a link state so. Five a second of either
    refusal are counted each and logged once, and once more when telemetry is taken again."""
    import logging

    from services.common.config import Settings
    from services.common.schemas import Telemetry, encode
    from services.tracker.service import REJECTED, Tracker

    keys = Keys()
    tracker = Tracker(Settings())
    before = REJECTED.labels("wrong_key")._value.get()

    def tel(drone: str, ahead: float = 0.0) -> bytes:
        return encode(Telemetry(t=time.time() + ahead, drone=drone, lat=47.4, lon=8.5, alt_m=600, ve=10, vn=0, vu=0))

    with caplog.at_level(logging.INFO, logger="dacm.tracker"):
        for _ in range(5):
            tracker.handle(keys.telemetry("d1"), tel("d2"))
        assert "drone:d2" not in tracker.table.index and "drone:d1" not in tracker.table.index
        assert REJECTED.labels("wrong_key")._value.get() == before + 5
        for _ in range(3):
            tracker.handle(keys.telemetry("d1"), tel("d1", ahead=2.0))
        tracker.handle(keys.telemetry("d1"), tel("d1"))
        assert "drone:d1" in tracker.table.index
    said = [r.getMessage() for r in caplog.records if "telemetry" in r.getMessage()]
    assert len([m for m in said if "telemetry refused" in m]) == 2, said  # wrong key once, ahead once
    assert len([m for m in said if "telemetry taken again" in m]) == 1, said
