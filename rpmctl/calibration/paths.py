"""Calibration paths.  The recommended one is computed, not guessed: a grid over the part
of the workspace that is reachable with a singularity margin, sized to ~``count`` points
and visited in serpentine order."""

from __future__ import annotations


import numpy as np

from .. import kinematics as K


def conditioned_workspace(g: K.Geometry, x_range_m, y_range_m, min_margin: float, resolution_m: float = 0.004):
    """A boolean map of where every chain reaches and the margin is at least ``min_margin``."""
    xs = np.arange(x_range_m[0], x_range_m[1] + 1e-12, resolution_m)
    ys = np.arange(y_range_m[0], y_range_m[1] + 1e-12, resolution_m)
    P = np.stack(np.meshgrid(xs, ys), -1)
    q = K.inverse(g, P, check=False)
    ok = np.all(np.isfinite(q), axis=-1)
    margin = np.zeros(ok.shape)
    if ok.any():
        margin[ok] = K.conditioning(g, P[ok], q[ok]).margin
    return xs, ys, ok & (margin >= min_margin), margin


def _inside(g, pts, min_margin):
    q = K.inverse(g, pts, check=False)
    ok = np.all(np.isfinite(q), axis=-1)
    m = np.zeros(len(pts))
    if ok.any():
        m[ok] = K.conditioning(g, pts[ok], q[ok]).margin
    return ok & (m >= min_margin)


def grid_points(g: K.Geometry, x_range_m, y_range_m, count: int = 100, min_margin: float = 0.3) -> np.ndarray:
    """About ``count`` lattice points inside the conditioned workspace, serpentine order.

    The lattice spacing is found by bisection; rows alternate direction so that each move
    is short.  Points whose straight move from the previous one would leave the
    conditioned region are dropped.
    """
    x0, x1 = x_range_m
    y0, y1 = y_range_m

    def lattice(h):
        xs = np.arange(x0 + 0.5 * ((x1 - x0) % h), x1 + 1e-12, h)
        ys = np.arange(y0 + 0.5 * ((y1 - y0) % h), y1 + 1e-12, h)
        rows = []
        for j, y in enumerate(ys):
            pts = np.stack((xs, np.full_like(xs, y)), -1)
            pts = pts[_inside(g, pts, min_margin)]
            if len(pts):
                rows.append(pts if j % 2 == 0 else pts[::-1])
        return np.concatenate(rows) if rows else np.zeros((0, 2))

    lo, hi = 0.005, 0.2  # spacing: lattice(lo) has >= count points, lattice(hi) fewer
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if len(lattice(mid)) >= count:
            lo = mid
        else:
            hi = mid
    pts = lattice(lo)
    # keep the moves inside the conditioned region
    keep = [pts[0]]
    for p in pts[1:]:
        seg = np.linspace(keep[-1], p, 12)
        if _inside(g, seg, min_margin * 0.8).all():
            keep.append(p)
    return np.array(keep)
