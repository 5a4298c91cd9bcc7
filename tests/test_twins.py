"""The twin table: smoothing, fusion with telemetry, coasting, expiry, border handoff."""

from __future__ import annotations

import numpy as np
import pytest

from services.common.config import TrackerConfig
from services.common.geodesy import destination, haversine_m, region_of
from services.common.schemas import Observation, Telemetry
from services.tracker.shards import Election, Ownership, parse_shard, shard_of
from services.tracker.twins import TwinTable


def obs(t: float, ident: str, lat: float, lon: float, alt: float = 10_000.0, gs: float = 120.0,
        trk: float = 60.0, source: str = "adsb") -> Observation:
    return Observation(t=t, id=ident, source=source, lat=lat, lon=lon, alt_m=alt, gs_ms=gs,
                       track_deg=trk, stations=["s"], rx_t=t)


def test_twin_smooths_noisy_positions_of_a_moving_aircraft() -> None:
    """On a straight 120 m/s flight with 15 m noise the twin is nearer the truth than the data."""
    rng = np.random.default_rng(1)
    table = TwinTable(TrackerConfig())
    raw_err, twin_err = [], []
    for k in range(120):
        t = 1_000.0 + k
        lat, lon = destination(47.0, 8.0, 60.0, 120.0 * k)
        n_lat, n_lon = destination(lat, lon, rng.uniform(0, 360), abs(rng.normal(0, 15.0)))
        table.observe(obs(t, "ABC123", float(n_lat), float(n_lon)))
        if k >= 20:
            tw = table.twin("ABC123", t)
            raw_err.append(float(haversine_m(n_lat, n_lon, lat, lon)))
            twin_err.append(float(haversine_m(tw.lat, tw.lon, lat, lon)))
    raw_rmse = float(np.sqrt(np.mean(np.square(raw_err))))
    twin_rmse = float(np.sqrt(np.mean(np.square(twin_err))))
    assert twin_rmse < 0.7 * raw_rmse, (twin_rmse, raw_rmse)
    # Flown 14 km: the frame was moved under the twin, and it still matches.
    assert table.updates[table.index["ABC123"]] == 120


def test_many_twins_in_one_batch_and_repeats_in_rounds() -> None:
    table = TwinTable(TrackerConfig(), capacity=4)
    batch = [obs(10.0, f"T{i}", 47.0 + i * 0.01, 8.0) for i in range(50)]
    batch += [obs(11.0, "T0", 47.0, 8.001), obs(12.0, "T0", 47.0, 8.002)]
    assert table.observe_batch(batch) == 52
    assert len(table) == 50 and table.capacity >= 50
    assert table.updates[table.index["T0"]] == 3
    assert table.observe_batch([obs(9.0, "T1", 47.01, 8.0)]) == 0 and table.rejected == 1


def test_telemetry_fuses_into_the_transponders_twin_and_grid_reports_give_the_offset() -> None:
    table = TwinTable(TrackerConfig())
    table.register_drone("d1", "EC0001")
    lat0, lon0 = 47.0, 8.0
    for k in range(20):  # the drone flies east at 10 m/s; telemetry at 5 Hz
        t = 100.0 + 0.2 * k
        lat, lon = destination(lat0, lon0, 90.0, 10.0 * 0.2 * k)
        table.observe_telemetry(Telemetry(t=t, drone="d1", lat=float(lat), lon=float(lon),
                                          alt_m=500.0, ve=10.0, vn=0.0, vu=0.0))
    # The grid hears it 1 s late, 6 m north of where its own GPS says it was then.
    lat, lon = destination(lat0, lon0, 90.0, 10.0 * 2.0)
    g_lat, g_lon = destination(lat, lon, 0.0, 6.0)
    grid = obs(102.0, "EC0001", float(g_lat), float(g_lon), alt=503.0, gs=10.0, trk=90.0, source="ec")
    grid.rx_t = 103.0
    assert table.observe_batch([grid]) == 0  # fresh telemetry: the report measures the offset only
    assert list(table.index) == ["EC0001"] and table.drone[table.index["EC0001"]] == "d1"
    off = table.offsets["d1"]
    assert off.north_m == pytest.approx(6.0, abs=0.05) and off.east_m == pytest.approx(0.0, abs=0.05)
    assert off.up_m == pytest.approx(3.0) and off.grid_delay_s == pytest.approx(1.0)
    # Telemetry gone stale: grid reports fuse into the twin again.
    late = obs(110.0, "EC0001", float(g_lat), float(g_lon), alt=500.0, gs=0.0, trk=0.0, source="ec")
    assert table.observe_batch([late]) == 1
    assert table.twin("EC0001", 110.0).source == "telemetry"  # the finest source seen


def test_coasting_then_removal() -> None:
    table = TwinTable(TrackerConfig(coast_s=3.0, timeout_s=10.0))
    table.observe(obs(0.0, "A", 47.0, 8.0))
    assert not table.twin("A", 2.0).coasting
    coasting = table.twin("A", 5.0)
    assert coasting.coasting and coasting.sigma_h_m > table.twin("A", 2.0).sigma_h_m
    assert table.expire(9.0) == [] and table.expire(10.5) == ["A"] and len(table) == 0


def test_a_twin_crossing_a_border_keeps_its_filter_state() -> None:
    cfg = TrackerConfig()
    west, east = TwinTable(cfg), TwinTable(cfg)
    # Eastbound at 200 m/s along 47.5 N, crossing 9 E (n47e008 -> n47e009).
    start_lon = 8.9
    positions = [destination(47.5, start_lon, 90.0, 200.0 * k) for k in range(60)]
    crossed = None
    for k, (lat, lon) in enumerate(positions):
        o = obs(float(k), "4B0000", float(lat), float(lon), gs=200.0, trk=90.0)
        table = west if lon < 9.0 else east
        if lon >= 9.0 and crossed is None:
            crossed = k
            # The first report in the new region reaches the east shard before the handoff.
            east.observe(o)
            handoff = west.export("4B0000", region_of(lat, lon))
            west.remove("4B0000")
            assert east.adopt(handoff)
            continue
        table.observe(o)
    assert crossed is not None and "4B0000" not in west.index
    row = east.index["4B0000"]
    assert east.updates[row] == 60  # nothing restarted: every update counted once
    tw = east.twin("4B0000", 59.0)
    assert tw.ve == pytest.approx(200.0, abs=2.0)
    assert tw.sigma_h_m < 10.0  # a cold twin would carry its first 15 m measurement noise
    lat, lon = positions[-1]
    assert float(haversine_m(tw.lat, tw.lon, lat, lon)) < 5.0
    # A shard that tracked the twin all along keeps its own state.
    assert not east.adopt(west_export_like(east, "4B0000"))


def west_export_like(table: TwinTable, ident: str):
    h = table.export(ident, "n47e009")
    h.t -= 5.0
    return h


def test_ownership_and_shards() -> None:
    regions = [f"n{la:02d}e{lo:03d}" for la in range(40, 50) for lo in range(0, 20)]
    owners = [[k for k in range(3) if Ownership(frozenset(), (k, 3)).owns(r)] for r in regions]
    assert all(len(o) == 1 for o in owners)  # each region has exactly one shard
    counts = np.bincount([o[0] for o in owners])
    assert counts.min() > 40  # roughly even
    assert shard_of("n47e008", 3) == shard_of("n47e008", 3)
    own = Ownership(frozenset({"n47e008"}))
    assert own.owns("n47e008") and not own.owns("n47e009") and own.subscriptions() == ["n47e008"]
    assert Ownership(frozenset({"*"})).owns("s10w100")
    assert parse_shard("1/4") == (1, 4)
    for bad in ("4/4", "x", "1/0"):
        with pytest.raises(ValueError):
            parse_shard(bad)


def test_election_oldest_live_member_is_active() -> None:
    a = Election("0001-a")
    b = Election("0002-b")
    a.join("0002-b")
    b.join("0001-a")
    assert a.active and not b.active
    b.leave("0001-a")
    assert b.active
    b.join("0000-x")
    assert not b.active


def test_a_deleted_registration_leaves_its_transponders_twin_unregistered() -> None:
    from services.common.config import TrackerConfig
    from services.common.schemas import Observation
    from services.tracker.twins import TwinTable

    table = TwinTable(TrackerConfig())
    table.register_drone("d1", "EC0009")
    table.observe(Observation(t=1.0, id="EC0009", source="ec", lat=47.0, lon=8.0, alt_m=600.0,
                              gs_ms=5.0, track_deg=0.0))
    assert table.twin("EC0009", 1.0).drone == "d1"
    table.forget_drone("d1")
    assert table.twin("EC0009", 1.0).drone is None


def test_published_columns_are_the_twins_predicted_by_the_filter_and_decode_as_twin_batches() -> None:
    """The columns a shard publishes (position and variance predicted alone) equal the full
    filter prediction (batch.predict), their bytes are those of a TwinBatch of Twin messages,
    and they decode, twin for twin, into what the table's per-twin path gives."""
    from services.common.geodesy import from_enu
    from services.common.schemas import TwinBatch, decode, encode, keyed
    from services.tracker import batch

    table = TwinTable(TrackerConfig())
    table.register_drone("d1", "EC0001")
    for k in range(5):  # three twins in n47e008, one in n47e009; one coasting, one a drone's
        t = 1_000.0 + k
        table.observe_batch([obs(t, "A", 47.5, 8.5), obs(t, "B", 47.6, 8.6, source="mlat"),
                             obs(t, "C", 47.2, 9.5), obs(t, "EC0001", 47.3, 8.2, alt=600.0, gs=10.0)]
                            + ([obs(t, "D", 47.1, 8.1)] if k == 0 else []))
    now = 1_004.7
    columns = table.columns(now)
    assert sorted(columns) == ["n47e008", "n47e009"]
    assert sorted(columns["n47e008"].ids) == ["A", "B", "D", "EC0001"]
    rows = np.array([table.index[i] for i in columns["n47e008"].ids])
    x, P = batch.predict(table.x[rows], table.P[rows], now - table.t[rows], table.accel[rows])
    lat, lon, alt = from_enu(x[:, :, 0], table.origin[rows, 0], table.origin[rows, 1], table.origin[rows, 2])
    cols = columns["n47e008"]
    np.testing.assert_allclose(cols.lat, lat, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cols.alt, alt, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cols.sigma_h, np.sqrt(np.maximum(P[:, 0, 0], P[:, 1, 0])), rtol=1e-12)
    np.testing.assert_allclose(cols.sigma_v, np.sqrt(P[:, 2, 0]), rtol=1e-12)
    got = decode(cols.encode(), TwinBatch)
    assert cols.encode() == encode(TwinBatch(t=now, region="n47e008", twins=got.twins))
    assert cols.encode(shedding=True) == encode(TwinBatch(t=now, region="n47e008", twins=got.twins, shedding=True))
    by_id = {tw.id: tw for tw in got.twins}
    assert by_id["D"].coasting and not by_id["A"].coasting
    assert by_id["B"].source == "mlat" and by_id["EC0001"].drone == "d1" and by_id["A"].updates == 5
    assert by_id["A"] == table.twin("A", now)
    assert sorted(cols.without({"D", "A"}).ids) == ["B", "EC0001"]
    assert decode(cols.without({"D", "A"}).encode(), TwinBatch).twins == [by_id[i] for i in cols.ids if i in ["B", "EC0001"]]
    # People and REST clients get keyed twins, not the wire's arrays.
    assert keyed(got)["twins"][0]["id"] == got.twins[0].id
