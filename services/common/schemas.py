"""Message schemas of every zenoh payload, and their one encoding.

JSON through msgspec: typed, validated on decode, readable from any language
and fast (a few microseconds per record). Every message carries the schema
version ``v`` and its source time ``t`` in epoch seconds (UTC); units are SI
(metres, m/s) with degrees for lat, lon, heading and track.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, TypeVar

import msgspec

from services.common.geodesy import EARTH_RADIUS_M

SCHEMA_VERSION = 1

SourceKind = Literal["adsb", "mlat", "ec", "telemetry", "other", "rid"]
"""``rid``: a drone's own broadcast Remote ID (ASTM F3411, EU 2019/945 direct remote
identification), as a station's ``RID`` receiver hears it: a drone-class track by what it is."""
Level = Literal["clear", "advisory", "manoeuvring", "probable", "imminent", "returning"]
CommandType = Literal["reposition", "altitude", "speed", "hold", "resume", "return_to_start", "rtl", "arm",
                      "takeoff", "land", "heartbeat"]
"""``takeoff``: arm and climb to ``alt_m`` (AMSL), then fly the route from ``waypoint`` (if >= 0);
``land``: land where the drone is (ArduPlane: its mission's landing sequence).
``return_to_start``: back to where the avoidance began (a ground-based mission's return),
carried out like a reposition to ``lat``, ``lon``, ``alt_m``. ``heartbeat``: deconflict still
protects this drone (the link agent's dead-man's switch; never sent to the autopilot)."""
SafeState = Literal["continue", "hold", "rtl"]
"""What a drone does once unprotected for its ``safe_after_s``: go on (the operator flies it),
hold its position and altitude, or return to launch."""
AckResult = Literal[
    "accepted", "denied", "failed", "timeout", "link_down",
    "bad_tag", "expired", "replayed", "future", "unsupported", "superseded", "acknowledged",
    "safe_state", "fenced",
]
"""``acknowledged``: the autopilot acked, the effect check is still open (not final);
``future``: stamped ahead of the agent's clock, or its ``seq`` is not its time; ``safe_state``:
the link agent's own command (its dead-man's switch), carried out as the ack's detail says;
``fenced``: sent by a deconflict instance whose epoch is older than one the agent has seen (a
deposed active, after a freeze or a partition: :mod:`services.deconflict.failover`)."""
AlertLevel = Literal["clear", "advisory", "manoeuvring", "probable", "imminent", "returning",
                     "link_lost", "link_restored", "unprotected", "protected", "safe_state",
                     "mission_failed", "mission_ok", "rebooted", "nonconforming", "conforming",
                     "contingent", "threatened"]
"""``unprotected``: a link of a flying registered drone's protection chain (surveillance,
ingest, tracker, deconflict, its own position, its command path) has been broken for longer
than ``deconflict.unprotected_after_s``, the cause in ``reason``; ``protected``: whole again; ``safe_state``: the link agent's
dead-man's switch put the drone in its safe state (no deconflict heartbeat); ``mission_failed``:
the link agent could not upload the route (it retries; deconflict returns the drone along the
route by repositions meanwhile), ``mission_ok``: it landed; ``rebooted``: the autopilot
restarted (its boot clock went back), the agent re-requests its streams and re-uploads."""


Latitude = Annotated[float, msgspec.Meta(ge=-90.0, le=90.0)]
Longitude = Annotated[float, msgspec.Meta(ge=-180.0, le=180.0)]
"""Checked where a message is decoded: a report out of range never reaches a filter
(JSON carries no NaN or infinity; msgspec writes them as null, which a float refuses)."""


class Message(msgspec.Struct, kw_only=True, omit_defaults=False):
    v: int = SCHEMA_VERSION


class Observation(Message, kw_only=True, gc=False):
    """One merged position report of one transponder at one time step.

    Not tracked by the garbage collector (``gc=False``, msgspec): it holds numbers, strings and
    a list of station names, so it can be in no reference cycle, and ingest makes hundreds of
    thousands a second (the collector's scans of them cost about 15% of its throughput)."""

    t: Annotated[float, msgspec.Meta(gt=0)]
    id: str
    source: SourceKind
    lat: Latitude
    lon: Longitude
    alt_m: float
    gs_ms: float
    track_deg: float
    vs_ms: float = 0.0
    callsign: str = ""
    stations: list[str] = []
    rx_t: float = 0.0
    """Arrival at ingest; ``rx_t - t`` is the delay D_t."""
    accuracy_m: float = 0.0
    """95% horizontal position bound when the source gives one (ADS-B NACp EPU); 0: unknown."""
    velocity_known: bool = True
    """False: the source has not given a velocity yet (an SBS position before any velocity
    message): ``gs_ms``, ``track_deg`` and ``vs_ms`` mean nothing, the tracker measures position only."""


FEED_KEPT_S = 10.0
"""How long ingest lists a region it sent observations to (:attr:`Surveillance.published`):
long past any lag it is judged by, short enough that the list stays the size of the airspace
with traffic now."""
HEARD_KEPT_S = 2 * FEED_KEPT_S
"""How long a tracker lists what it took (:attr:`Tracking.heard`): longer than ingest lists
what it sent, so that a region traffic has left (ingest's last word on it still listed) is
never judged against a status that has already let it go (with equal spans, each region
traffic left read "not fed" for about a second, ten seconds after)."""


class ObsBatch(Message, kw_only=True):
    t: float
    """When the ingest instance sent it (its clock)."""
    region: str
    obs: list[Observation]
    instance: str = ""
    """The ingest instance that sent it (the tracker says back what it heard from whom)."""


class Telemetry(Message, kw_only=True):
    """A registered drone's own position from its autopilot."""

    t: Annotated[float, msgspec.Meta(gt=0)]
    drone: str
    lat: Latitude
    lon: Longitude
    alt_m: Annotated[float, msgspec.Meta(ge=-1_000.0, le=30_000.0)]
    ve: Annotated[float, msgspec.Meta(ge=-400.0, le=400.0)]
    vn: Annotated[float, msgspec.Meta(ge=-400.0, le=400.0)]
    vu: Annotated[float, msgspec.Meta(ge=-200.0, le=200.0)]
    heading_deg: float = 0.0
    relative_alt_m: float = 0.0
    mode: str = ""
    armed: bool = False
    battery_v: float = 0.0
    battery_pct: float = -1.0
    """-1: unknown."""
    mission_item: int = -1


class Twin(Message, kw_only=True, array_like=True, gc=False):
    """The filtered state of one track, valid at ``t``.

    On the wire a JSON array in field order (``array_like``, msgspec), not an object: a batch
    holds thousands, and the keys were a third of its bytes and of its encoding time. Not
    tracked by the garbage collector (``gc=False``): numbers and strings only, and consumers
    decode hundreds of thousands a second. :func:`keyed` gives the keyed form for people."""

    t: float
    id: str
    lat: float
    lon: float
    alt_m: float
    ve: float
    vn: float
    vu: float
    sigma_h_m: float
    sigma_v_m: float
    t_meas: float
    source: SourceKind
    region: str
    callsign: str = ""
    drone: str | None = None
    updates: int = 0
    coasting: bool = False
    """No measurement for longer than the coast time: the twin is a prediction only."""


class TwinBatch(Message, kw_only=True):
    t: float
    region: str
    twins: list[Twin]
    shedding: bool = False
    """The shard dropped observation batches unfused lately (it is behind, so these twins miss
    reports): the drones of the region are not protected while it says so."""


TWIN_FIELDS: tuple[str, ...] = Twin.__struct_fields__
"""A twin's fields in wire order (``v`` first)."""


class _TwinRows(Message, kw_only=True):
    """:class:`TwinBatch` with its twins as tuples in ``TWIN_FIELDS`` order: the same bytes,
    encoded from columns without a :class:`Twin` per twin (:func:`encode_twin_rows`)."""

    t: float
    region: str
    twins: list[tuple]
    shedding: bool = False


class TwinHandoff(Message, kw_only=True):
    """A twin's whole filter state, passed to the shard that owns the region it entered."""

    t: float
    id: str
    region: str
    origin: list[float]
    x: list[float]
    """(axis, [position, velocity]) flattened: e, ve, n, vn, u, vu."""
    P: list[float]
    """Per axis the block's pp, pv, vv, flattened (9 numbers)."""
    source: SourceKind
    callsign: str = ""
    drone: str | None = None
    updates: int = 0
    sender: str = ""


class SyncOffset(Message, kw_only=True):
    """Where the grid sees a registered drone, relative to its own telemetry (the paper's
    synchronisation): grid minus telemetry at the grid report's time."""

    t: float
    drone: str
    transponder: str
    east_m: float
    north_m: float
    up_m: float
    horizontal_m: float
    smoothed_east_m: float
    smoothed_north_m: float
    smoothed_up_m: float
    grid_delay_s: float
    samples: int


class Waypoint(msgspec.Struct, kw_only=True):
    lat: float
    lon: float
    alt_m: float


class DroneInfo(Message, kw_only=True):
    """What the services need to know of a registered drone (no secrets)."""

    id: str
    operator: str
    transponder: str
    model: Literal["multirotor", "fixed_wing"] = "multirotor"
    max_speed_ms: float = 15.0
    climb_ms: float = 3.0
    descent_ms: float = 2.0
    diversion_deg: float = 60.0
    turn_rate_dps: float = 90.0
    control: Literal["PC", "FA"] = "FA"
    mission: Literal["ground", "air"] = "air"
    registration: str = ""
    """This registration's own random id: the command key is derived from it, so a later
    registration of the same drone id gets another key and none of this one's history."""
    safe_state: SafeState = "hold"
    safe_after_s: float = 5.0
    """Unprotected for this long: deconflict (or, with deconflict silent, the link agent)
    puts the drone in ``safe_state``."""
    t: float = 0.0


FLYING_STATES = ("Activated", "Nonconforming", "Contingent")
"""The ASTM F3548 states of a flight under way: its drone is protected and watched."""


class FlightInfo(Message, kw_only=True):
    id: str
    drone: str
    operator: str
    state: Literal["Accepted", "Activated", "Nonconforming", "Contingent", "Ended"] = "Activated"
    route: list[Waypoint] = []
    speed_ms: float = 10.0
    t: float = 0.0
    extents: list[Extent] = []
    """The flight's 4D volumes (what it was accepted for): conformance monitoring holds the
    drone's twin to them. Empty: none known (conformance judges only whether it is heard)."""


class Conformance(Message, kw_only=True):
    """A flight's state as conformance monitoring judges it from the drone's twin: the api
    makes it the flight's state (ASTM F3548 conformance monitoring)."""

    t: float
    flight: str
    drone: str
    operator: str
    state: Literal["Activated", "Nonconforming", "Contingent"]
    previous: str
    reason: str
    region: str
    lat: float = 0.0
    lon: float = 0.0
    alt_m: float = 0.0
    speed_ms: float = 0.0
    outside_h_m: float = 0.0
    """How far outside its volumes horizontally (beyond the tolerance), 0 when inside."""
    outside_v_m: float = 0.0


class UnknownDrone(Message, kw_only=True):
    """A drone-class track no Activated flight accounts for, for its region's traffic operator."""

    t: float
    track: str
    region: str
    lat: float
    lon: float
    alt_m: float
    speed_ms: float
    source: str
    reason: str
    drone: str = ""
    """The registered drone whose transponder it is, when it is one."""
    callsign: str = ""


class Extent(msgspec.Struct, frozen=True, kw_only=True):
    """A 4D volume as plain data: an extruded polygon (lat, lon vertices) or circle over a time span.

    The reduced form of an ASTM F3548 Volume4D, for strategic checks and for
    the services that must keep drones out of geofences.
    """

    t0: float
    t1: float
    alt_lo: float
    alt_hi: float
    polygon: tuple[tuple[float, float], ...] = ()
    center: tuple[float, float] | None = None
    radius_m: float = 0.0

    def bbox(self) -> tuple[float, float, float, float]:
        """(lat_lo, lon_lo, lat_hi, lon_hi), a superset of the shape."""
        if self.center is not None:
            lat, lon = self.center
            dlat = math.degrees(self.radius_m / EARTH_RADIUS_M)
            dlon = math.degrees(self.radius_m / (EARTH_RADIUS_M * max(math.cos(math.radians(lat)), 1e-6)))
            return lat - dlat, lon - dlon, lat + dlat, lon + dlon
        lats = [p[0] for p in self.polygon]
        lons = [p[1] for p in self.polygon]
        return min(lats), min(lons), max(lats), max(lons)


class GeofenceInfo(Message, kw_only=True):
    """A no-fly volume set by the traffic operator."""

    id: str
    name: str
    extents: list[Extent]
    reason: str = ""
    t: float = 0.0


class Alert(Message, kw_only=True):
    """A change of a protected drone's risk state, with its reason."""

    t: float
    id: str
    drone: str
    region: str
    level: AlertLevel
    previous: AlertLevel
    other: str = ""
    p_c: float = 0.0
    distance_m: float = 0.0
    reason: str = ""


class BandRange(Message, kw_only=True):
    """One run of a guidance band: values ``lo`` to ``hi`` (direction: degrees true, clockwise
    from ``lo``; speed: m/s over ground; vertical: m/s, up positive) in one region."""

    lo: float
    hi: float
    region: Literal["none", "far", "near", "recovery"]
    """``none``: free within the lookahead; ``far``: a loss of separation within the lookahead
    (advisory); ``near``: within the resolution horizon (manoeuvre); ``recovery``: nothing in
    this dimension is free, these postpone the loss of separation longest."""


class GuidanceBands(Message, kw_only=True):
    """A drone's guidance bands (DAIDALUS-style, :mod:`services.deconflict.bands`): each
    dimension varied alone from the drone's present state, against all traffic."""

    t: float
    drone: str
    region: str
    heading_deg: float
    speed_ms: float
    vs_ms: float
    lookahead_s: float
    horizontal: list[BandRange]
    speed: list[BandRange]
    vertical: list[BandRange]


class Zone(Message, kw_only=True):
    t: float
    drone: str
    track: str
    ictd_m: float
    pctd_m: float
    risk: Literal["none", "PcRz", "IcRz"]
    p_c: float
    distance_m: float


class Protection(Message, kw_only=True):
    """Which flying registered drones a deconflict instance protects now: every link of their
    chain is whole (see :mod:`services.deconflict.protection`); ``causes``: why each
    unprotected one is not."""

    t: float
    instance: str
    protected: list[str]
    unprotected: list[str]
    causes: dict[str, str] = {}
    on_ground: list[str] = []
    """Drones with an active flight whose link agent says they are on the ground: neither
    protected nor unprotected (nothing is avoided with them until they fly)."""


class Claim(Message, kw_only=True):
    """The active deconflict instance of a group, and its epoch (fencing token)."""

    t: float
    group: str
    instance: str
    epoch: int


class DroneStateRecord(Message, kw_only=True):
    """One drone's deconfliction state as the active instance left it after a cycle."""

    t: float
    drone: str
    instance: str
    epoch: int
    state: bytes
    """:func:`services.deconflict.failover.encode_state` (msgpack; base64 in JSON)."""
    heard: list[str] = []
    """The drone's transponders the grid has heard (``deconflict.transponder_silent_s`` judges
    only a drone heard before): a restarted or new instance must not take a drone whose
    stations went deaf before it started for one never heard."""


class StationStatus(msgspec.Struct, kw_only=True):
    """One station as ingest judges it now."""

    id: str
    healthy: bool
    reason: str = ""
    """Why not healthy: silent, quarantined, on probation, clock."""
    lat: float | None = None
    lon: float | None = None
    range_m: float = 0.0
    """Where it hears: within ``range_m`` of its position."""
    everywhere: bool = False
    """Configured to hear everywhere (a local test set-up); else a station without position and
    range covers no drone."""


class Tracking(Message, kw_only=True):
    """A tracker shard's own word that it runs and which regions it tracks, every publish cycle
    from its group's active member. A region's twin batches cannot say this: a shard publishes
    none for a region without twins, so an empty region and a dead shard look the same without it
    (deconflict judges every region within a drone's reach by these)."""

    t: float
    instance: str
    group: str
    regions: list[str]
    """Owned by name (``*``: every region); empty for a hash shard."""
    shard: str = ""
    """``k/n`` for a hash shard (the regions whose name hashes to k modulo n)."""
    shedding: bool = False
    """As :attr:`TwinBatch.shedding`: dropping observation batches, so its twins miss reports."""
    twins: int = 0
    heard: dict[str, dict[str, float]] = {}
    """Ingest instance -> region -> ``t`` of the newest observation batch from it there that this
    shard took (the ingest's own clock, so it compares with :attr:`Surveillance.published`
    across hosts), for the regions heard within ``HEARD_KEPT_S``. Running is not being fed: a
    shard whose observations stop on the way (an access rule, a route, a schema it cannot read)
    still publishes, its twins age out and the sky it shows is empty."""


class Surveillance(Message, kw_only=True):
    """Ingest's own word that it runs and which stations feed it, four times a second (its
    ``SURVEILLANCE_PERIOD_S``): the first links of every drone's protection chain."""

    t: float
    instance: str
    stations: list[StationStatus]
    published: dict[str, float] = {}
    """Region -> ``t`` of this instance's newest observation batch to it (its clock), for the
    regions it sent to within ``FEED_KEPT_S``: what the trackers should have heard
    (:attr:`Tracking.heard`)."""


class Command(Message, kw_only=True):
    """A command to one drone, authenticated with an HMAC tag over all other fields."""

    id: str
    drone: str
    seq: int
    """The sender's clock at ``t`` in microseconds (:func:`services.common.auth.command_seq`):
    increasing, and bound to the time, so a far-ahead value is refused rather than remembered."""
    t: float
    expires: float
    type: CommandType
    lat: float = 0.0
    lon: float = 0.0
    alt_m: float = 0.0
    speed_ms: float = 0.0
    waypoint: int = -1
    """Route index (0-based) to resume at; the autopilot's mission item is ``waypoint + 1``."""
    reason: str = ""
    safe_state: SafeState = "continue"
    safe_after_s: float = 0.0
    """On a ``heartbeat``: what the link agent does if no heartbeat saying ``protected`` comes for
    this long."""
    epoch: int = 0
    """The issuing deconflict instance's epoch (its fencing token, from when it became active): the
    link agent refuses an older one once it has seen a newer one. 0: not from deconflict (an
    operator's command), never fenced."""
    protected: bool = True
    """On a ``heartbeat``: whether deconflict protects the drone now. Heartbeats go to every flying
    drone either way, so the link agent's echo (``LinkState.heartbeat_t``) proves the command
    path in both states."""
    tag: str = ""


class CommandAck(Message, kw_only=True):
    t: float
    id: str
    drone: str
    result: AckResult
    detail: str = ""
    attempts: int = 0
    sent_t: float = 0.0
    """When the command's first MAVLink message left the agent (0: it never did)."""


class LinkState(Message, kw_only=True):
    t: float
    drone: str
    connected: bool
    heartbeat_age_s: float
    mode: str = ""
    armed: bool = False
    autopilot: str = ""
    position_ok: bool = False
    """The autopilot's position is usable (a fix, in range, plausible); else ``position_problem``."""
    position_problem: str = ""
    heartbeat_t: float = 0.0
    """``t`` of the last deconflict heartbeat this agent accepted: deconflict's proof that its
    signed messages reach the agent and pass its gate (the command path, round trip)."""
    safe_state: str = ""
    """The safe state the dead-man's switch carried out and is in now ("" : none): said in every
    state message, so an alert lost on the way is not the only word of it."""
    airborne: bool = True
    """The agent's judgement that the drone flies (armed and in the air: EXTENDED_SYS_STATE where
    sent). A drone on the ground is not avoided with and not counted protected."""
    mission: str = ""
    """The route's upload: "" (none to upload), "uploading", "ok", "failed" (retrying;
    ``mission_detail`` says why). Without "ok" a resume cannot work."""
    mission_detail: str = ""
    reboots: int = 0
    """Autopilot reboots seen on this link (its boot clock going back)."""
    speed_ms: float = 0.0
    """The speed the agent keeps in force (0: the autopilot's own)."""


M = TypeVar("M")

_encoder = msgspec.json.Encoder()
_decoders: dict[type, msgspec.json.Decoder] = {}


def encode(message: msgspec.Struct) -> bytes:
    return _encoder.encode(message)


def encode_twin_rows(t: float, region: str, rows: list[tuple], shedding: bool = False) -> bytes:
    """The bytes of ``encode(TwinBatch(t=t, region=region, twins=..., shedding=...))`` from rows
    in ``TWIN_FIELDS`` order (the tracker's columns zipped): its publish path."""
    return _encoder.encode(_TwinRows(t=t, region=region, twins=rows, shedding=shedding))


def keyed(value: object) -> object:
    """A message as plain data with every struct keyed by its field names, array-like ones
    (:class:`Twin`) included: for JSON meant for people and REST clients."""
    if isinstance(value, msgspec.Struct):
        return {f: keyed(getattr(value, f)) for f in value.__struct_fields__}
    if isinstance(value, list | tuple):
        return [keyed(v) for v in value]
    if isinstance(value, dict):
        return {k: keyed(v) for k, v in value.items()}
    return msgspec.to_builtins(value)


def decode(data: bytes | memoryview, kind: type[M]) -> M:
    """Decode and validate; raises :class:`msgspec.ValidationError` naming the field."""
    decoder = _decoders.get(kind)
    if decoder is None:
        decoder = _decoders[kind] = msgspec.json.Decoder(kind)
    return decoder.decode(data)


DecodeError = msgspec.DecodeError
