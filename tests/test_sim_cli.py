"""``dacm sim run`` and ``dacm sim montecarlo`` as a user runs them: table, JSON, plots, .daa."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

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
