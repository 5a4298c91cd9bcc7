"""The protection chain: every link judged, each break named, lapses alerted once (pure)."""

from __future__ import annotations

from dataclasses import replace

from services.common.config import DeconflictConfig
from services.common.schemas import LinkState, StationStatus, Surveillance, Tracking, Twin
from services.common.shards import Ownership, regions_near, shard_of
from services.deconflict.protection import (
    ChainLimits,
    ClockWatch,
    CommandPath,
    Coverage,
    FeedWatch,
    ProtectionWatch,
    RegionWatch,
    chain_breaks,
    silent_deconflict,
    unheard_transponder,
)

NOW = 1000.0
LIMITS = ChainLimits.of(DeconflictConfig())


def twin(t_meas: float = NOW - 0.2, lat: float = 47.4, lon: float = 8.5) -> Twin:
    return Twin(t=NOW, id="EC1", lat=lat, lon=lon, alt_m=600, ve=10, vn=0, vu=0, sigma_h_m=2,
                sigma_v_m=3, t_meas=t_meas, source="telemetry", region="n47e008", drone="d1")


def ingest(received: float = NOW - 0.3, healthy: bool = True, lat: float | None = 47.4,
           lon: float | None = 8.5, range_m: float = 20_000.0, everywhere: bool = False
           ) -> tuple[float, Surveillance]:
    st = StationStatus(id="s1", healthy=healthy, reason="" if healthy else "silent for 9.0 s",
                       lat=lat, lon=lon, range_m=range_m, everywhere=everywhere)
    return received, Surveillance(t=received, instance="i1", stations=[st])


def link(received: float = NOW - 0.5, connected: bool = True, position_ok: bool = True,
         problem: str = "") -> tuple[float, LinkState]:
    return received, LinkState(t=received, drone="d1", connected=connected, heartbeat_age_s=0.4,
                               position_ok=position_ok, position_problem=problem)


def breaks(**kw) -> list[str]:
    args = dict(twin=twin(), tracker_rx=NOW - 0.2, surveillance=[ingest()], link_token=True,
                link=link(), path=CommandPath())
    args.update(kw)
    args["surveillance"] = Coverage(NOW, args["surveillance"], LIMITS.surveillance_max_age_s)
    return chain_breaks(NOW, LIMITS, **args)


def test_a_whole_chain_is_protected() -> None:
    assert breaks() == []


def test_each_broken_link_is_named() -> None:
    assert breaks(surveillance=[ingest(received=NOW - 2.0)]) == ["ingest silent for 2.0 s"]
    assert breaks(surveillance=[]) == ["no ingest has ever reported"]
    assert breaks(surveillance=[ingest(healthy=False)]) == [
        "no healthy station covers the drone: s1 silent for 9.0 s"]
    assert breaks(surveillance=[ingest(lat=46.0, lon=7.0)]) == ["no station covers the drone's position"]
    # A station without position or range covers nothing, unless configured to hear everywhere.
    assert breaks(surveillance=[ingest(lat=None, lon=None)]) == ["no station covers the drone's position"]
    assert breaks(surveillance=[ingest(range_m=0.0)]) == ["no station covers the drone's position"]
    assert breaks(surveillance=[ingest(lat=None, lon=None, everywhere=True)]) == []
    assert breaks(tracker_rx=NOW - 2.5) == ["tracker of region n47e008 silent for 2.5 s"]
    assert breaks(tracker_rx=None) == ["no tracker for region n47e008"]
    # A fresh batch from a shard that is dropping observations does not make the chain whole.
    assert breaks(tracker_shedding=True) == ["tracker of region n47e008 behind (dropping observations)"]
    assert breaks(twin=twin(t_meas=NOW - 3.0)) == ["no fresh twin of the drone (3.0 s old)"]
    assert breaks(link_token=False) == ["no command link (link agent gone)"]
    assert breaks(link=link(received=NOW - 4.0)) == ["link agent silent for 4.0 s"]
    assert breaks(link=link(connected=False)) == ["autopilot not heard (heartbeat age 0.4 s)"]
    assert breaks(link=link(position_ok=False, problem="lat 0, lon 0: no position fix yet")) == [
        "no valid position: lat 0, lon 0: no position fix yet"]
    assert breaks(twin=None) == ["no twin of the drone"]


def tracker_status(received: float = NOW - 0.2, regions: tuple[str, ...] = ("*",), shard: str = "",
                   shedding: bool = False, group: str = "all") -> tuple[float, Tracking, Ownership]:
    st = Tracking(t=received, instance="t1", group=group, regions=list(regions), shard=shard,
                  shedding=shedding)
    return received, st, Ownership.of(st.regions, st.shard)


def test_every_region_within_reach_of_the_drone_must_be_tracked_not_only_its_own() -> None:
    """A drone 5 km south of its tile's northern edge (traffic from n48e008 reaches it within
    the lookahead): it is protected only while a live shard says it tracks n48e008, an empty
    region whose batches could not say so; one deep inside its tile needs only its own."""
    edge = twin(lat=47.955)
    near = regions_near(edge.lat, edge.lon, DeconflictConfig().halo_m, 1.0)
    assert near == ["n47e008", "n48e008"]
    assert regions_near(47.5, 8.5, DeconflictConfig().halo_m, 1.0) == ["n47e008"]

    def at_edge(*tracking) -> list[str]:
        watch = RegionWatch(NOW, list(tracking), LIMITS.tracker_max_age_s)
        return breaks(twin=edge, surveillance=[ingest(lat=47.955)], near=near, regions=watch)

    assert at_edge() == ["no tracker for region n48e008"]
    assert at_edge(tracker_status()) == []
    assert at_edge(tracker_status(received=NOW - 2.5)) == ["tracker of region n48e008 silent for 2.5 s"]
    assert at_edge(tracker_status(shedding=True)) == ["tracker of region n48e008 behind (dropping observations)"]
    # By name: a shard of the drone's own region only does not track the one beside it.
    assert at_edge(tracker_status(regions=("n47e008",), group="n47e008")) == ["no tracker for region n48e008"]
    assert at_edge(tracker_status(regions=("n47e008",), group="n47e008"),
                   tracker_status(regions=("n48e008",), group="n48e008")) == []
    # By hash: the shard that n48e008 hashes to, not the other.
    k = shard_of("n48e008", 2)
    assert at_edge(tracker_status(shard=f"{1 - k}/2", regions=())) == ["no tracker for region n48e008"]
    assert at_edge(tracker_status(shard=f"{k}/2", regions=())) == []
    # Two shards say they own it (a misconfiguration): one dropping observations is enough to break it.
    assert at_edge(tracker_status(), tracker_status(shedding=True, group="other")) == [
        "tracker of region n48e008 behind (dropping observations)"]
    # The drone's own region is judged by its batch, as before, not by a status.
    assert breaks(near=["n47e008"], regions=RegionWatch(NOW, [], 1.0)) == []


def test_regions_are_tracked_everywhere_only_by_a_live_whole_set_of_shards_and_a_gap_is_said_once() -> None:
    """The fast path (nothing listed per drone) holds only while every region has a live owner
    that is not shedding; a dead hash shard of small tiles is one cause naming a few regions."""
    def watch(*tracking) -> RegionWatch:
        return RegionWatch(NOW, list(tracking), LIMITS.tracker_max_age_s)

    assert watch(tracker_status()).everywhere
    assert not watch(tracker_status(received=NOW - 2.0)).everywhere
    assert not watch(tracker_status(), tracker_status(shedding=True, group="b")).everywhere
    halves = [tracker_status(shard=f"{k}/2", regions=(), group=f"shard-{k}-of-2") for k in range(2)]
    assert watch(*halves).everywhere and not watch(halves[0]).everywhere
    assert not watch(tracker_status(regions=("n47e008", "n48e008"), group="named")).everywhere
    # Shard 1 of 2 is dead: among 0.01-degree tiles within 20 km, about half are its own.
    dead = tracker_status(received=NOW - 2.5, shard="1/2", regions=(), group="shard-1-of-2")
    near = regions_near(47.4, 8.5, 20_000.0, 0.01)
    w = watch(halves[0], dead)
    lost = w.untracked(near)
    assert lost == {r for r in near if shard_of(r, 2) == 1} and 0.4 < len(lost) / len(near) < 0.6
    (cause,) = w.causes(near)
    first = sorted(lost, key=near.index)[:3]
    assert cause == f"tracker of regions {', '.join(first)} and {len(lost) - 3} more silent for 2.5 s"


def sent(received: float, published: dict[str, float], instance: str = "i1") -> tuple[float, Surveillance]:
    """An ingest status received at ``received`` saying what it had sent, and when (its clock:
    100 s behind ours, so a rule that mixed clocks would fail)."""
    return received, Surveillance(t=received - 100, instance=instance, stations=[],
                                  published={r: t - 100 for r, t in published.items()})


def fed_status(received: float, heard: dict[str, float], regions: tuple[str, ...] = ("*",), shard: str = "",
               group: str = "all", instance: str = "i1") -> tuple[float, Tracking, Ownership]:
    """A tracker status received at ``received``, with the newest batch ``t`` it took per region."""
    st = Tracking(t=received, instance="t1", group=group, regions=list(regions), shard=shard,
                  heard={instance: {r: t - 100 for r, t in heard.items()}} if heard else {})
    return received, st, Ownership.of(st.regions, st.shard)


def test_a_tracker_that_runs_but_is_not_fed_is_said_and_one_fed_now_and_then_is_not() -> None:
    """Ingest said at NOW - 1.6 (received) that it had sent to n47e008 at NOW - 1.7; a tracker
    status received a second or more after that must hold it. The cut shard's twins of the
    traffic age out, its batches stay fresh: only this says its sky is empty."""
    history = {"i1": [sent(NOW - 2.1, {"n47e008": NOW - 2.2}), sent(NOW - 1.6, {"n47e008": NOW - 1.7}),
                      sent(NOW - 0.1, {"n47e008": NOW - 0.2})]}

    def feeds(*tracking, sent_by=history) -> FeedWatch:
        return FeedWatch(NOW, sent_by, list(tracking), LIMITS.surveillance_max_age_s, LIMITS.tracker_max_age_s)

    # Fed: it took the batch of NOW - 1.7 (the one received well before its status), even
    # though ingest has sent a newer one since that it may not have had yet.
    assert feeds(fed_status(NOW - 0.2, {"n47e008": NOW - 1.7})).starved == {}
    assert breaks(feeds=feeds(fed_status(NOW - 0.2, {"n47e008": NOW - 1.7}))) == []
    # Not fed: its newest is from NOW - 4.0, or it has taken nothing of this ingest's at all.
    assert breaks(feeds=feeds(fed_status(NOW - 0.2, {"n47e008": NOW - 4.0}))) == [
        "tracker of region n47e008 not fed: it lacks the last 2.3 s of ingest i1's observations"]
    assert breaks(feeds=feeds(fed_status(NOW - 0.2, {}))) == [
        "tracker of region n47e008 not fed: it has taken none of ingest i1's observations"]
    # What another ingest instance sent there does not feed it with this one's.
    assert feeds(fed_status(NOW - 0.2, {"n47e008": NOW - 0.2}, instance="i2")).starved == {
        "n47e008": ("i1", None)}
    # A status too soon after every ingest status to be held to one: not judged yet.
    assert feeds(fed_status(NOW - 0.2, {}), sent_by={"i1": history["i1"][2:]}).starved == {}
    # Traffic now and then: the region's last batch, 8 s ago, is what it must have taken.
    sparse = {"i1": [sent(NOW - 1.5, {"n47e008": NOW - 8.0}), sent(NOW - 0.1, {"n47e008": NOW - 8.0})]}
    assert feeds(fed_status(NOW - 0.2, {"n47e008": NOW - 8.0}), sent_by=sparse).starved == {}
    # A dead ingest asks nothing (its silence is surveillance's cause); nor is a region judged
    # that no live shard owns (that is RegionWatch's), or a stale shard's status.
    dead = {"i1": [(rx - 2.0, s) for rx, s in history["i1"]]}
    assert feeds(fed_status(NOW - 0.2, {}), sent_by=dead).starved == {}
    assert feeds(fed_status(NOW - 0.2, {}, regions=("n46e008",), group="n46e008")).starved == {}
    assert feeds(fed_status(NOW - 1.5, {})).starved == {}
    # Two shards own it (their batches are merged): fed while either is.
    assert feeds(fed_status(NOW - 0.2, {}), fed_status(NOW - 0.2, {"n47e008": NOW - 1.7}, group="b")).starved == {}
    # By hash: the shard that owns the region is the one held to it.
    k = shard_of("n47e008", 2)
    assert feeds(fed_status(NOW - 0.2, {}, regions=(), shard=f"{1 - k}/2")).starved == {}
    assert feeds(fed_status(NOW - 0.2, {}, regions=(), shard=f"{k}/2")).starved == {"n47e008": ("i1", None)}


def test_a_starved_region_within_reach_is_a_cause_and_many_are_said_in_one() -> None:
    """The drone's own region and those within its reach count; one far away does not. Small
    tiles starved by one ingest are one cause naming a few."""
    near = regions_near(47.4, 8.5, 20_000.0, 0.01)
    far = "n40e001"
    put = {r: NOW - 1.7 for r in [*near[:40], far]}
    w = FeedWatch(NOW, {"i1": [sent(NOW - 1.3, put)]}, [fed_status(NOW - 0.2, {r: NOW - 3.0 for r in put})],
                  LIMITS.surveillance_max_age_s, LIMITS.tracker_max_age_s)
    assert set(w.starved) == set(put)
    (cause,) = w.causes(near)
    assert cause == (f"tracker of regions {', '.join(near[:3])} and 37 more not fed: it lacks the last "
                     "1.3 s of ingest i1's observations")
    assert w.causes(["n47e008"]) == [] and len(w.causes([far])) == 1


def test_a_senders_clock_is_its_least_lag_over_the_window_ahead_or_behind() -> None:
    """Arrival minus stamp: the least over 10 s is the clock's offset plus the quickest
    delivery, so one message held up says nothing, and one stamped ahead says a clock ahead."""
    w = ClockWatch(0.25)
    for k in range(20):  # 5 Hz, delivered in 5-400 ms: the least is 5 ms
        w.heard("link agent of d1", NOW + k * 0.2, NOW + k * 0.2 + (0.4 if k % 3 else 0.005))
    assert abs(w.lag("link agent of d1", NOW + 4.0) - 0.005) < 1e-9 and w.cause("link agent of d1", NOW + 4.0) == ""
    # Its clock jumps 2 s ahead: every message after is stamped in our future.
    w.heard("link agent of d1", NOW + 6.0, NOW + 4.01)
    assert w.cause("link agent of d1", NOW + 4.1) == "link agent of d1: its clock 2.0 s ahead of deconflict's"
    # Behind by 1.5 s, every message: its stamps cannot be trusted either.
    for k in range(10):
        w.heard("tracker of region n47e008", NOW + k * 0.2 - 1.5, NOW + k * 0.2 + 0.01)
    assert w.cause("tracker of region n47e008", NOW + 2.0) == (
        "tracker of region n47e008: its stamps 1.5 s behind deconflict's clock (its clock behind, or every "
        "message that late)")
    # Put right: once the window holds only agreeing messages, it agrees again; a sender
    # silent for the window asks nothing.
    for k in range(60):
        w.heard("link agent of d1", NOW + 5 + k * 0.2, NOW + 5 + k * 0.2 + 0.01)
    assert w.cause("link agent of d1", NOW + 16.8) == ""
    assert w.lag("tracker of region n47e008", NOW + 30.0) is None
    assert w.cause("never heard", NOW) == ""


def test_only_a_station_said_to_hear_everywhere_does_and_one_healthy_station_is_enough() -> None:
    assert breaks(surveillance=[ingest(lat=None, lon=None, range_m=0.0, everywhere=True)]) == []
    assert breaks(surveillance=[ingest(lat=None, lon=None, range_m=0.0)]) == [
        "no station covers the drone's position"]
    bad, good = ingest(healthy=False), ingest()
    assert breaks(surveillance=[bad, good]) == []


def test_the_airspace_around_the_drone_must_be_heard_not_only_its_position() -> None:
    """A drone 18 km east of a 20 km station: its position is heard, the airspace 2-5 km
    beyond it is not. Traffic from there would be heard only when it is close, so it is not
    protected unless another healthy station hears it; a dead one there is named."""
    from services.common.geodesy import destination

    margin = LIMITS.coverage_margin_m
    assert margin == 5_000.0
    lat, lon = (float(v) for v in destination(47.4, 8.5, 90.0, 18_000.0))
    drone = twin(lat=lat, lon=lon)

    def station(ident: str, s_lat: float, s_lon: float, healthy: bool = True) -> StationStatus:
        return StationStatus(id=ident, healthy=healthy, reason="" if healthy else "silent for 9.0 s",
                             lat=s_lat, lon=s_lon, range_m=20_000.0)

    def at_edge(*stations: StationStatus) -> list[str]:
        return breaks(twin=drone, surveillance=[(NOW - 0.3, Surveillance(t=NOW, instance="i1",
                                                                           stations=list(stations)))])

    west = station("s1", 47.4, 8.5)
    assert at_edge(west) == ["no healthy station hears the airspace 5.0 km east of the drone "
                             "(no station covers it)"]
    e_lat, e_lon = (float(v) for v in destination(47.4, 8.5, 90.0, 36_000.0))
    assert at_edge(west, station("s2", e_lat, e_lon)) == []  # the two discs together hear it all
    assert at_edge(west, station("s2", e_lat, e_lon, healthy=False)) == [
        "no healthy station hears the airspace 5.0 km east of the drone: s2 silent for 9.0 s"]
    # Deep inside one station's range: the common case, heard all round.
    assert breaks(twin=twin(), surveillance=[(NOW - 0.3, Surveillance(t=NOW, instance="i1", stations=[west]))]) == []
    # A margin of 0 asks for the position only, as before.
    heard = Coverage(NOW, [(NOW - 0.3, Surveillance(t=NOW, instance="i1", stations=[west]))],
                     LIMITS.surveillance_max_age_s)
    assert chain_breaks(NOW, replace(LIMITS, coverage_margin_m=0.0), drone, NOW - 0.2, heard, True, link(),
                        CommandPath()) == []


def test_the_command_path_breaks_on_an_unanswered_or_refused_command() -> None:
    path = CommandPath()
    path.sent("c1", NOW - 4.0)
    assert breaks(path=path) == ["command path: a command unanswered for 4.0 s"]
    path.answered("c1", "replayed", NOW - 3.5)
    assert breaks(path=path) == ["command path: last command replayed"]
    path.sent("c2", NOW - 1.0)
    path.answered("c2", "accepted", NOW - 0.5)
    assert breaks(path=path) == []
    path.sent("c3", NOW - 0.4)
    path.answered("c3", "denied", NOW)  # the autopilot answered: the path works
    assert breaks(path=path) == []
    path.answered("forged", "future", NOW)  # someone else's refused command: the gate works
    assert breaks(path=path) == []


def test_the_heartbeat_echo_proves_the_path_and_lets_a_lost_command_go() -> None:
    path = CommandPath()
    path.beat(NOW - 5.0)
    assert breaks(path=path) == ["command path: the link agent echoes no heartbeat"]
    path.echoed(NOW - 3.0)
    assert breaks(path=path) == ["command path: the link agent echoed no heartbeat for 3.0 s"]
    path.echoed(NOW - 0.5)
    assert breaks(path=path) == []
    path.sent("lost", NOW - 2.5)  # sent before the agent heard anything: no answer will come
    assert breaks(path=path) == ["command path: a command unanswered for 2.5 s"]
    path.echoed(NOW)  # ... but a heartbeat sent after its deadline came back: the path works
    assert breaks(path=path) == [] and path.lost == 0  # judging the path changes nothing
    assert path.prune(LIMITS.ack_deadline_s) == 1 and path.lost == 1 and not path.unanswered
    assert breaks(path=path) == []


def test_a_drone_never_protected_is_not_alerted_and_a_lapse_is_alerted_once_then_restored() -> None:
    w = ProtectionWatch(after_s=1.0)
    assert w.update(0.0, {"d1": ["no twin of the drone"]}) == []  # on the ground, never protected
    assert w.causes == {"d1": "no twin of the drone"}
    assert w.update(1.0, {"d1": []}) == [] and w.now_protected == {"d1"}
    assert w.update(1.5, {"d1": ["ingest silent for 1.6 s"]}) == []   # 0.5 s: not yet
    [ev] = w.update(2.1, {"d1": ["ingest silent for 2.2 s", "no command link (link agent gone)"]})
    assert ev.level == "unprotected"
    assert ev.reason == "ingest silent for 2.2 s; no command link (link agent gone): not protected"
    assert w.update(2.5, {"d1": ["ingest silent for 2.6 s"]}) == []   # said once
    [ev] = w.update(4.0, {"d1": []})
    assert ev.level == "protected" and ev.previous == "unprotected" and "after 3.0 s" in ev.reason


def test_a_landed_flight_is_forgotten() -> None:
    w = ProtectionWatch(after_s=0.5)
    w.update(0.0, {"d1": [], "d2": []})
    events = w.update(1.0, {"d1": ["no fresh twin of the drone (1.6 s old)"], "d2": []})
    assert [(e.drone, e.level) for e in events] == [("d1", "unprotected")]
    assert w.update(2.0, {"d2": []}) == []  # d1's flight ended: no restore, no alert
    assert "d1" not in w.last_protected and "d1" not in w.lapsed


def test_the_api_watchdog_finds_drones_no_deconflict_judges() -> None:
    seen = {"d1": NOW - 0.5, "d2": NOW - 1.6}
    assert silent_deconflict(NOW, {"d1", "d2", "d3"}, seen, 1.25) == {"d2", "d3"}


def shell(route: list[tuple[float, float]], speed_ms: float = 10.0):
    """A deconflict service's shell with one registered drone ``d1`` on a flight along ``route``
    (no fabric: its handler and cycle are called directly), its registry, and the keys."""
    from services.common.config import Settings
    from services.common.keys import Keys
    from services.common.registry import RegistryView
    from services.common.schemas import DroneInfo, FlightInfo, Waypoint
    from services.deconflict.service import Deconflict

    keys = Keys()
    d = Deconflict(Settings(security={"command_secret": "s" * 32}))
    registry = RegistryView(keys)
    registry.drones["d1"] = DroneInfo(id="d1", operator="o", transponder="EC1", registration="r1")
    registry.flights["f1"] = FlightInfo(id="f1", drone="d1", operator="o", speed_ms=speed_ms,
                                        route=[Waypoint(lat=a, lon=b, alt_m=600) for a, b in route])
    return d, registry, keys


def test_deconflict_judges_the_chain_from_what_it_hears_and_heartbeats_say_so() -> None:
    """The service's shell around the chain (no fabric: its handler and cycle called directly):
    statuses name the causes, every flying drone gets a signed heartbeat saying whether it is
    protected, and a link state or ack published under another drone's key is not believed."""
    import time as clock

    from services.common.auth import drone_key, verify
    from services.common.schemas import Command, CommandAck, Protection, TwinBatch, decode, encode
    from services.deconflict.service import LINK_UP

    d, registry, keys = shell([(47.4, 8.5), (47.4, 8.51)])
    now = clock.time()

    def hear(t: float) -> None:
        tw = twin(t_meas=t - 0.1)
        d.handle(keys.twin("n47e008"), encode(TwinBatch(t=t, region="n47e008", twins=[tw])))
        _rx, status = ingest(received=t)
        d.handle(keys.surveillance("i1"), encode(status))
        d.handle(keys.link("d1"), encode(link(received=t)[1]))

    hear(now)
    d.handle(keys.alive("link", "d1"), LINK_UP)
    d.next_status = 0.0
    d.shard_step(registry, d.twins(now), now)  # the drones it commands (its cycle does this first)
    puts = dict(d.protection(registry, now, d.twins(now)))
    status = decode(puts[keys.protection(d.instance)], Protection)
    assert status.protected == ["d1"] and status.causes == {}
    beat = decode(puts[keys.heartbeat("d1")], Command)
    assert beat.type == "heartbeat" and beat.protected and verify(beat, drone_key("s" * 32, "d1", "r1"))
    # A link state for d1 published under d2's key, and an ack likewise: neither believed.
    d.handle(keys.link("d2"), encode(link(connected=False)[1]))
    d.handle(keys.cmd_ack("d2"), encode(CommandAck(t=now, id="x", drone="d1", result="timeout")))
    assert d.link_states["d1"][1].connected and "d2" not in d.link_states
    # The region's tracker says it is dropping observations: its fresh batch does not protect.
    d.handle(keys.twin("n47e008"), encode(TwinBatch(t=now, region="n47e008", twins=[twin(t_meas=now - 0.1)],
                                                    shedding=True)))
    d.next_status = 0.0
    status = decode(dict(d.protection(registry, now, d.twins(now)))[keys.protection(d.instance)], Protection)
    assert status.protected == [] and "behind (dropping observations)" in status.causes["d1"], status
    hear(now)
    # Its own last cycle overran the budget (a shard short of CPU): its answers come too late.
    d.cycle_took_s = 0.8
    d.next_status = 0.0
    status = decode(dict(d.protection(registry, now, d.twins(now)))[keys.protection(d.instance)], Protection)
    assert status.causes["d1"] == "deconfliction behind: its last cycle took 0.8 s (budget 0.5 s)", status
    d.cycle_took_s = 0.05
    d.next_status = 0.0
    status = decode(dict(d.protection(registry, now, d.twins(now)))[keys.protection(d.instance)], Protection)
    assert status.protected == ["d1"], status
    # The link agent goes: unprotected, said once with the cause, and the heartbeat says so.
    d.links.discard("d1")
    d.next_status = 0.0
    puts = d.protection(registry, now + 0.5, d.twins(now + 0.5))
    alert = next(p for k, p in puts if "/alert/" in k)
    assert b'"level":"unprotected"' in alert and b"no command link" in alert
    beat = decode(dict(puts)[keys.heartbeat("d1")], Command)
    assert not beat.protected


def test_deconflict_hears_which_regions_trackers_track_and_refuses_a_status_under_another_groups_key() -> None:
    """The service's shell, no fabric: a drone near the edge of its tile is unprotected until a
    tracker's status covers the tile beside it; a status published under another group's key,
    or naming a shard that is not ``k/n``, is not believed; the gauge counts the gap."""
    import time as clock

    from services.common.schemas import Protection, TwinBatch, decode, encode
    from services.deconflict.service import LINK_UP, UNTRACKED

    d, registry, keys = shell([(47.955, 8.5), (47.955, 8.51)])
    now = clock.time()
    d.handle(keys.twin("n47e008"), encode(TwinBatch(t=now, region="n47e008", twins=[twin(t_meas=now - 0.1,
                                                                                      lat=47.955)])))
    d.handle(keys.surveillance("i1"), encode(ingest(received=now, lat=47.955)[1]))
    d.handle(keys.link("d1"), encode(link(received=now)[1]))
    d.handle(keys.alive("link", "d1"), LINK_UP)
    d.shard_step(registry, d.twins(now), now)

    def judged() -> Protection:
        d.next_status = 0.0
        puts = dict(d.protection(registry, now, d.twins(now)))
        return decode(puts[keys.protection(d.instance)], Protection)

    status = judged()
    assert status.protected == [] and status.causes["d1"] == "no tracker for region n48e008", status
    assert UNTRACKED._value.get() == 2  # neither its own tile nor the one beside it has said so
    lie = Tracking(t=now, instance="t9", group="all", regions=["*"])
    d.handle(keys.tracking("n46e008"), encode(lie))
    d.handle(keys.tracking("all"), encode(Tracking(t=now, instance="t9", group="all", regions=[], shard="2/1")))
    assert d.tracking == {} and judged().protected == []
    d.handle(keys.tracking("all"), encode(lie))
    assert judged().protected == ["d1"] and UNTRACKED._value.get() == 0
    d.handle(keys.tracking("all"), encode(Tracking(t=now, instance="t9", group="all", regions=["*"],
                                                   shedding=True)))
    assert "tracker of region n48e008 behind (dropping observations)" in judged().causes["d1"]


def test_deconflict_holds_each_tracker_status_to_what_ingest_had_said_well_before_it(caplog) -> None:
    """The service's shell, no fabric: ingest said (its status received 1.2 s ago) that it had
    sent to the drone's region; the tracker's status now has not taken it: unprotected, the
    gauge counts the region, the log says it once; fed again, protected and said so."""
    import logging
    import time as clock

    import msgspec

    from services.common.schemas import Protection, TwinBatch, decode, encode
    from services.deconflict.service import LINK_UP, UNFED

    d, registry, keys = shell([(47.4, 8.5), (47.4, 8.51)])
    now = clock.time()
    d.handle(keys.twin("n47e008"), encode(TwinBatch(t=now, region="n47e008", twins=[twin(t_meas=now - 0.1)])))
    d.handle(keys.link("d1"), encode(link(received=now)[1]))
    d.handle(keys.alive("link", "d1"), LINK_UP)
    d.shard_step(registry, d.twins(now), now)
    _rx, status = ingest(received=now)
    d.handle(keys.surveillance("i1"), encode(msgspec.structs.replace(status, published={"n47e008": now - 80.0})))
    d.sent["i1"][-1] = (now - 1.2, d.sent["i1"][-1][1])  # it came 1.2 s ago (one of its status periods back)

    def judged(took: float | None) -> Protection:
        heard = {} if took is None else {"i1": {"n47e008": took}}
        d.handle(keys.tracking("all"), encode(Tracking(t=now, instance="t1", group="all", regions=["*"],
                                                       heard=heard)))
        d.next_status = 0.0
        return decode(dict(d.protection(registry, now, d.twins(now)))[keys.protection(d.instance)], Protection)

    assert judged(now - 80.0).protected == ["d1"] and UNFED._value.get() == 0
    with caplog.at_level(logging.INFO, logger="dacm.deconflict"):
        status = judged(now - 83.0)
        assert status.causes["d1"] == ("tracker of region n47e008 not fed: it lacks the last 3.0 s of "
                                       "ingest i1's observations"), status
        assert judged(None).causes["d1"] == "tracker of region n47e008 not fed: it has taken none of ingest i1's observations"
        assert UNFED._value.get() == 1
        assert judged(now - 79.0).protected == ["d1"] and UNFED._value.get() == 0
    said = [r.getMessage() for r in caplog.records if "fed" in r.getMessage()]
    assert len([m for m in said if "tracker not fed" in m]) == 1 and len([m for m in said if "fed again" in m]) == 1, said


def test_deconflict_judges_the_clocks_of_what_it_hears() -> None:
    """The service's shell, no fabric: the link agent's state stamped 2 s in our future (its
    clock ahead: the drone's telemetry carries it) leaves the drone unprotected, naming it;
    likewise the region's tracker, and an ingest; agreeing clocks, protected."""
    import time as clock

    import msgspec

    from services.common.schemas import Protection, TwinBatch, decode, encode
    from services.deconflict.service import LINK_UP

    d, registry, keys = shell([(47.4, 8.5), (47.4, 8.51)])
    now = clock.time()

    def judged(link_ahead: float = 0.0, tracker_ahead: float = 0.0, ingest_ahead: float = 0.0) -> Protection:
        d.clocks.lags.clear()
        t = clock.time()
        d.handle(keys.twin("n47e008"), encode(TwinBatch(t=t + tracker_ahead, region="n47e008",
                                                        twins=[twin(t_meas=t - 0.1)])))
        d.handle(keys.surveillance("i1"), encode(msgspec.structs.replace(ingest(received=t)[1], t=t + ingest_ahead)))
        d.handle(keys.link("d1"), encode(link(received=t + link_ahead)[1]))
        d.next_status = 0.0
        return decode(dict(d.protection(registry, now, d.twins(now)))[keys.protection(d.instance)], Protection)

    d.handle(keys.alive("link", "d1"), LINK_UP)
    d.shard_step(registry, d.twins(now), now)
    assert judged().protected == ["d1"]
    assert judged(link_ahead=2.0).causes["d1"] == "link agent of d1: its clock 2.0 s ahead of deconflict's"
    assert judged(tracker_ahead=1.0).causes["d1"] == "tracker of region n47e008: its clock 1.0 s ahead of deconflict's"
    assert judged(ingest_ahead=-3.0).causes["d1"].startswith("ingest i1: its stamps 3.0 s behind")
    assert judged().protected == ["d1"]
    # A dead ingest's clock stamps nothing: only the live ones are held to it.
    d.clocks.heard("ingest i0", now - 5.0, now - 2.0)
    d.surveillance["i0"] = (now - 2.0, d.surveillance["i1"][1])
    d.next_status = 0.0
    status = decode(dict(d.protection(registry, now, d.twins(now)))[keys.protection(d.instance)], Protection)
    assert not any("ingest i0" in c for c in status.causes.values()), status


def test_a_drone_crossing_into_the_next_region_keeps_its_twin_between_the_two_regions_batches() -> None:
    """The tracker publishes both regions' batches in one cycle, but a cycle of ours may run
    between them: the twin the first batch dropped is held until the second has it (it had
    no twin of the drone that cycle, and said it unprotected: the flaky alert of the sharded
    test), and no longer than DEPARTED_HOLD_S once no batch has it."""
    import time as clock

    from services.common.schemas import TwinBatch, encode
    from services.deconflict.service import DEPARTED_HOLD_S

    d, _registry, keys = shell([(47.4, 8.5), (47.4, 8.51)])
    now = clock.time()
    west, east = twin(t_meas=now - 0.1), twin(t_meas=now + 0.1, lon=9.01)
    d.handle(keys.twin("n47e008"), encode(TwinBatch(t=now, region="n47e008", twins=[west])))
    d.handle(keys.twin("n47e009"), encode(TwinBatch(t=now, region="n47e009", twins=[])))
    # The next tracker cycle: the west batch without it has come, the east one with it not yet.
    d.handle(keys.twin("n47e008"), encode(TwinBatch(t=now + 0.2, region="n47e008", twins=[])))
    assert [tw.id for tw in d.twins(now + 0.2)] == ["EC1"]
    d.handle(keys.twin("n47e009"), encode(TwinBatch(t=now + 0.2, region="n47e009", twins=[east])))
    assert [tw.lon for tw in d.twins(now + 0.2)] == [9.01] and d.departed == {}
    # Gone from every batch: held DEPARTED_HOLD_S, then no more.
    d.handle(keys.twin("n47e009"), encode(TwinBatch(t=now + 0.4, region="n47e009", twins=[])))
    assert [tw.id for tw in d.twins(now + 0.4)] == ["EC1"]
    left, tw = d.departed["EC1"]
    d.departed["EC1"] = (left - DEPARTED_HOLD_S - 0.01, tw)
    assert d.twins(now + 0.4) == [] and d.departed == {}
    # An instance that runs no cycle (a standby) keeps no more than DEPARTED_KEPT of them.
    from services.deconflict.service import DEPARTED_KEPT

    d.departed = {f"X{k}": (left - 10.0, tw) for k in range(DEPARTED_KEPT + 1)}
    d.handle(keys.twin("n47e009"), encode(TwinBatch(t=now + 0.6, region="n47e009", twins=[east])))
    d.handle(keys.twin("n47e009"), encode(TwinBatch(t=now + 0.8, region="n47e009", twins=[])))
    assert list(d.departed) == ["EC1"]


def test_a_drone_on_the_ground_is_neither_protected_nor_avoided_with_and_a_lost_mission_is_flown_by_repositions() -> None:
    """Deconflict's shell, no fabric: a drone its link agent says is on the ground is listed
    ``on_ground`` (not protected, no alert) and still heartbeaten; a resume to a drone whose
    autopilot has no mission becomes a reposition to the route point, the next point follows
    once one is reached, and the mission is resumed once the agent says it is back."""
    import time as clock

    import msgspec

    from services.common.schemas import Command, Protection, TwinBatch, decode, encode
    from services.deconflict.policy import Response
    from services.deconflict.service import LINK_UP

    d, registry, keys = shell([(47.4, 8.5), (47.4, 8.51), (47.41, 8.51)], speed_ms=7.0)
    d.clocks = ClockWatch(10.0)  # its time is simulated: stamps seconds apart, all handled at once
    now = clock.time()

    def hear(t: float, lat: float = 47.4, lon: float = 8.5, ve: float = 10.0, **state) -> None:
        tw = msgspec.structs.replace(twin(t - 0.1, lat, lon), ve=ve)
        d.handle(keys.twin("n47e008"), encode(TwinBatch(t=t, region="n47e008", twins=[tw])))
        d.handle(keys.surveillance("i1"), encode(ingest(received=t)[1]))
        base = link(received=t)[1]
        d.handle(keys.link("d1"), encode(LinkState(**{**{f: getattr(base, f) for f in LinkState.__struct_fields__},
                                                      **state})))

    d.handle(keys.alive("link", "d1"), LINK_UP)
    hear(now, airborne=False, ve=0.0)
    d.next_status = 0.0
    puts = d.cycle(registry, now)
    status = decode(dict(puts)[keys.protection(d.instance)], Protection)
    assert status.on_ground == ["d1"] and status.protected == [] and status.unprotected == []
    assert decode(dict(puts)[keys.heartbeat("d1")], Command).protected  # its chain is whole
    assert not any("/alert/" in k or "/cmd/" in k for k, _ in puts)
    # An agent that says "on the ground" of a drone the grid sees moving is not believed: it is
    # judged as flying (here protected), not taken out of the judgement.
    hear(now + 0.5, airborne=False, ve=10.0)
    d.next_status = 0.0
    status = decode(dict(d.cycle(registry, now + 0.5))[keys.protection(d.instance)], Protection)
    assert status.on_ground == [] and status.protected == ["d1"]
    # Flying, with no mission on its autopilot: a resume goes out as a reposition.
    hear(now + 1, airborne=True, mission="failed", mission_detail="refused: MAV_MISSION_NO_SPACE")
    resp = d._by_reposition(registry.drones["d1"], registry.active_flight("d1"),
                            Response("resume", waypoint=1, reason="back on the route"))
    assert (resp.type, resp.lat, resp.lon, resp.speed_ms) == ("reposition", 47.4, 8.51, 7.0)
    assert "no mission" in resp.reason
    hear(now + 2, lat=47.4, lon=8.51, airborne=True, mission="failed")
    cmds = [decode(p, Command) for k, p in d.follow_routes(registry, d.twins(now + 2), now + 2)]
    assert [(c.type, c.lat, c.lon) for c in cmds] == [("reposition", 47.41, 8.51)]
    # The mission is back: the drone is handed to it at the point it was flying to.
    hear(now + 3, lat=47.405, lon=8.51, airborne=True, mission="ok")
    cmds = [decode(p, Command) for k, p in d.follow_routes(registry, d.twins(now + 3), now + 3)]
    assert [(c.type, c.waypoint) for c in cmds] == [("resume", 2)] and not d.following


def test_the_traffic_operators_protection_stream_groups_by_region_and_unprotected_wins() -> None:
    from api.bridge import protection_by_region
    from services.common.schemas import Protection

    a = Protection(t=NOW, instance="a", protected=["d1", "d2"], unprotected=[], on_ground=["d4"])
    b = Protection(t=NOW, instance="b", protected=["d1"], unprotected=["d2"], causes={"d2": "ingest silent for 1.6 s"})
    stale = Protection(t=NOW - 10, instance="c", protected=[], unprotected=["d1"], causes={"d1": "old news"})
    out = protection_by_region(NOW, [(NOW - 0.4, a), (NOW - 0.2, b), (NOW - 5.0, stale)],
                               {"d1": "n47e008", "d2": "n47e008", "d4": "n46e007"})
    assert out["n47e008"]["protected"] == ["d1"]  # the stale instance's word is no longer heard
    assert out["n47e008"]["unprotected"] == {"d2": "ingest silent for 1.6 s"}  # any live instance's no
    assert out["n46e007"]["on_ground"] == ["d4"] and set(out) == {"n47e008", "n46e007"}
    assert protection_by_region(NOW, [(NOW - 3.0, a)], {}) == {}


def test_the_api_drops_a_drones_guidance_bands_once_it_is_said_not_protected(tmp_path) -> None:
    """Bands say which ways are free: the api serves them (REST, streams, frames) only while the
    drone is judged protected; a status naming it unprotected, or the api's own watchdog
    alerting it, drops them at once instead of 2 s later."""
    from api.bridge import Bridge
    from services.common.config import Settings
    from services.common.schemas import Protection

    bridge = Bridge(Settings(), None, None)
    bridge.bands = {"d1": {"t": NOW}, "d2": {"t": NOW}, "d3": {"t": NOW}}
    bridge.note_status(Protection(t=NOW, instance="i1", protected=["d1"], unprotected=["d2"],
                                  on_ground=["d3"]), NOW)
    assert set(bridge.bands) == {"d1"} and bridge.verdicts == {"d1": "protected", "d2": "unprotected",
                                                              "d3": "on_ground"}
    bridge._put_alert = lambda alert: None  # what the alert goes on to (zenoh, the store) is not under test
    bridge._watchdog_alert("d1", {"route": []}, "unprotected", "protected", "no deconflict has judged it")
    assert bridge.bands == {}


def judged_whole(d, registry, keys, at: float):
    """The shell's protection status at ``at`` for d1 with every other link of its chain whole
    (its region's twins, a live ingest, a fresh link state): what is left to judge is the rest."""
    from services.common.schemas import Protection, TwinBatch, decode, encode

    d.handle(keys.twin("n47e008"), encode(TwinBatch(t=at, region="n47e008", twins=[twin(t_meas=at - 0.1)])))
    d.handle(keys.surveillance("i1"), encode(ingest(received=at)[1]))
    d.handle(keys.link("d1"), encode(link(received=at)[1]))
    d.next_status = 0.0
    return decode(dict(d.protection(registry, at, d.twins(at)))[keys.protection(d.instance)], Protection)


def test_a_drone_whose_own_transponder_the_grid_stopped_hearing_is_said() -> None:
    assert unheard_transponder(NOW, "EC1", None, 15.0) == ""  # never heard, and no time flying known
    assert unheard_transponder(NOW, "EC1", None, 15.0, NOW - 14.9) == ""  # never heard yet: just took off
    assert unheard_transponder(NOW, "EC1", None, 15.0, NOW - 20.0) == (
        "the grid has never heard the drone's own transponder EC1 in 20.0 s of flight "
        "(no station over it hears it, or its transponder is off)")
    assert unheard_transponder(NOW, "", None, 15.0, NOW - 60.0) == ""  # registered without one
    assert unheard_transponder(NOW, "EC1", None, 0.0, NOW - 60.0) == ""  # not judged
    assert unheard_transponder(NOW, "EC1", NOW - 14.9, 15.0) == ""
    assert unheard_transponder(NOW, "EC1", NOW - 16.0, 15.0) == (
        "the grid has not heard the drone's own transponder EC1 for 16.0 s "
        "(the stations over it deaf, or its transponder off)")
    assert unheard_transponder(NOW, "", NOW - 60.0, 15.0) == ""  # registered without one
    assert unheard_transponder(NOW, "EC1", NOW - 60.0, 0.0) == ""  # not judged


def test_deconflict_holds_a_flying_drone_to_the_grid_hearing_its_own_transponder() -> None:
    """The service's shell, no fabric: the tracker's synchronisation reports of d1's transponder
    arrive, then stop: unprotected once ``transponder_silent_s`` has passed, naming it; a report
    under another drone's key, or of another transponder than the registered one, does not count;
    heard again, protected."""
    import time as clock

    from services.common.schemas import SyncOffset, encode
    from services.deconflict.service import LINK_UP

    d, registry, keys = shell([(47.4, 8.5), (47.4, 8.51)])
    now = clock.time()
    silent = d.settings.deconflict.transponder_silent_s

    def offset(drone: str = "d1", transponder: str = "EC1") -> bytes:
        return encode(SyncOffset(t=now, drone=drone, transponder=transponder, east_m=1.0, north_m=0.0, up_m=0.0,
                                 horizontal_m=1.0, smoothed_east_m=1.0, smoothed_north_m=0.0, smoothed_up_m=0.0,
                                 grid_delay_s=0.5, samples=3))

    def judged(at: float):
        return judged_whole(d, registry, keys, at)

    d.handle(keys.alive("link", "d1"), LINK_UP)
    d.shard_step(registry, d.twins(now), now)
    assert judged(now).protected == ["d1"]  # never heard, just seen flying: nothing to say yet
    d.flying_since["d1"] -= silent + 1.0  # flying that long and never heard
    cause = judged(clock.time()).causes["d1"]
    assert cause.startswith("the grid has never heard the drone's own transponder EC1 in 16."), cause
    d.handle(keys.sync("d1"), offset())
    assert judged(clock.time()).protected == ["d1"]
    d.transponder_heard["d1"]["EC1"] -= silent + 1.0
    cause = judged(clock.time()).causes["d1"]
    assert cause.startswith("the grid has not heard the drone's own transponder EC1 for 16."), cause
    d.handle(keys.sync("d1"), offset(drone="d2"))  # under d1's key but of d2: not believed
    d.handle(keys.sync("d1"), offset(transponder="EC9"))  # another device than d1's own
    assert "transponder" in judged(clock.time()).causes["d1"]
    d.handle(keys.sync("d1"), offset())
    assert judged(clock.time()).protected == ["d1"]


def test_a_new_instance_takes_the_heard_transponder_from_the_published_state_and_times_its_silence() -> None:
    """A cold restart (or a standby, or another shard) learns from a drone's published state that
    the grid had heard its transponder: with no report of it since, it is unprotected once
    ``transponder_silent_s`` has passed from the record's arrival at the latest, not taken for a
    drone never heard; a record listing none leaves it to the never-heard rule, timed from when
    this instance first saw it flying; the active publishes what it heard."""
    import time as clock

    from services.common.schemas import DroneStateRecord, decode, encode
    from services.deconflict.failover import encode_state
    from services.deconflict.policy import DroneState
    from services.deconflict.service import LINK_UP

    d, registry, keys = shell([(47.4, 8.5), (47.4, 8.51)])
    now = clock.time()
    silent = d.settings.deconflict.transponder_silent_s

    def judged(at: float):
        return judged_whole(d, registry, keys, at)

    def record(heard: list[str]) -> bytes:
        return encode(DroneStateRecord(t=now, drone="d1", instance="old", epoch=1,
                                       state=encode_state(DroneState()), heard=heard))

    d.handle(keys.alive("link", "d1"), LINK_UP)
    d.handle(keys.drone_state("d1"), record([]))
    d.shard_step(registry, d.twins(now), now)
    assert "d1" not in d.transponder_heard and judged(clock.time()).protected == ["d1"]  # never heard, just seen
    d.handle(keys.drone_state("d1"), record(["EC1"]))
    learnt = d.transponder_heard["d1"]["EC1"]
    assert now <= learnt <= clock.time()  # timed from the record's arrival
    d.transponder_heard["d1"]["EC1"] = clock.time() - silent + 0.5
    assert judged(clock.time()).protected == ["d1"]
    d.transponder_heard["d1"]["EC1"] = clock.time() - silent - 1.0
    cause = judged(clock.time()).causes["d1"]
    assert cause.startswith("the grid has not heard the drone's own transponder EC1 for 16."), cause
    d.handle(keys.drone_state("d1"), record(["EC1"]))  # known here already: its time stands
    assert "transponder" in judged(clock.time()).causes["d1"]
    d.states["d1"] = DroneState()
    d.next_full = 0.0
    [(_key, rec)] = [(k, v) for k, v in d.replicate(now) if k == keys.drone_state("d1")]
    assert decode(rec, DroneStateRecord).heard == ["EC1"]
