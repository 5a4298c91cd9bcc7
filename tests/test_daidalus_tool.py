"""services.sim.daidalus: the DAIDALUS configuration it writes and the alert onsets it reads
(DAIDALUS itself runs only where its binary is built: ``python -m services.sim.daidalus``)."""

from __future__ import annotations

import pytest

from services.common.config import DeconflictConfig
from services.sim.daidalus import SUM_Z_SCORES, configuration, onsets

# The shape of ``DaidalusAlerting --echo --conf cd3d`` (v2.0.4), shortened.
BASE = """# Daidalus Object
# V-2.0.4
lookahead_time = 180.0 [s]
h_pos_z_score = 0.0
left_hdir = 180.0 [deg]
hysteresis_time = 5.0 [s]
persistence_time = 2.0 [s]
alerting_m = 2
alerting_n = 3
ownship_centric_alerting = true
alerters = CD3D
CD3D_alert_1_region = NEAR
CD3D_det_1_D = 5.0 [nmi]
"""


def test_the_configuration_has_our_lookahead_minima_and_two_levels_and_nothing_of_cd3d_s_alerter() -> None:
    cfg = DeconflictConfig(lookahead_s=60.0, resolve_horizon_s=30.0, separation_h_m=50.0, separation_v_m=15.0)
    text = configuration(BASE, cfg)
    lines = set(text.splitlines())
    assert "lookahead_time = 60.0 [s]" in lines and "left_hdir = 180.0 [deg]" in lines
    assert {"hysteresis_time = 0.0 [s]", "persistence_time = 0.0 [s]", "alerting_m = 0", "alerting_n = 0"} <= lines
    assert "CD3D" not in text and text.count("alerters =") == 1
    assert {"DACM_alert_1_region = FAR", "DACM_alert_1_alerting_time = 60.0 [s]",
            "DACM_alert_2_region = NEAR", "DACM_alert_2_alerting_time = 30.0 [s]",
            "DACM_det_1_D = 50.0 [m]", "DACM_det_2_H = 15.0 [m]",
            "DACM_load_core_detection_det_2 = gov.nasa.larcfm.ACCoRD.CDCylinder"} <= lines
    with pytest.raises(ValueError, match="not a DAIDALUS configuration"):
        configuration("lookahead_time = 1 [s]\n", cfg)


def test_onsets_are_the_first_sample_at_or_above_each_level() -> None:
    rows = [[f"{t:.1f}", " g0", " g1", " 1", f" {lvl}"] for t, lvl in
            [(0.0, 0), (58.3, 0), (58.4, 1), (60.0, 1), (88.4, 2), (89.0, 2), (95.0, 1)]]
    assert onsets(rows) == {1: 58.4, 2: 88.4}
    assert onsets([["0.0", "g0", "g1", "1", "0"]]) == {}
    with pytest.raises(ValueError, match="not a DaidalusAlerting row"):
        onsets([["0.0", "g0", "g1"]])


def test_with_sum_each_level_is_the_same_cylinder_as_wcv_taumod_sum_and_do_365a_z_scores() -> None:
    cfg = DeconflictConfig(lookahead_s=60.0, resolve_horizon_s=30.0, separation_h_m=50.0, separation_v_m=15.0)
    lines = configuration(BASE, cfg, sum_=True).splitlines()
    assert "h_pos_z_score = 1.5" in lines and "h_pos_z_score = 0.0" not in lines  # replaced where it was
    assert {f"{k} = {v}" for k, v in SUM_Z_SCORES.items()} <= set(lines)  # and added where it was not
    assert sum(ln.startswith("h_pos_z_score") for ln in lines) == 1
    for level in (1, 2):  # the separation cylinder, no time threshold
        assert {f"DACM_det_{level}_WCV_DTHR = 50.0 [m]", f"DACM_det_{level}_WCV_ZTHR = 15.0 [m]",
                f"DACM_det_{level}_WCV_TTHR = 0.0 [s]", f"DACM_det_{level}_WCV_TCOA = 0.0 [s]",
                f"DACM_load_core_detection_det_{level} = gov.nasa.larcfm.ACCoRD.WCV_TAUMOD_SUM"} <= set(lines)
    assert not any("CDCylinder" in ln or ln.startswith("DACM_det_1_D ") for ln in lines)
    assert "h_pos_z_score = 0.0" in configuration(BASE, cfg).splitlines()  # without SUM left alone
