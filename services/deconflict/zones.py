"""Risk zones of ALGORITHM.md section 3: ICTD/PCTD, PcRz/IcRz and P_c, vectorised."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

NONE, PCRZ, ICRZ = 0, 1, 2
RISK_NAMES = ("none", "PcRz", "IcRz")


@dataclass(frozen=True)
class ZoneSettings:
    t_imminent_s: float = 2.5
    t_probable_s: float = 5.0
    emergency_distance_m: float = 15.0
    hover_speed_ms: float = 0.5
    """Below this a flight counts as hovering: its reaction times are halved."""


def zone_settings(cfg) -> ZoneSettings:
    """The zones' settings from the ``[deconflict]`` configuration (one place for the mapping)."""
    return ZoneSettings(cfg.t_imminent_s, cfg.t_probable_s, cfg.emergency_distance_m)


def travel_distances(speed_ms: ArrayLike, s: ZoneSettings) -> tuple[np.ndarray, np.ndarray]:
    """(ICTD, PCTD) per flight, with the emergency reaction distance as a floor.

    A hovering flight's times are halved (the paper's rule), so its zones would
    vanish without the floor; the floor keeps the PcRz band as wide, in
    proportion, as it is for a moving flight.
    """
    v = np.abs(np.asarray(speed_ms, dtype=float))
    factor = np.where(v < s.hover_speed_ms, 0.5, 1.0)
    ictd = np.maximum(v * s.t_imminent_s * factor, s.emergency_distance_m)
    ratio = s.t_probable_s / s.t_imminent_s
    pctd = np.maximum(v * s.t_probable_s * factor, s.emergency_distance_m * ratio)
    return ictd, pctd


def classify(distance_m: ArrayLike, ictd_sum: ArrayLike, pctd_sum: ArrayLike
             ) -> tuple[np.ndarray, np.ndarray]:
    """Risk code (NONE, PCRZ, ICRZ) and P_c per pair, linear in distance inside each band.

    IcRz: ``0 <= d <= ICTDsum``, ``P_c = 0.5 + 0.5 (ICTDsum - d) / ICTDsum`` in (0.5, 1].
    PcRz: ``ICTDsum < d <= PCTDsum``, ``P_c = 0.5 (PCTDsum - d) / (PCTDsum - ICTDsum)`` in [0, 0.5).
    """
    d, isum, psum = np.broadcast_arrays(np.asarray(distance_m, dtype=float), np.asarray(ictd_sum, dtype=float),
                                        np.asarray(pctd_sum, dtype=float))
    risk = np.full(d.shape, NONE, dtype=np.int64)
    p_c = np.zeros(d.shape)
    near = (d <= psum) | (d <= isum)  # most pairs of a cycle are farther: the bands of the rest alone
    if near.any():
        d, isum, psum = d[near], isum[near], psum[near]
        imminent = d <= isum
        with np.errstate(divide="ignore", invalid="ignore"):
            p_icrz = 0.5 + 0.5 * np.clip((isum - d) / isum, 0.0, 1.0)
            p_pcrz = 0.5 * np.clip((psum - d) / (psum - isum), 0.0, 1.0)
        risk[near] = np.where(imminent, ICRZ, PCRZ)
        p_c[near] = np.nan_to_num(np.where(imminent, p_icrz, p_pcrz))
    return risk, p_c
