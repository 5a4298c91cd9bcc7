"""When does a relative path first lose separation? Exact for piecewise-linear paths, vectorised.

A loss of separation is horizontal distance under ``h`` *and* vertical under
``v`` at the same moment. Between two samples the relative motion of two
piecewise-linear paths is linear, so each segment's time inside the
horizontal disc (a quadratic) and inside the vertical band (linear) are exact
intervals; the first instant where both hold is the first conflict. The same
function serves the straight-line lookahead (one segment) and the sampled
intent paths of the resolution sweep (many).
"""

from __future__ import annotations

import numpy as np


def _horizontal_window(a: np.ndarray, b: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where ``|a + b s| < h`` for the horizontal components, as (lo, hi) in segment units."""
    qa = b[..., 0] ** 2 + b[..., 1] ** 2
    qb = 2.0 * (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1])
    qc = a[..., 0] ** 2 + a[..., 1] ** 2 - h ** 2
    disc = qb ** 2 - 4.0 * qa * qc
    moving = qa > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.sqrt(np.maximum(disc, 0.0))
        lo = np.where(moving, (-qb - root) / (2.0 * qa), np.where(qc < 0, -np.inf, np.inf))
        hi = np.where(moving, (-qb + root) / (2.0 * qa), np.where(qc < 0, np.inf, -np.inf))
    never = moving & (disc <= 0)
    return np.where(never, np.inf, lo), np.where(never, -np.inf, hi)


def _vertical_window(az: np.ndarray, bz: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where ``|az + bz s| < v``, as (lo, hi) in segment units."""
    moving = np.abs(bz) > 1e-9
    inside = np.abs(az) < v
    with np.errstate(divide="ignore", invalid="ignore"):
        s1 = (-v - az) / bz
        s2 = (v - az) / bz
    lo = np.where(moving, np.minimum(s1, s2), np.where(inside, -np.inf, np.inf))
    hi = np.where(moving, np.maximum(s1, s2), np.where(inside, np.inf, -np.inf))
    return lo, hi


def first_conflict(rel: np.ndarray, dt: float, h: float | np.ndarray, v: float | np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """First time of lost separation and the least horizontal distance along sampled relative paths.

    ``rel``: relative positions ``[..., K, 3]`` at times ``0, dt, ..., (K-1) dt``
    (the other minus me). ``h``, ``v``: the separation minima, broadcast over
    the leading axes. Returns (time of first conflict, ``inf`` when none;
    least horizontal distance), both shaped like the leading axes.
    """
    rel = np.asarray(rel, dtype=float)
    h = np.asarray(h, dtype=float)[..., None]
    v = np.asarray(v, dtype=float)[..., None]
    a = rel[..., :-1, :]
    b = rel[..., 1:, :] - a
    h_lo, h_hi = _horizontal_window(a, b, h)
    v_lo, v_hi = _vertical_window(a[..., 2], b[..., 2], v)
    lo = np.maximum(np.maximum(h_lo, v_lo), 0.0)
    hi = np.minimum(np.minimum(h_hi, v_hi), 1.0)
    hit = lo < hi
    k = np.arange(a.shape[-2])
    t_hit = np.where(hit, (k + np.where(hit, lo, 0.0)) * dt, np.inf)
    # Least horizontal distance on each segment: at the clamped foot of the quadratic.
    qa = b[..., 0] ** 2 + b[..., 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.clip(np.where(qa > 1e-12, -(a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]) / qa, 0.0), 0.0, 1.0)
    foot = a[..., :2] + b[..., :2] * s[..., None]
    min_h = np.hypot(foot[..., 0], foot[..., 1]).min(axis=-1)
    return t_hit.min(axis=-1), min_h


def straight_conflict(rel: np.ndarray, vrel: np.ndarray, horizon_s: float, h, v
                      ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`first_conflict` for straight relative motion ``rel + vrel t`` over ``[0, horizon_s]``."""
    rel = np.asarray(rel, dtype=float)
    path = np.stack([rel, rel + np.asarray(vrel, dtype=float) * horizon_s], axis=-2)
    return first_conflict(path, horizon_s, h, v)
