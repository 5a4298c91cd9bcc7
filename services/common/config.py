"""Configuration: one TOML file, then ``DACM_*`` environment variables, then flags.

Every field has a default that runs the whole system on one machine, so no file
is needed at all. Environment variables name a field by its path with double
underscores: ``DACM_ZENOH__CONNECT='["tcp/10.0.0.1:7447"]'`` or
``DACM_DECONFLICT__EMERGENCY_DISTANCE_M=20``. Values are read as JSON when they
parse as JSON, else as plain strings.
"""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

ENV_PREFIX = "DACM_"
CONFIG_ENV = "DACM_CONFIG"


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TlsConfig(Section):
    """Mutual TLS on every zenoh link (endpoints ``tls/HOST:PORT``); empty: plain TCP."""

    ca: str = ""
    """The fabric CA's certificate (PEM): the only issuer a peer's certificate may have."""
    cert: str = ""
    """This process's certificate (PEM); its common name is its role in the access control."""
    key: str = ""
    """This process's private key (PEM)."""

    @property
    def enabled(self) -> bool:
        return bool(self.ca)


class ZenohConfig(Section):
    mode: Literal["client", "peer"] = "client"
    connect: list[str] = ["tcp/127.0.0.1:7447"]
    listen: list[str] = []
    prefix: str = "dacm"
    lease_ms: int | None = None
    """Transport lease; lower it for faster detection of frozen peers."""
    tls: TlsConfig = TlsConfig()


class RouterConfig(Section):
    listen: list[str] = ["tcp/127.0.0.1:7447"]
    connect: list[str] = []
    """Other routers to link to (a mesh across sites)."""
    tls: TlsConfig = TlsConfig()
    access_control: str = ""
    """A file with the ``access_control`` section (JSON5), made by ``dacm acl``; empty: none."""
    lease_ms: int | None = None


class GridConfig(Section):
    tile_deg: float = Field(1.0, gt=0, le=90)
    """Region tiles are tile_deg x tile_deg degrees of latitude and longitude."""


class StationConfig(Section):
    id: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    format: Literal["atom", "sbs", "json", "zenoh"] = "atom"
    """atom: ATOM-GRID records (UDP or TCP); sbs: SBS-1 BaseStation CSV (TCP); json:
    readsb/dump1090 aircraft.json (``url``); zenoh: records on ``dacm/feed/{id}``."""
    source: str = "127.0.0.1"
    """IP address the station's datagrams or connections come from ("" : any, with a credential)."""
    credential: str = ""
    """A token a TCP station sends as its first line, ``AUTH <token>``, instead of a known address."""
    key: str = Field("", pattern=r"^([0-9a-fA-F]{32,128})?$")
    """Hex key of the station's authenticated datagrams (services/ingest/datagram_auth.py): every
    UDP datagram carries its HMAC and counter; without it the station must be ``insecure``."""
    insecure: bool = False
    """Accept this station's UDP datagrams by source address alone. Anyone who can forge the
    address can then feed it, and quarantine it with forged nonsense: test rigs only."""
    connect: str = ""
    """sbs: HOST:PORT of the station's own port-30003 server, which ingest connects to."""
    url: str = ""
    """json: http(s)://.../aircraft.json polled, or a file path read, every ``poll_s``."""
    poll_s: float = Field(1.0, gt=0)
    delay_s: float = Field(0.0, ge=0)
    """Delay compensation for records without a time of their own (SBS lines with empty
    time fields): their time is the arrival minus this D_t."""
    lat: float | None = None
    """Where the station is (range checks, and the dashboard's coverage picture); optional."""
    lon: float | None = None
    range_m: float = 0.0
    """Reports farther than this from the station are implausible (0: no check). With its
    position, it is also where the station covers a drone's protection: a station without
    position and range covers none (unless ``everywhere``)."""
    everywhere: bool = False
    """Take this station to hear all the airspace (a local test set-up with no position). A
    station's coverage is what ``protected`` rests on: only say so where it is true."""

    @property
    def placed(self) -> bool:
        """Has a position and range (so it hears a disc of airspace: coverage, the deaf check)."""
        return self.lat is not None and self.lon is not None and self.range_m > 0


class IngestConfig(Section):
    udp_host: str = "127.0.0.1"
    udp_port: int = Field(30010, ge=0, le=65535)
    stations: list[StationConfig] = [StationConfig(id="local", source="127.0.0.1", insecure=True,
                                                   everywhere=True)]
    """The embedded default: one station on this machine, known by its address (insecure),
    taken to hear everywhere (it has no position)."""
    station_silent_s: float = Field(1.25, gt=0)
    """A station heard nothing from (no record, no ``!STATUS`` line) for this long is not healthy,
    and covers no drone's protection. About 2.5 of its keep-alive periods (the simulated stations
    send one every 0.5 s): a station cut off is then said within 2 s."""
    late_s: float = Field(5.0, gt=0)
    """A report older than this on arrival is late (a live feed delivers within a second or two):
    dropped and counted against its station, so a station replaying old data is flagged."""
    duplicate_window_s: float = Field(0.5, ge=0)
    """Reports of one transponder closer in time than this are one time step."""
    max_age_s: float = Field(30.0, gt=0)
    """Reports older than this on arrival are stale and dropped."""
    max_future_s: float = Field(0.5, ge=0)
    """Stations stamp reports with GPS-disciplined time: one stamped further ahead of ingest's
    clock than this is refused and counted against the station (a future stamp would otherwise
    win the merge over every honest station's report of the same aircraft)."""
    batch_interval_s: float = Field(0.01, gt=0)
    """Observations are published this often (per region, up to 1000 a message): half of it
    is, on average, what a report waits in ingest."""
    tcp_port: int = Field(0, ge=0, le=65535)
    """Port where TCP stations (ATOM-GRID or SBS lines) connect to ingest; 0: none."""
    tcp_host: str = "127.0.0.1"
    tcp_max_connections: int = Field(256, ge=1)
    """TCP connections served at once; one more is accepted and closed at once (counted)."""
    tcp_first_line_s: float = Field(5.0, gt=0)
    """A TCP connection that has sent no line by then is closed (counted)."""
    tcp_idle_s: float = Field(60.0, gt=0)
    """A TCP connection silent this long is closed (a live station sends every second)."""
    quarantine_ratio: float = Field(0.2, gt=0, le=1)
    quarantine_min: int = Field(20, ge=1)
    quarantine_s: float = Field(300.0, gt=0)
    deaf_after_s: float = Field(15.0, ge=0)
    """A station that sends (keep-alives) but has relayed no aircraft for this long, while other
    stations heard ``deaf_aircraft`` or more within ``deaf_radius_fraction`` of its range of it
    in that time, is deaf (a dead receiver or antenna behind a live uplink), not healthy, and
    covers no drone; 0: never judged so. Without it such a station's disc counted as heard."""
    deaf_aircraft: int = Field(3, ge=1)
    deaf_radius_fraction: float = Field(0.5, gt=0, le=1)
    """Of the station's ``range_m``: well inside it, where a working receiver hears every
    transponder the grid hears (at its edge, terrain and low altitude may hide one)."""
    station_queue: int = Field(20_000, ge=1)
    """Records queued per station; past it the station's oldest entries make room for its new
    ones (flow control: counted as ``flow_control``)."""
    queue_wait_s: float = Field(1.0, gt=0)
    """A datagram that has waited longer than this since it reached this host (the kernel's
    receive time) is dropped unmerged, counted as ``overload`` and not against its station:
    ingest is behind, and the same aircraft's next reports (every second or faster) are worth
    more than a backlog that would hold them up (bench/e2e: seconds of latency when the
    machine was short of CPU)."""


class TrackerConfig(Section):
    regions: list[str] = ["*"]
    """Region tiles this shard owns; ``*`` means every region."""
    publish_hz: float = Field(5.0, gt=0)
    urgent_radius_m: float = Field(3000.0, ge=0)
    """The fast lane: a twin updated within this of a registered drone is published at once
    (``twin/REGION/urgent``), not only with the region's next batch; 0: off."""
    shard: str = Field("", pattern=r"^(\d+/\d+)?$")
    """``k/n``: own the regions whose name hashes to k modulo n (instead of ``regions``)."""
    group: str = ""
    """Shards with one group name are active and standbys of the same regions;
    default: derived from ``regions`` or ``shard``."""
    timeout_s: float = Field(20.0, gt=0)
    """A twin with no measurement for this long is removed."""
    coast_s: float = Field(3.0, gt=0)
    """A twin with no measurement for this long is marked coasting."""
    queue_wait_s: float = Field(1.0, gt=0)
    """An observation batch that has waited in the shard's inbox longer than this (from its
    arrival here) is dropped undecoded and counted (``dacm_tracker_shed_batches_total``): the
    shard is behind, and the next reports (every second or faster) bring it back to now sooner
    than fusing a backlog would (as ingest's ``queue_wait_s``)."""
    telemetry_max_future_s: float = Field(0.5, ge=0)
    """A drone's telemetry stamped further ahead of this shard's clock than this is refused and
    counted (``future``), as ingest refuses a station's: its link agent's clock is ahead, and
    fused it would look fresh when old and put the drone behind itself on its track (for every
    drone deconflicting against it too). The drone's twin then goes stale: unprotected."""
    telemetry_fresh_s: float = Field(2.0, gt=0)
    """While a drone's own telemetry is this fresh, grid reports of it only measure the offset."""
    accel_noise: dict[str, float] = {
        "adsb": 3.0, "mlat": 3.0, "ec": 2.0, "telemetry": 2.0, "other": 4.0, "rid": 2.0,
    }
    """White-noise acceleration standard deviation (m/s^2) per source kind."""
    ec_error_m: dict[str, float] = {
        "adsb": 15.0, "mlat": 50.0, "ec": 8.0, "telemetry": 1.5, "other": 30.0,
        "rid": 10.0,  # F3411 broadcast position, accuracy class 10 m and better
    }
    dop_horizontal: float = 1.0
    dop_vertical: float = 1.5
    velocity_sigma_ms: dict[str, float] = {  # ADS-B: reported ground speed against displacement,
        # median 4.8 m/s apart in the recorded OpenSky traffic
        "adsb": 5.0, "mlat": 5.0, "ec": 1.5, "telemetry": 0.3, "other": 5.0, "rid": 1.0,
    }


class DeconflictConfig(Section):
    regions: list[str] = ["*"]
    """Region tiles whose drones this shard commands; ``*`` means every region
    (services/deconflict/shards.py)."""
    shard: str = Field("", pattern=r"^(\d+/\d+)?$")
    """``k/n``: own the regions whose name hashes to k modulo n (instead of ``regions``)."""
    group: str = ""
    """Active/standby group: one instance of a group commands, the others mirror its drone states
    and take over (services/deconflict/failover.py); default: ``main`` for every region, else
    derived from ``regions`` or ``shard``."""
    halo_m: float = Field(20_000.0, ge=0)
    """A shard with named regions also hears the twins of the tiles within this distance of
    its own, each only within its own reach (services/deconflict/service.py ``halo_part``): the
    farthest a pair can be apart and matter (the lookahead at a 300 m/s closure, and the
    advisory distance), so an encounter across a border is seen by both shards. A drone is
    protected only while every tile within this distance of it is tracked (a tracker shard
    owning it said so within ``tracker_max_age_s``: services/deconflict/protection.py)."""
    handoff_hold_s: float = Field(1.0, ge=0)
    """A drone changes shard once its twin has been this long in a region of the other: a drone
    flying along a border is not handed to and fro."""
    coord_wait_s: float = Field(0.5, ge=0)
    """A drone in conflict with a drone of another shard that plans first (the smaller id) waits
    at most this long for that drone's published plan before it plans itself."""
    cycle_hz: float = Field(5.0, gt=0)
    t_imminent_s: float = Field(2.5, gt=0)
    t_probable_s: float = Field(5.0, gt=0)
    emergency_distance_m: float = Field(15.0, ge=0)
    moi_radius_m: float = Field(32_186.9, gt=0)
    """Map of interest: 20 statute miles."""
    response_time_s: float = Field(2.0, ge=0)
    """Positions are predicted this far ahead (data delay + processing + actuation)."""
    clear_hold_s: float = Field(1.5, ge=0)
    """Risk must stay gone this long before a state steps down (hysteresis)."""
    command_ttl_s: float = Field(5.0, gt=0)
    min_move_m: float = Field(15.0, ge=0)
    """Floor under the Alg. 5 move distance so that a shallow overlap still separates."""
    arrive_tolerance_m: float = Field(8.0, gt=0)
    twin_max_age_s: float = Field(10.0, gt=0)
    fast_interval_s: float = Field(0.02, ge=0)
    """Urgent twins (the tracker's fast lane) start an immediate cycle of the drones near them,
    at most this often; 0 cycles on every one."""
    protect_max_age_s: float = Field(1.5, gt=0)
    """A flying drone is protected only while its twin was measured this recently (and every other
    link of its chain is whole: services/deconflict/protection.py) ..."""
    surveillance_max_age_s: float = Field(1.5, gt=0)
    """... an ingest instance reported (``surveillance``, four times a second) this recently, with
    healthy stations hearing the airspace within ``coverage_margin_m`` of the drone ..."""
    coverage_margin_m: float = Field(5_000.0, ge=0)
    """How far around a drone healthy stations must hear: traffic from farther out is first
    heard this far away, here a full 60 s lookahead before it reaches the drone at an 85 m/s
    closure (a light aircraft at 140 kt against a drone at 15 m/s). 0: the drone's position only."""
    tracker_max_age_s: float = Field(1.0, gt=0)
    """... the tracker of its region published this recently (five of its periods: a dead tracker
    is named before the drone's twin it no longer publishes goes stale), and a tracker status
    received this long after an ingest status holds what that ingest had sent (it is fed) ..."""
    link_state_max_age_s: float = Field(1.5, gt=0)
    """... its link agent's state (twice a second) arrived this recently ..."""
    clock_max_offset_s: float = Field(0.25, gt=0)
    """... the clocks of its link agent, its region's tracker and every live ingest agree with
    this host's to within this (the least lag of their messages over 10 s: services/deconflict/
    protection.py ClockWatch): a drone's telemetry carries its link agent's clock, and a
    second's error misplaces a 30 m/s drone by 30 m. Hosts kept by NTP agree to milliseconds ..."""
    transponder_silent_s: float = Field(15.0, ge=0)
    """... and the grid has heard the drone's own EC transponder within this (never heard: within
    this of flight; a drone registered without a transponder is not judged) (the tracker's
    synchronisation reports, ``dacm/sync/{drone}``): the stations over a
    drone must hear the drone itself. A station alone over its airspace whose receiver dies
    behind a live uplink has nobody to be checked against (``ingest.deaf_after_s``), but the
    drone under it is: unheard this long, its stations are deaf there (or its transponder is
    off, and the grid's picture of it is its telemetry alone). 0: not judged ..."""
    cycle_budget_s: float = Field(0.5, gt=0)
    """... deconflict's own last cycle took no longer than this (its processing is part of
    ``response_time_s``: a shard whose cycles overrun this answers too late to be relied on) ..."""
    ack_deadline_s: float = Field(2.0, gt=0)
    """... and no command to it has gone unanswered for longer than this."""
    unprotected_after_s: float = Field(0.0, ge=0)
    """A chain broken for longer than this is alerted ``unprotected``. The ages above are already
    the tolerance of each link, so by default at once: within 2 s of a frozen or killed ingest,
    tracker, link agent or a silent station (tests/test_adversarial.py measures it)."""
    lookahead_s: float = Field(60.0, ge=0)
    """State-based closest point of approach this far ahead: an advisory before any zone meets."""
    advisory_h_m: float = Field(100.0, ge=0)
    """An advisory when the predicted horizontal miss distance is under this (plus the twins' growth)."""
    advisory_v_m: float = Field(30.0, ge=0)
    """... and the vertical one under this."""
    separation_h_m: float = Field(50.0, ge=0)
    """Loss of separation between a protected drone and anything: closer than this horizontally ..."""
    separation_v_m: float = Field(15.0, ge=0)
    """... and than this vertically."""
    resolve_horizon_s: float = Field(30.0, gt=0)
    """A predicted loss of separation within this is resolved now (tactical lookahead, section 7.1)."""
    resolve_margin_m: float = Field(15.0, ge=0)
    """Resolutions aim this much beyond the horizontal separation (noise, turn lag)."""
    resolve_margin_v_m: float = Field(5.0, ge=0)
    sample_s: float = Field(2.0, gt=0)
    """Planned paths are compared at this step (exact in between: piecewise linear)."""
    resolve_step_deg: float = Field(10.0, gt=0)
    """Heading step of the resolution sweep."""
    resolve_refresh_s: float = Field(5.0, gt=0)
    """A resolution in flight is reviewed this often: eased to a clearly cheaper one on its side
    (its target is moved ahead only when the autopilot would otherwise reach it)."""
    manoeuvre_accel_ms2: float = Field(3.0, ge=0)
    """How hard a track may have manoeuvred since its last measurement (zone growth)."""
    resolve_hz: float = Field(1.0, gt=0)
    """How often each drone's lookahead layer is looked at again when nothing urgent happens
    (drones staggered over the cycles); zones, IcRz and new conflicts within half the
    horizon are looked at every cycle."""
    resolve_lookahead: bool = True
    """The tactical lookahead resolution of section 7; off: the paper's zones-only method."""
    on_route_m: float = Field(60.0, gt=0)
    """A registered drone nearer its route than this is predicted along it (intent)."""


class ApiConfig(Section):
    host: str = "127.0.0.1"
    port: int = Field(8080, ge=0, le=65535)
    db_path: str = "var/dacm.sqlite3"
    db_url: str = ""
    """``postgresql://...`` to use PostgreSQL (several api instances) instead of ``db_path``."""
    fp_public_key: str = ""
    """PEM file of the RS256 public key that signs flight_planning tokens; empty turns that interface off."""
    fp_audience: str = ""
    """The ``aud`` flight_planning tokens must carry (this api's host name); required with
    ``fp_public_key`` (empty accepted any audience) ..."""
    fp_issuer: str = ""
    """... and the ``iss`` they must carry (the test authority's), required with it too."""
    traffic_max_deg: float = Field(4.0, gt=0)
    """Largest side of a traffic snapshot's bounding box, degrees."""
    stream_buffer: int = Field(1000, ge=10)
    """Events kept for one slow stream client before the oldest are dropped (and counted)."""
    max_body_bytes: int = Field(2_097_152, ge=1024)
    """A request body over this is refused 413 before any route reads it."""
    max_connections: int = Field(1000, ge=1)
    """Requests served at once; past it the api answers 503 at once (uvicorn's limit_concurrency)."""
    idle_timeout_s: float = Field(5.0, gt=0)
    """A kept-alive connection idle this long is closed (uvicorn's timeout_keep_alive)."""
    header_timeout_s: float = Field(10.0, gt=0)
    rate_per_s: float = Field(50.0, gt=0)
    """Requests per second an operator's key may make, on average (api/ratelimit.py) ..."""
    rate_burst: int = Field(200, ge=1)
    """... and at once: beyond, 429 with Retry-After."""
    traffic_queries: int = Field(4, ge=1)
    """/v1/traffic calls that may wait on the trackers' snapshots at once (the others are answered
    from the twins the api already holds, or 503 with Retry-After)."""
    exact_workers: int = Field(1, ge=0)
    """Worker processes for the strategic check's large exact tests (api/exact.py); 0: inline."""
    key_check_s: float = Field(1.0, gt=0)
    """An event stream checks its key this often: rotated or revoked, the stream ends."""
    """A connection whose request headers are not complete this long after it opened (or after
    the request began) is closed."""

    @model_validator(mode="after")
    def _fp_trust(self) -> ApiConfig:
        if self.fp_public_key and not self.fp_audience:
            raise ValueError("fp_audience: required when fp_public_key is set (the aud tokens must carry)")
        if self.fp_public_key and not self.fp_issuer:
            raise ValueError("fp_issuer: required when fp_public_key is set (the iss tokens must carry)")
        return self

    def database(self) -> str:
        return self.db_url or self.db_path


class LinkConfig(Section):
    system_id: int = Field(255, ge=1, le=255)
    component_id: int = Field(190, ge=0, le=255)
    heartbeat_hz: float = Field(1.0, gt=0)
    state_hz: float = Field(2.0, gt=0)
    """The link state (``link/{drone}``) is published this often: deconflict's proof that the
    agent runs (``deconflict.link_state_max_age_s``)."""
    telemetry_hz: float = Field(5.0, gt=0)
    ack_timeout_s: float = Field(0.6, gt=0)
    retries: int = Field(3, ge=0)
    link_timeout_s: float = Field(2.5, gt=0)
    """No autopilot heartbeat (1 Hz) for this long: the link is down and an alert is raised."""
    effect_timeout_s: float = Field(3.0, gt=0)
    """An acknowledged command whose effect no heartbeat shows by then is reported failed."""
    arm_window_s: float = Field(45.0, gt=0)
    """Arming is retried while pre-arm checks refuse it, for this long."""
    arm_retry_s: float = Field(2.0, gt=0)
    safe_state: Literal["continue", "hold", "rtl"] = "hold"
    safe_after_s: float = Field(5.0, gt=0)
    """The dead-man's switch: a flying drone that hears no deconflict heartbeat for this long is
    put in this safe state by its link agent. Deconflict's heartbeats carry the registration's
    own choice, which replaces these from the first one on."""
    max_clock_skew_s: float = Field(2.0, gt=0)
    """A command stamped (``t``, and its ``seq`` in microseconds) further ahead of this agent's
    clock than this is refused: a forged far-future sequence cannot poison the replay guard."""
    max_speed_ms: float = Field(120.0, gt=0)
    """A position implying more than this speed since the last good one is implausible."""


class SecurityConfig(Section):
    command_secret: str = ""
    """Master secret from which each drone's command key is derived (HMAC-SHA256)."""


class MetricsConfig(Section):
    port: int = Field(0, ge=0, le=65535)
    """Prometheus /metrics port of this process; 0 turns the endpoint off."""
    host: str = "127.0.0.1"


class LogConfig(Section):
    level: str = "INFO"
    as_json: bool = False


class AirspaceConfig(Section):
    """Fair airspace (api/airspace.py): what one flight and one operator may take. The defaults
    fit drone operations under EU 2019/947's specific category and FAA Part 107 (below 120 m
    AGL, visual or extended line of sight); a larger operation is an admin's grant."""

    normal_priority: int = Field(0, ge=0, le=100)
    """What operators file at, and the most they may ask for, unless an admin grants an operator
    more (``max_priority``, for example emergency services); admins file at any priority."""
    flight_planning_max_priority: int = Field(100, ge=0, le=100)
    """The InterUSS flight_planning interface's users may ask for up to this: its callers are the
    USS's own planning clients holding tokens of the issuer it trusts (uss_qualifier's priority
    scenarios need it); lower it when that interface is opened to operators directly."""
    max_radius_m: float = Field(5_000.0, gt=0)
    """A circle's radius at most ..."""
    max_side_m: float = Field(10_000.0, gt=0)
    """... a polygon's extent (either side of the box around it) at most ..."""
    max_vertices: int = Field(100, ge=3)
    max_volumes: int = Field(100, ge=1)
    """... volumes a flight (and a route's corridor legs) at most ..."""
    max_altitude_span_m: float = Field(600.0, gt=0)
    """... from a volume's lower to its upper altitude at most (both must be given) ..."""
    min_altitude_m: float = Field(-500.0)
    max_altitude_m: float = Field(10_000.0)
    """... altitudes (W84) within these ..."""
    max_duration_s: float = Field(12 * 3600.0, gt=0)
    """... a volume's duration at most (every volume must end) ..."""
    max_ahead_s: float = Field(30 * 86400.0, gt=0)
    """... and a volume starts at most this far ahead."""
    max_live_flights: int = Field(50, ge=1)
    """An operator's flights not Ended at once at most ..."""
    max_held_km2: float = Field(100.0, gt=0)
    """... and the footprints of their volumes (km^2, summed) at most."""


class ConformanceConfig(Section):
    """Conformance monitoring (services/deconflict/conformance.py): each Activated flight's twin
    against its 4D volumes, as ASTM F3548 asks of a USS and InterUSS's Flight Blender does."""

    tolerance_h_m: float = Field(10.0, ge=0)
    """Outside its volumes by more than this plus ``sigma_k`` of the twin's horizontal sigma ..."""
    tolerance_v_m: float = Field(5.0, ge=0)
    """... or by more than this plus ``sigma_k`` of its vertical sigma ..."""
    sigma_k: float = Field(2.0, ge=0)
    time_slack_s: float = Field(0.0, ge=0)
    """A volume counts this long before its start and after its end."""
    nonconforming_after_s: float = Field(1.0, ge=0)
    """... for this long: the flight is Nonconforming (within 2 s of leaving, with 2 Hz checks)."""
    conforming_after_s: float = Field(1.0, ge=0)
    """Back inside for this long: Activated again (only a flight the monitor made Nonconforming)."""
    contingent_after_s: float = Field(10.0, gt=0)
    """No telemetry nor grid report of the drone for this long: Contingent."""
    unheard_after_s: float = Field(30.0, gt=0)
    """A flight whose drone has not been heard since it was activated: Contingent after this."""
    unknown_after_s: float = Field(5.0, ge=0)
    """A drone-class track with no flight heard this long is alerted (a take-off is not a flight)."""
    unknown_repeat_s: float = Field(60.0, gt=0)
    """... and said again this often while it flies."""
    period_s: float = Field(0.5, gt=0)
    threat_horizon_s: float = Field(60.0, gt=0)
    """A Nonconforming drone threatens the flights it can reach within this at its speed."""


class Settings(Section):
    zenoh: ZenohConfig = ZenohConfig()
    router: RouterConfig = RouterConfig()
    grid: GridConfig = GridConfig()
    ingest: IngestConfig = IngestConfig()
    tracker: TrackerConfig = TrackerConfig()
    deconflict: DeconflictConfig = DeconflictConfig()
    conformance: ConformanceConfig = ConformanceConfig()
    airspace: AirspaceConfig = AirspaceConfig()
    api: ApiConfig = ApiConfig()
    link: LinkConfig = LinkConfig()
    security: SecurityConfig = SecurityConfig()
    metrics: MetricsConfig = MetricsConfig()
    log: LogConfig = LogConfig()


class ConfigError(ValueError):
    """The configuration is invalid; the message names the field."""


def _parse_env_value(raw: str) -> Any:
    try:
        return json.loads(raw)
    except ValueError:
        return raw


def _set_path(tree: dict[str, Any], path: list[str], value: Any) -> None:
    node = tree
    for part in path[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{'.'.join(path)}: {part} is not a section")
    node[path[-1]] = value


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def env_overrides(environ: dict[str, str]) -> dict[str, Any]:
    """The ``DACM_SECTION__FIELD`` variables of an environment, as a nested dict."""
    tree: dict[str, Any] = {}
    for name, raw in environ.items():
        if not name.startswith(ENV_PREFIX) or name == CONFIG_ENV or "__" not in name:
            continue
        path = [p.lower() for p in name[len(ENV_PREFIX):].split("__")]
        _set_path(tree, path, _parse_env_value(raw))
    return tree


def load_settings(
    path: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    environ: dict[str, str] | None = None,
) -> Settings:
    """File, then environment, then ``overrides`` (dotted keys from flags)."""
    environ = dict(os.environ) if environ is None else environ
    path = path or environ.get(CONFIG_ENV)
    tree: dict[str, Any] = {}
    if path:
        try:
            tree = tomllib.loads(Path(path).read_text())
        except FileNotFoundError as exc:
            raise ConfigError(f"config file not found: {path}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path}: {exc}") from exc
    tree = _merge(tree, env_overrides(environ))
    flag_tree: dict[str, Any] = {}
    for dotted, value in (overrides or {}).items():
        if value is not None:
            _set_path(flag_tree, dotted.split("."), value)
    tree = _merge(tree, flag_tree)
    try:
        return Settings.model_validate(tree)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}" for err in exc.errors()
        )
        raise ConfigError(f"invalid configuration: {problems}") from exc
