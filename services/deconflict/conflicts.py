"""When does a relative path first lose separation? Exact for piecewise-linear paths, vectorised.

A loss of separation is horizontal distance under ``h`` *and* vertical under
``v`` at the same moment. Between two samples the relative motion of two
piecewise-linear paths is linear, so each segment's time inside the
horizontal disc (a quadratic) and inside the vertical band (linear) are exact
intervals; the first instant where both hold is the first conflict. The same
function serves the straight-line lookahead (one segment) and the sampled
intent paths of the resolution sweep (many).

The per-drone checks run on small arrays, where each numpy call costs more
than its arithmetic: the windows are written with as few calls as possible
(no masks for the degenerate cases: a segment with no horizontal motion gets
a tiny one, whose window is then the whole segment or nothing, exactly as it
should be).
"""

from __future__ import annotations

import numpy as np

_TINY_H2 = 1e-12
"""Squared horizontal motion of a segment below which it counts as still (m^2)."""
_TINY_V = 1e-9
"""Vertical motion of a segment below which it counts as level (m)."""


def _first_times(a: np.ndarray, b: np.ndarray, h: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
    """First time inside both windows, ``inf`` when never; segments ``a + b s``, ``s`` in [0, 1]."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    # Horizontal: |a + b s|^2 < h^2, a quadratic in s (halved middle coefficient).
    qa = np.maximum(bx * bx + by * by, _TINY_H2)
    half_qb = ax * bx + ay * by
    qc = ax * ax + ay * ay - h * h
    root = np.sqrt(np.maximum(half_qb * half_qb - qa * qc, 0.0))
    lo = (-half_qb - root) / qa
    hi = (-half_qb + root) / qa
    # Vertical: |az + bz s| < v, linear in s.
    bz = np.where(np.abs(bz) < _TINY_V, _TINY_V, bz)
    s1 = (-v - az) / bz
    s2 = (v - az) / bz
    lo = np.maximum(np.maximum(lo, np.minimum(s1, s2)), 0.0)
    hi = np.minimum(np.minimum(hi, np.maximum(s1, s2)), 1.0)
    return np.where(lo < hi, (np.arange(a.shape[-2]) + lo) * dt, np.inf).min(axis=-1)


def _segments(rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rel = np.asarray(rel, dtype=float)
    a = rel[..., :-1, :]
    return a, rel[..., 1:, :] - a


def conflict_times(rel: np.ndarray, dt: float, h: float | np.ndarray, v: float | np.ndarray) -> np.ndarray:
    """First time of lost separation along sampled relative paths (``inf`` when none).

    ``rel``: relative positions ``[..., K, 3]`` at times ``0, dt, ..., (K-1) dt``
    (the other minus me). ``h``, ``v``: the separation minima, broadcast over
    the leading axes. Shaped like the leading axes.
    """
    a, b = _segments(rel)
    return _first_times(a, b, np.asarray(h, dtype=float)[..., None], np.asarray(v, dtype=float)[..., None], dt)


def first_conflict(rel: np.ndarray, dt: float, h: float | np.ndarray, v: float | np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`conflict_times` and the least horizontal distance along each path."""
    a, b = _segments(rel)
    t_first = _first_times(a, b, np.asarray(h, dtype=float)[..., None], np.asarray(v, dtype=float)[..., None], dt)
    # Least horizontal distance on each segment: at the clamped foot of the quadratic.
    qa = np.maximum(b[..., 0] ** 2 + b[..., 1] ** 2, _TINY_H2)
    s = np.clip(-(a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]) / qa, 0.0, 1.0)
    foot = a[..., :2] + b[..., :2] * s[..., None]
    return t_first, np.hypot(foot[..., 0], foot[..., 1]).min(axis=-1)


def straight_conflict(rel: np.ndarray, vrel: np.ndarray, horizon_s: float, h, v
                      ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`first_conflict` for straight relative motion ``rel + vrel t`` over ``[0, horizon_s]``."""
    rel = np.asarray(rel, dtype=float)
    path = np.stack([rel, rel + np.asarray(vrel, dtype=float) * horizon_s], axis=-2)
    return first_conflict(path, horizon_s, h, v)
