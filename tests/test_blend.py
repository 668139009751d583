"""Blended corners: within the tolerance, within the limits at every sample, faster than
stopping at every corner (issue 16)."""

import math

import numpy as np
import pytest

from rpmctl.blend import blend_polyline
from rpmctl.errors import PlanningError
from rpmctl.trajectory import RuckigProfile

SQUARE = [(0.22, 0.19), (0.34, 0.19), (0.34, 0.31), (0.22, 0.31), (0.22, 0.19)]
ZIGZAG = [(0.15, 0.20), (0.20, 0.30), (0.25, 0.20), (0.30, 0.31), (0.32, 0.22), (0.40, 0.25)]


def _sample(bp, dt=1e-4):
    ts = np.arange(0.0, bp.profile.duration + dt, dt)
    P, V, A, S = [], [], [], []
    for t in ts:
        s, sd, sdd = bp.profile.sample(t)
        p, tg, k = bp.path.at(s)
        S.append(s)
        P.append(p)
        V.append((tg[0] * sd, tg[1] * sd))
        A.append((tg[0] * sdd + k[0] * sd * sd, tg[1] * sdd + k[1] * sd * sd))
    return ts, np.array(S), np.array(P), np.array(V), np.array(A)


def _dist_to_polyline(P, pts):
    best = np.full(len(P), np.inf)
    for a, b in zip(pts[:-1], pts[1:]):
        a, b = np.asarray(a), np.asarray(b)
        ab = b - a
        t = np.clip((P - a) @ ab / (ab @ ab), 0.0, 1.0)
        best = np.minimum(best, np.hypot(*(P - (a + t[:, None] * ab)).T))
    return best


@pytest.mark.parametrize("pts", [SQUARE, ZIGZAG], ids=["square", "zigzag"])
@pytest.mark.parametrize("tol_mm", [0.2, 1.0, 3.0])
def test_within_tolerance_and_limits_everywhere(pts, tol_mm):
    vmax, amax, jmax = 0.2, 5.0, 2000.0
    bp = blend_polyline(pts, tolerance_m=tol_mm * 1e-3, vmax=vmax, amax=amax, jmax=jmax)
    dt = 1e-4
    ts, S, P, V, A = _sample(bp, dt)
    assert np.all(np.diff(S) >= -1e-12), "never backwards along the path"
    assert _dist_to_polyline(P, pts).max() <= tol_mm * 1e-3 * (1 + 1e-3)
    assert np.hypot(*V.T).max() <= vmax * (1 + 1e-6)
    assert np.hypot(*A.T).max() <= amax * (1 + 1e-3)
    jerk = np.hypot(*(np.diff(A, axis=0) / dt).T)
    assert jerk.max() <= jmax * 1.02, jerk.max()
    assert np.allclose(P[0], pts[0]) and np.allclose(P[-1], pts[-1], atol=1e-9)
    assert np.hypot(*V[-1]) < 1e-9, "ends at rest"


def test_faster_than_stopping_at_every_corner():
    vmax, amax, jmax = 0.2, 5.0, 2000.0
    bp = blend_polyline(SQUARE, tolerance_m=1e-3, vmax=vmax, amax=amax, jmax=jmax)
    stop = sum(RuckigProfile(math.dist(a, b), vmax, amax, jmax).duration for a, b in zip(SQUARE[:-1], SQUARE[1:]))
    assert bp.profile.duration < stop
    assert all(0 < c < vmax for c in bp.caps)


def test_a_larger_tolerance_allows_a_faster_corner():
    a = blend_polyline(SQUARE, tolerance_m=0.5e-3, vmax=0.2, amax=5.0, jmax=2000.0)
    b = blend_polyline(SQUARE, tolerance_m=3e-3, vmax=0.2, amax=5.0, jmax=2000.0)
    assert min(b.caps) > min(a.caps) and b.profile.duration < a.profile.duration


def test_a_path_that_turns_back_is_refused_with_its_point():
    with pytest.raises(PlanningError, match="reverses at point 1"):
        blend_polyline([(0.2, 0.2), (0.3, 0.2), (0.25, 0.2)], tolerance_m=1e-3, vmax=0.2, amax=5, jmax=2000)


def _path_time(plan):
    return sum(p.duration for p in plan.phases if p.is_path)


def test_the_shipped_blended_square_plans_within_tolerance_and_beats_stopping():
    from rpmctl import config as C
    from rpmctl.trajectory import plan_trajectory

    prof = C.load_profile("profiles/robot.yaml")
    g = prof.geometry.to_geometry()
    blended = C.load_trajectory("square-blended")
    stopping = C.load_trajectory("square")
    pts = [tuple(p) for p in blended.path.points_m]
    pb = plan_trajectory(blended, pts[0], g, prof.limits)
    ps = plan_trajectory(stopping, pts[0], g, prof.limits)
    assert _path_time(pb) < _path_time(ps)
    t, P, V, A = pb.sample_array(1e-3)
    assert _dist_to_polyline(P, pts).max() <= blended.motion.blend_tolerance_mm * 1e-3 * (1 + 1e-3)
    assert np.hypot(*V.T).max() <= blended.motion.max_velocity_m_s * (1 + 1e-6)
    assert np.hypot(*A.T).max() <= blended.motion.max_acceleration_m_s2 * (1 + 1e-3)


def test_rpmctl_track_follows_the_blended_square_on_the_simulator(tmp_path, capsys):
    import json

    from rpmctl.cli import main

    rc = main(["track", "square-blended", "--standalone", "--json", "--output", str(tmp_path / "sq.mcap")])
    r = json.loads(capsys.readouterr().out)
    assert rc == 0 and r["outcome"] == "completed", r
    assert r["path_cycles"] > 2000 and 0 < max(r["max_error_mm"]) < 2.0
