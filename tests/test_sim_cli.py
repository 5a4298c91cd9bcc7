"""``dacm sim run`` and ``dacm sim montecarlo`` as a user runs them: table, JSON, plots, .daa."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "tests" / "scenarios" / "live-head-on.toml"


def dacm(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)


def test_run_writes_table_report_plots_and_daa(tmp_path) -> None:
    out = dacm("sim", "run", str(SCENARIO), "--out", str(tmp_path), "--daa")
    assert out.returncode == 0, out.stderr
    header, _rule, line = out.stdout.splitlines()[:3]
    assert header.split()[:2] == ["scenario", "NMAC"] and line.split()[0] == "live-head-on"
    assert "x real time" in out.stdout
    report = json.loads((tmp_path / "live-head-on.json").read_text())
    s = report["scenarios"][0]
    assert s["los_unresolved"] == 1 and s["los"] == 0 and s["lead_times_s"]
    assert {p["a"] for p in s["pairs"]} >= {"g1", "parallel"}
    for name in ("live-head-on-map.png", "live-head-on-separation.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    daa = (tmp_path / "live-head-on-unresolved.daa").read_text().splitlines()
    assert daa[0].startswith("NAME") and daa[2].split(",")[0] == "g1"


def test_montecarlo_aggregates_over_seeds(tmp_path) -> None:
    out = dacm("sim", "montecarlo", str(SCENARIO), "--runs", "3", "--out", str(tmp_path / "mc.json"))
    assert out.returncode == 0, out.stderr
    body = json.loads((tmp_path / "mc.json").read_text())
    assert body["runs"] == 3 and body["los_unresolved"] == 3 and body["nmacs"] == 0
    assert "3/3" in out.stderr  # the progress bar's last state


def test_bad_scenario_is_refused_naming_the_field(tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nduration_s = -5\n[[drones]]\nid = "a"\nroute = [[0, 0, 0]]\n')
    out = dacm("sim", "run", str(bad))
    assert out.returncode == 2 and "duration_s" in out.stderr and "bad.toml" in out.stderr


def test_simulated_stations_range_drop_latency_and_noise() -> None:
    """Over real UDP on loopback: who hears, what arrives, when."""
    import socket
    import time

    from services.common.geodesy import haversine_scalar_m
    from services.sim.station import SimulatedStations, StationModel

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    models = [StationModel("near", 47.0, 8.0, 5_000, 0.0, 0.3, 10.0),
              StationModel("far", 48.0, 8.0, 5_000, 0.0, 0.0, 0.0),       # out of range
              StationModel("deaf", 47.0, 8.0, 0, 1.0 - 1e-12, 0.0, 0.0)]  # drops everything
    st = SimulatedStations(rx.getsockname(), models, seed=1)
    sent = time.time()
    heard = st.report(47.01, 8.0, lambda la, lo: f"{la:.7f},{lo:.7f}".encode(), sent)
    assert heard == 1
    rx.settimeout(0.1)
    with pytest.raises(socket.timeout):
        rx.recv(100)  # nothing before the latency
    while st.queue:
        st.flush(time.time())
        time.sleep(0.01)
    rx.settimeout(2.0)
    lat, lon = map(float, rx.recv(100).decode().split(","))
    assert time.time() - sent >= 0.3
    moved = haversine_scalar_m(47.01, 8.0, lat, lon)
    assert 0 < moved < 60  # 10 m sigma noise
    st.close()
    rx.close()


def test_a_sealed_station_sends_several_aircraft_of_one_tick_that_ingest_all_opens() -> None:
    """Each sealed datagram's counter must rise: three aircraft reported in one tick went out
    with one counter, and ingest refused all but the first as replays."""
    import socket
    import time

    from services.ingest.datagram_auth import Verifier
    from services.sim.station import SimulatedStations

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    key = bytes.fromhex("7c" * 32)
    st = SimulatedStations(rx.getsockname(), [], sealed_as=("side", key))
    now = time.time()
    for k in range(3):
        st.report(47.0, 8.0, lambda la, lo, k=k: f"AC{k}".encode(), now)
    verifier = Verifier()
    bodies = []
    while len(bodies) < 3:
        data = rx.recv(2000)
        opened = verifier.open(data, lambda s: key if s == "side" else None, time.time())
        if not opened.body.startswith(b"!STATUS"):
            bodies.append(opened.body)
    assert bodies == [b"AC0", b"AC1", b"AC2"]
    st.close()
    rx.close()
