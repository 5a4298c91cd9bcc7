"""``dacm ingest``: station feeds in, merged observations out per region.

Readers, one thread each, only receive: UDP datagrams and TCP streams of
ATOM-GRID records, SBS-1 BaseStation streams (as a client of a station's
port 30003 or as the server stations connect to), readsb/dump1090
aircraft.json polled over HTTP or read from a file, and records published on
``dacm/feed/{station}``. Each hands what it got to its station's bounded
queue; the main loop drains the queues round robin, parses, merges and
publishes batches per region. Every dropped record is counted by reason.
"""

from __future__ import annotations

import json
import logging
import select
import socket
import struct
import sys
import threading
import time
import urllib.request
from pathlib import Path

import zenoh
from prometheus_client import Counter, Gauge, Histogram

from services.common.config import Settings, StationConfig
from services.common.keys import Keys
from services.common.logs import log
from services.common.runtime import instance_id, settle_gc
from services.common.schemas import FEED_KEPT_S, ObsBatch, StationStatus, Surveillance, encode
from services.common.session import open_session
from services.ingest.aircraft_json import parse_document
from services.ingest.datagram_auth import AuthError, Verifier
from services.ingest.merge import Merger, MergeSettings
from services.ingest.parse import RecordError, parse_records, split_datagram
from services.ingest.sbs import SbsDecoder
from services.ingest.stations import Stations
from services.ingest.tcp_intake import StreamLines, TcpIntake

logger = logging.getLogger("dacm.ingest")

RECORDS = Counter("dacm_ingest_records_total", "Station records received", ["station"])
DROPPED = Counter("dacm_ingest_dropped_total", "Records dropped, by reason", ["reason"])
PUBLISHED = Counter("dacm_ingest_published_total", "Observations published")
HELD = Histogram("dacm_ingest_held_seconds",
                 "Per published batch, how long its longest-held record was in ingest (receipt to publish)",
                 buckets=(0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0))
"""Ingest's own share of a record's way to the tracker: one observation per batch (up to 1000
records) keeps it cheap at 250,000 records/s, and the oldest record is the tail's."""
DELAY = Gauge("dacm_ingest_station_delay_seconds", "Estimated delay D_t per station", ["station"])
LAST_SEEN = Gauge("dacm_ingest_station_last_seen_seconds", "Epoch of the last record", ["station"])
RATE = Gauge("dacm_ingest_station_rate_hz", "Records per second per station", ["station"])
QUARANTINED = Gauge("dacm_ingest_station_quarantined", "1 while a station is quarantined", ["station"])
DRAIN_BUDGET = 16
"""Queue entries (datagrams, reads) taken per pass, round robin over the stations. Small,
so that a burst (a station's whole picture in one go) is merged between flushes rather
than holding them up: what was merged before it goes out on time."""
UDP_BURST = 2 * DRAIN_BUDGET
"""Datagrams read per pass of the main loop, between merges of DRAIN_BUDGET entries: more
than a pass merges, so a backlog moves into the stations' own queues (each bounded, and
fair) rather than overflowing the kernel's one buffer for all of them."""
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
"""Linux's SO_TIMESTAMPNS (35 in include/uapi/asm-generic/socket.h, also SCM_TIMESTAMPNS:
socket(7)): each datagram comes with the kernel's receive time as a struct timespec. Python's
socket module does not name it."""
STAMP_SPACE = socket.CMSG_SPACE(16) if hasattr(socket, "CMSG_SPACE") else 0


def stamp_arrivals(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram's arrival (Linux); False where it cannot.

    A datagram's age then counts from when it reached this host, not from when ingest got to
    it: the wait in the socket buffer is ingest's own (``queue_wait_s``), not its station's."""
    if not sys.platform.startswith("linux") or not STAMP_SPACE:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def kernel_time(ancillary: list[tuple[int, int, bytes]]) -> float:
    """The kernel's receive time in a datagram's ancillary data (now, where there is none)."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = struct.unpack("qq", data[:16])
            return sec + nsec * 1e-9
    return time.time()


SURVEILLANCE_PERIOD_S = 0.25
"""Ingest says it runs, and how its stations are, this often (from its main loop: a frozen
ingest goes silent)."""
LIVE_S = 2.0
"""Aircraft whose last accepted report is this recent are heard now (the deaf-station check)."""
STATUS_LINE = "!STATUS"
"""``!STATUS <epoch>``: a station's keep-alive line, sent while it hears no aircraft."""


class Ingest:
    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        cfg = settings.ingest
        self.keys = Keys(settings.zenoh.prefix)
        self.stations = Stations(cfg.stations, cfg.quarantine_ratio, cfg.quarantine_min,
                                 cfg.quarantine_s, cfg.station_queue, cfg.deaf_after_s, cfg.deaf_aircraft,
                                 cfg.deaf_radius_fraction)
        self.merger = Merger(MergeSettings(cfg.duplicate_window_s, cfg.max_age_s,
                                           cfg.max_future_s, settings.grid.tile_deg))
        self.sbs = {c.id: SbsDecoder(c.id) for c in cfg.stations if c.format == "sbs"}
        self.lock = threading.Lock()
        self.threads: list[threading.Thread] = []
        self.udp_port = 0
        self.kernel_stamps = False
        self.tcp_port = 0
        self.verifier = Verifier()
        self.instance = instance_id()
        self.published: dict[str, float] = {}
        """Region -> when this instance last sent observations to it (said in ``surveillance``)."""
        for c in cfg.stations:
            if not c.everywhere and not c.placed:
                log(logger, logging.WARNING, "station has no position and range: it covers no "
                    "drone's protection (give it lat, lon and range_m)", station=c.id)
            if c.format == "atom" and c.insecure:
                log(logger, logging.WARNING, "station known by its source address only (insecure): "
                    "forged datagrams can feed it or get it quarantined", station=c.id, source=c.source)

    # -- intake (reader threads) ---------------------------------------------------------
    def drop(self, reason: str, n: int = 1) -> None:
        DROPPED.labels(reason).inc(n)

    def take(self, station: StationConfig, kind: str, items: list, now: float) -> None:
        """Queue one datagram's (or read's) records for the station, as one entry."""
        with self.lock:
            over = self.stations.enqueue(station.id, [(kind, items, now)], now, len(items))
        RECORDS.labels(station.id).inc(len(items))
        if over:
            self.drop("flow_control", over)

    def take_records(self, station: StationConfig | None, data: bytes, now: float) -> None:
        """ATOM-GRID records of one datagram or feed sample, from a known station only."""
        if station is None:
            self.drop("unknown_source")
            return
        try:
            lines = split_datagram(data)
        except RecordError as err:
            self.drop(err.reason)
            return
        if lines and lines[0].startswith(STATUS_LINE):  # keep-alives lead, records follow
            with self.lock:
                self.stations.heard(station.id, now)
            lines = [ln for ln in lines if not ln.startswith(STATUS_LINE)]
        if lines:
            self.take(station, "atom", lines, now)

    def handle_datagram(self, data: bytes, source_ip: str, now: float) -> None:
        """A sealed datagram names its station and proves it (datagram_auth); a plain one is
        known by its source address, for ``insecure`` stations only."""
        if data.startswith(b"#DACM1 "):
            try:
                opened = self.verifier.open(data, self.stations.key_of, now)
            except AuthError as err:
                self.drop(err.reason)  # never counted against the station it claims to be
                return
            self.take_records(self.stations.by_id[opened.station], opened.body, now)
            return
        station = self.stations.by_address(source_ip, "atom", datagram=True)
        if station is None and self.stations.by_address(source_ip, "atom") is not None:
            self.drop("unauthenticated")
            return
        self.take_records(station, data, now)

    def handle_feed(self, key: str, payload: bytes, now: float) -> None:
        self.take_records(self.stations.by_feed_key(self.keys.last_chunk(key)), payload, now)

    def read_stream(self, sock: socket.socket, station: StationConfig, stop: threading.Event) -> None:
        """An outbound stream of lines (an SBS station's server); inbound ones are TcpIntake's."""
        sock.settimeout(0.5)
        lines = StreamLines(station, self.by_credential, self.drop)
        try:
            while not stop.is_set():
                try:
                    chunk = sock.recv(65536)
                except TimeoutError:
                    continue
                if not chunk:
                    return
                texts, keep = lines.feed(chunk)
                if texts:
                    self.take(station, station.format, texts, time.time())
                if not keep:
                    return
        except OSError:
            return
        finally:
            sock.close()

    def by_address(self, ip: str) -> StationConfig | None:
        return self.stations.by_address(ip, "atom") or self.stations.by_address(ip, "sbs")

    def by_credential(self, token: str) -> StationConfig | None:
        return self.stations.by_credential(token, "atom") or self.stations.by_credential(token, "sbs")

    def sbs_client(self, station: StationConfig, stop: threading.Event) -> None:
        host, _, port = station.connect.rpartition(":")
        while not stop.is_set():
            try:
                sock = socket.create_connection((host, int(port)), timeout=2.0)
            except OSError as err:
                log(logger, logging.WARNING, "station connection failed", station=station.id,
                    error=str(err))
                stop.wait(2.0)
                continue
            log(logger, logging.INFO, "station connected", station=station.id, address=station.connect)
            self.read_stream(sock, station, stop)
            stop.wait(1.0)

    def poll_json(self, station: StationConfig, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                if station.url.startswith(("http://", "https://")):
                    with urllib.request.urlopen(station.url, timeout=5) as resp:
                        data = resp.read(16 << 20)
                else:
                    data = Path(station.url).read_bytes()
                self.take(station, "json", [data], time.time())
            except OSError as err:
                self.drop("unreachable")
                log(logger, logging.WARNING, "aircraft.json unreachable", station=station.id,
                    error=str(err))
            stop.wait(station.poll_s)

    def spawn(self, target, *args) -> None:
        t = threading.Thread(target=target, args=args, daemon=True)
        t.start()
        self.threads.append(t)

    # -- merge (main loop) ---------------------------------------------------------------
    def process(self, now: float) -> int:
        with self.lock:
            entries, stale = self.stations.drain(DRAIN_BUDGET, now, self.settings.ingest.queue_wait_s)
        if stale:
            self.drop("overload", stale)
        n = 0
        merger, stations = self.merger, self.stations
        dropped: dict[str, int] = {}

        def drop(reason: str, count: int = 1) -> None:
            dropped[reason] = dropped.get(reason, 0) + count

        late_s = self.settings.ingest.late_s
        for station_id, (kind, items, rx_t) in entries:
            n += len(items)
            if stations.quarantined(station_id, now):
                drop("quarantined", len(items))
                continue
            cfg = stations.by_id[station_id]
            may_start = not stations.on_probation(station_id, now)
            at = (cfg.lat, cfg.lon) if cfg.lat is not None and cfg.lon is not None else None
            # aircraft.json lists aircraft last heard a while ago as a matter of course.
            late = late_s if kind != "json" else float("inf")
            if kind == "atom":
                self._merge_atom(station_id, items, rx_t, now, at, cfg.range_m, may_start, late, drop)
                continue
            for payload in items:
                try:
                    if kind == "sbs":
                        obs = self.sbs[station_id].feed(payload, rx_t)
                        if obs is not None and obs.t == rx_t and cfg.delay_s:
                            obs.t = rx_t - cfg.delay_s  # untimed: compensate the known delay
                        observations = [obs] if obs is not None else []
                    else:
                        observations, skipped = parse_document(payload, station_id, rx_t)
                        for reason in skipped:
                            drop(reason)
                except RecordError as err:
                    drop(err.reason)
                    continue
                for obs in observations:
                    delay = rx_t - obs.t
                    outcome = ("late" if delay > late else
                               "future" if stations.stamped_ahead(station_id, delay) else
                               merger.offer(obs, now, at, cfg.range_m, may_start))
                    stations.judged(station_id, outcome, delay, now)
                    if outcome != "accepted":
                        drop(outcome)
        for station_id in merger.overturned:  # its accepted report was outvoted by later copies
            if station_id in stations.health:
                stations.judged(station_id, "outvoted", 0.0, now)
        merger.overturned.clear()
        for reason, count in dropped.items():  # one metric update per reason and pass
            self.drop(reason, count)
        return n

    def _merge_atom(self, station_id: str, lines: list[str], rx_t: float, now: float,
                    at: tuple[float, float] | None, range_m: float, may_start: bool, late: float,
                    drop) -> None:
        """One datagram's ATOM-GRID records: copies of what was merged go first (a look-up each),
        the rest is parsed and merged as columns. Its records are judged against their station's
        delay floor as it stood when the datagram was taken (they arrived together)."""
        merger, stations = self.merger, self.stations
        fresh, raws, copies = merger.take_copies(lines, station_id)
        if copies:
            drop("duplicate", copies)
        observations, index, refused = parse_records(fresh, station_id, rx_t)
        for reason in refused:
            drop(reason)
        verdicts = [""] * len(observations)
        delays = [rx_t - o.t for o in observations]
        offered, offered_raws, where = [], [], []
        for k, (obs, delay) in enumerate(zip(observations, delays, strict=True)):
            if delay > late:
                verdicts[k] = "late"
            elif stations.stamped_ahead(station_id, delay):
                verdicts[k] = "future"
            else:
                offered.append(obs)
                offered_raws.append(raws[index[k]])
                where.append(k)
        for k, outcome in zip(where, merger.offer_many(offered, now, at, range_m, may_start, offered_raws),
                              strict=True):
            verdicts[k] = outcome
        stations.judged_many(station_id, verdicts, delays, now, copies)
        for outcome in verdicts:
            if outcome != "accepted":
                drop(outcome)

    def flush(self, session, now: float) -> None:
        for region, batch in self.merger.take_batches().items():
            for i in range(0, len(batch), 1000):
                part = batch[i:i + 1000]
                session.put(self.keys.obs(region), encode(ObsBatch(t=now, region=region, obs=part,
                                                                   instance=self.instance)))
                PUBLISHED.inc(len(part))
                HELD.observe(max(0.0, time.time() - min(o.rx_t or now for o in part)))
            self.published[region] = now
        self.merger.expire(now)
        for st in self.stations.status(now):
            DELAY.labels(st["id"]).set(st["delay_s"])
            LAST_SEEN.labels(st["id"]).set(st["last_seen"])
            RATE.labels(st["id"]).set(st["rate_hz"])
            QUARANTINED.labels(st["id"]).set(1 if st["quarantined"] else 0)

    def surveillance(self, now: float) -> bytes:
        """This ingest's word that it runs, with each station's health and coverage."""
        silent = self.settings.ingest.station_silent_s
        out = []
        with self.lock:
            if self.stations.quiet(now):  # a healthy grid pays nothing
                self.stations.check_hearing(now, *self.merger.live(now, LIVE_S))
            for c in self.settings.ingest.stations:
                healthy, why = self.stations.judge_health(c.id, now, silent)
                out.append(StationStatus(id=c.id, healthy=healthy, reason=why, lat=c.lat, lon=c.lon,
                                         range_m=c.range_m, everywhere=c.everywhere))
        self.published = {r: t for r, t in self.published.items() if now - t <= FEED_KEPT_S}
        return encode(Surveillance(t=now, instance=self.instance, stations=out, published=self.published))

    def status(self, now: float) -> bytes:
        with self.lock:
            stations = self.stations.status(now)
        return json.dumps({"t": now, "stations": stations,
                           "dropped": dict(self.merger.dropped)}).encode()

    def run(self, stop: threading.Event, ready: threading.Event | None = None) -> None:
        cfg = self.settings.ingest
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        udp.bind((cfg.udp_host, cfg.udp_port))
        udp.settimeout(0.2)
        self.udp_port = udp.getsockname()[1]
        self.kernel_stamps = stamp_arrivals(udp)
        tcp = None
        if cfg.tcp_port:
            tcp = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            tcp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            tcp.bind((cfg.tcp_host, cfg.tcp_port))
            tcp.listen(64)
            self.tcp_port = tcp.getsockname()[1]
        log(logger, logging.INFO, "ingest listening", udp=f"{cfg.udp_host}:{self.udp_port}",
            tcp=f"{cfg.tcp_host}:{self.tcp_port}" if tcp else "", stations=len(cfg.stations))
        with open_session(self.settings.zenoh) as session:
            token = session.liveliness().declare_token(self.keys.alive("ingest", self.instance))
            feed = session.declare_subscriber(
                self.keys.feed("*"), lambda s: self.handle_feed(str(s.key_expr), s.payload.to_bytes(), time.time()))
            status_q: list[zenoh.Query] = []
            status = session.declare_queryable(self.keys.ingest_status(), status_q.append)
            udp.setblocking(False)  # read by the main loop itself (see read_udp)
            if tcp is not None:
                intake = TcpIntake(tcp, self.by_address, self.by_credential,
                                   lambda st, texts, now: self.take(st, st.format, texts, now), self.drop,
                                   cfg.tcp_max_connections, cfg.tcp_first_line_s, cfg.tcp_idle_s)
                self.spawn(intake.run, stop)
            for station in cfg.stations:
                if station.format == "sbs" and station.connect:
                    self.spawn(self.sbs_client, station, stop)
                if station.format == "json" and station.url:
                    self.spawn(self.poll_json, station, stop)
            if ready:
                ready.set()
            settle_gc()
            next_flush = time.time() + cfg.batch_interval_s
            next_status = 0.0
            try:
                while not stop.is_set():
                    now = time.time()
                    if now >= next_status:
                        session.put(self.keys.surveillance(self.instance), self.surveillance(now))
                        next_status = now + SURVEILLANCE_PERIOD_S
                    received = self.read_udp(udp, UDP_BURST)
                    if not self.process(now) and not received:
                        select.select([udp], [], [], min(0.01, max(0.0, next_flush - now)))
                    now = time.time()
                    while status_q:
                        query = status_q.pop()
                        query.reply(self.keys.ingest_status(), self.status(now))
                    if now >= next_flush:
                        self.flush(session, now)
                        next_flush = now + cfg.batch_interval_s
            finally:
                stop.set()
                status.undeclare()
                feed.undeclare()
                token.undeclare()
                udp.close()
                if tcp is not None:
                    tcp.close()
                for t in self.threads:
                    t.join(timeout=2)

    def read_udp(self, sock: socket.socket, budget: int) -> int:
        """Up to ``budget`` datagrams waiting on the (non-blocking) socket, taken in by the main
        loop itself. A reader thread, as it was, got the interpreter lock back only once per
        switch interval (5 ms) while the merge held it, so it took one datagram per 5 ms and
        the kernel's buffer overflowed at a fraction of what the merge could do."""
        n = 0
        stamped = self.kernel_stamps
        while n < budget:
            try:
                if stamped:
                    data, ancillary, _flags, (ip, _port) = sock.recvmsg(65535, STAMP_SPACE)
                else:
                    data, (ip, _port) = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.drop("receive_error")
                break
            self.handle_datagram(data, ip, kernel_time(ancillary) if stamped else time.time())
            n += 1
        return n


def run(settings: Settings, stop: threading.Event) -> None:
    Ingest(settings).run(stop)

