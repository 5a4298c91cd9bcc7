"""``dacm ingest``: UDP station records in, merged observations out per region."""

from __future__ import annotations

import logging
import socket
import threading
import time

from prometheus_client import Counter, Gauge

from services.common.config import Settings
from services.common.keys import Keys
from services.common.logs import log
from services.common.runtime import instance_id
from services.common.schemas import ObsBatch, encode
from services.common.session import open_session
from services.ingest.merge import Merger, MergeSettings
from services.ingest.parse import RecordError, parse_record, split_datagram

logger = logging.getLogger("dacm.ingest")

RECORDS = Counter("dacm_ingest_records_total", "Station records received", ["station"])
DROPPED = Counter("dacm_ingest_dropped_total", "Records dropped, by reason", ["reason"])
PUBLISHED = Counter("dacm_ingest_published_total", "Observations published")
DELAY = Gauge("dacm_ingest_station_delay_seconds", "Last delay D_t per station", ["station"])
LAST_SEEN = Gauge("dacm_ingest_station_last_seen_seconds", "Epoch of the last record", ["station"])


class Ingest:
    """The shell: reads datagrams, hands records to the merge core, publishes batches."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        cfg = settings.ingest
        self.keys = Keys(settings.zenoh.prefix)
        self.by_source = {s.source: s.id for s in cfg.stations}
        self.merger = Merger(MergeSettings(cfg.duplicate_window_s, cfg.max_age_s,
                                           cfg.max_future_s, settings.grid.tile_deg))

    def handle_datagram(self, data: bytes, source_ip: str, now: float) -> None:
        station = self.by_source.get(source_ip)
        if station is None:
            DROPPED.labels("unknown_source").inc()
            return
        try:
            lines = split_datagram(data)
        except RecordError as err:
            DROPPED.labels(err.reason).inc()
            return
        for line in lines:
            RECORDS.labels(station).inc()
            try:
                obs = parse_record(line, station, now)
            except RecordError as err:
                DROPPED.labels(err.reason).inc()
                continue
            DELAY.labels(station).set(now - obs.t)
            LAST_SEEN.labels(station).set(now)
            outcome = self.merger.offer(obs, now)
            if outcome != "accepted":
                DROPPED.labels(outcome).inc()

    def run(self, stop: threading.Event, ready: threading.Event | None = None) -> None:
        cfg = self.settings.ingest
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        sock.bind((cfg.udp_host, cfg.udp_port))
        sock.settimeout(min(cfg.batch_interval_s, 0.05))
        log(logger, logging.INFO, "ingest listening", udp=f"{cfg.udp_host}:{sock.getsockname()[1]}",
            stations=len(cfg.stations))
        with open_session(self.settings.zenoh) as session:
            token = session.liveliness().declare_token(self.keys.alive("ingest", instance_id()))
            if ready:
                ready.set()
            next_flush = time.time() + cfg.batch_interval_s
            try:
                while not stop.is_set():
                    try:
                        data, (ip, _port) = sock.recvfrom(65535)
                        self.handle_datagram(data, ip, time.time())
                    except TimeoutError:
                        pass
                    now = time.time()
                    if now >= next_flush:
                        self.flush(session, now)
                        next_flush = now + cfg.batch_interval_s
            finally:
                token.undeclare()
                sock.close()

    def flush(self, session, now: float) -> None:
        for region, batch in self.merger.take_batches().items():
            session.put(self.keys.obs(region), encode(ObsBatch(t=now, region=region, obs=batch)))
            PUBLISHED.inc(len(batch))
        self.merger.expire(now)


def run(settings: Settings, stop: threading.Event) -> None:
    Ingest(settings).run(stop)
