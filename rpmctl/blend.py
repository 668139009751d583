"""Blended corners for polylines (``stop_at_corners: false``), the way machine tools do it
(LinuxCNC's G64 P: the path may leave the programmed one by at most a tolerance).

Geometry: each interior corner is replaced by a quintic Hermite blend from a point on the
incoming segment to a point on the outgoing one, tangent to both and with zero curvature
at both ends (G2 continuous: the normal acceleration rises from zero, so there is no
acceleration step at the tangent points as a circular arc would have).  The blend is
self-similar in the tangent distance ``d``: its deviation from the polyline and its
curvature scale as ``d`` and ``1/d``, computed once per corner numerically; ``d`` is the
largest that keeps the deviation within ``blend_tolerance_mm`` and leaves each segment
to its neighbouring blends (half of an inner segment at most).

Speed: through a blend the speed is held constant at a cap that keeps the normal
acceleration ``v^2 kappa`` within the acceleration limit and the jerk
``v^3 sqrt(kappa'^2 + kappa^4)`` within the jerk limit; along the straight pieces one
jerk-limited 1-D profile per piece (ruckig, state to state, never backwards:
``min_velocity = 0``) goes from one cap to the next.  ruckig's intermediate waypoints
(Ruckig Pro / its cloud service) are not used: every piece is an ordinary state-to-state
problem of the free library.  Where a straight piece is too short to change speed between
two caps, the higher cap is lowered until every piece is feasible.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import ruckig

from .errors import PlanningError
from .trajectory import Line, Profile1D, Segment

_U = np.linspace(0.0, 1.0, 801)


def _basis(u):
    """Quintic Hermite basis for p(0), p'(0), p'(1), p(1) (p'' = 0 at both ends): values,
    first and second derivatives, each (4, ...)."""
    u2, u3, u4, u5 = u * u, u**3, u**4, u**5
    h = np.array([1 - 10 * u3 + 15 * u4 - 6 * u5, u - 6 * u3 + 8 * u4 - 3 * u5, -4 * u3 + 7 * u4 - 3 * u5,
                  10 * u3 - 15 * u4 + 6 * u5])
    d1 = np.array([-30 * u2 + 60 * u3 - 30 * u4, 1 - 18 * u2 + 32 * u3 - 15 * u4, -12 * u2 + 28 * u3 - 15 * u4,
                   30 * u2 - 60 * u3 + 30 * u4])
    d2 = np.array([-60 * u + 180 * u2 - 120 * u3, -36 * u + 96 * u2 - 60 * u3, -24 * u + 84 * u2 - 60 * u3,
                   60 * u - 180 * u2 + 120 * u3])
    return h, d1, d2


_H, _D1, _D2 = _basis(_U)


def _unit(v):
    n = math.hypot(v[0], v[1])
    return (v[0] / n, v[1] / n)


class QuinticBlend(Segment):
    """A corner blend at ``corner`` between unit directions ``u_in`` and ``u_out``, tangent
    distance ``d`` (m), tangent magnitude ``lam * d``; parametrised by arc length."""

    def __init__(self, corner, u_in, u_out, d: float, lam: float):
        c = np.asarray(corner, float)
        self.u_in, self.u_out = np.asarray(u_in, float), np.asarray(u_out, float)
        self.d, self.lam = d, lam
        self.ctrl = np.array([c - d * self.u_in, lam * d * self.u_in, lam * d * self.u_out, c + d * self.u_out])
        P, V, A = (np.tensordot(B.T, self.ctrl, axes=1) for B in (_H, _D1, _D2))
        speed = np.hypot(V[:, 0], V[:, 1])
        s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(_U))])
        self._s, self._P = s, P
        self.length = float(s[-1])
        cross = V[:, 0] * A[:, 1] - V[:, 1] * A[:, 0]
        self.kappa = cross / speed**3  # signed curvature along _U
        dk_ds = np.gradient(self.kappa, s)
        self.max_kappa = float(np.max(np.abs(self.kappa)))
        self.max_jerk_factor = float(np.max(np.sqrt(dk_ds**2 + self.kappa**4)))  # jerk / v^3

    def _u_of(self, s: float) -> float:
        s = min(max(s, 0.0), self.length)
        return float(np.interp(s, self._s, _U))

    def at(self, s):
        u = self._u_of(s)
        h, d1, d2 = _basis(np.array(u))
        p, v, a = h @ self.ctrl, d1 @ self.ctrl, d2 @ self.ctrl
        sp = math.hypot(v[0], v[1])
        t = v / sp
        k = (a - t * float(t @ a)) / (sp * sp)
        return (float(p[0]), float(p[1])), (float(t[0]), float(t[1])), (float(k[0]), float(k[1]))

    def points(self) -> np.ndarray:
        return self._P


def _shape(theta_in, u_in, u_out):
    """Deviation per unit d, max curvature x d and jerk factor x d^2 of the best-shaped
    blend (the tangent magnitude that minimises the peak curvature) for one corner."""
    best = None
    for lam in np.linspace(0.6, 2.4, 19):
        b = QuinticBlend((0.0, 0.0), u_in, u_out, 1.0, float(lam))
        if best is None or b.max_kappa < best[1].max_kappa:
            best = (float(lam), b)
    lam, b = best
    dev = _deviation(b.points(), (0.0, 0.0), u_in, u_out, 1.0)
    return lam, dev


def _deviation(P: np.ndarray, corner, u_in, u_out, reach: float) -> float:
    """Largest distance from the points ``P`` to the two legs of the corner (each ``reach`` long)."""
    c = np.asarray(corner, float)
    out = np.inf * np.ones(len(P))
    for u, sign in ((np.asarray(u_in, float), -1.0), (np.asarray(u_out, float), 1.0)):
        rel = P - c
        along = np.clip(sign * rel @ u, 0.0, reach)
        foot = c + sign * along[:, None] * u
        out = np.minimum(out, np.hypot(*(P - foot).T))
    return float(out.max())


class CompositePath(Segment):
    """Segments end to end, addressed by the arc length of the whole."""

    def __init__(self, segments: Sequence[Segment]):
        self.segments = [s for s in segments if s.length > 1e-12]
        self.starts = list(np.concatenate([[0.0], np.cumsum([s.length for s in self.segments])])[:-1])
        self.length = float(sum(s.length for s in self.segments))

    def at(self, s):
        k = max(0, min(bisect.bisect_right(self.starts, s) - 1, len(self.segments) - 1))
        return self.segments[k].at(s - self.starts[k])


@dataclass(frozen=True)
class Piece:
    t0: float
    s0: float
    duration: float
    v: float = 0.0  # constant speed (blend), when traj is None
    traj: object = None  # ruckig.Trajectory


class PiecewiseProfile(Profile1D):
    """Constant-speed stretches through the blends, ruckig pieces between them."""

    def __init__(self, pieces: list[Piece], length: float):
        self.pieces = pieces
        self._t0 = [p.t0 for p in pieces]
        self.length = length
        self.duration = pieces[-1].t0 + pieces[-1].duration if pieces else 0.0

    def sample(self, t):
        if t <= 0 or not self.pieces:
            return 0.0, 0.0, 0.0
        if t >= self.duration:
            return self.length, 0.0, 0.0
        p = self.pieces[max(0, bisect.bisect_right(self._t0, t) - 1)]
        tau = t - p.t0
        if p.traj is None:
            return p.s0 + p.v * tau, p.v, 0.0
        pos, vel, acc = p.traj.at_time(min(tau, p.duration))
        return p.s0 + pos[0], vel[0], acc[0]


def _ruckig_piece(length: float, v0: float, v1: float, vmax: float, amax: float, jmax: float):
    otg = ruckig.Ruckig(1)
    inp = ruckig.InputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [float(v0)], [0.0]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [float(length)], [float(v1)], [0.0]
    inp.max_velocity, inp.min_velocity = [float(vmax)], [0.0]
    inp.max_acceleration, inp.max_jerk = [float(amax)], [float(jmax)]
    tr = ruckig.Trajectory(1)
    try:
        res = otg.calculate(inp, tr)
    except RuntimeError:
        return None
    if res not in (ruckig.Result.Working, ruckig.Result.Finished):
        return None
    lo, hi = tr.position_extrema[0].min, tr.position_extrema[0].max
    if lo < -1e-9 or hi > length + 1e-9:
        return None
    return tr


@dataclass
class BlendedPlan:
    path: CompositePath
    profile: PiecewiseProfile
    blends: list[QuinticBlend]
    caps: list[float]  # speed through each blend, m/s
    max_deviation_m: float


def blend_polyline(points: Sequence, *, tolerance_m: float, vmax: float, amax: float, jmax: float,
                   source: str = "trajectory", labels: Optional[Sequence[int]] = None) -> BlendedPlan:
    """The blended path through ``points`` (m) and its jerk-limited profile.  ``labels``: each
    point's index in the trajectory's ``path.points_m`` (errors name that one)."""
    raw = [tuple(map(float, p)) for p in points]
    labels = list(range(len(raw))) if labels is None else list(labels)
    keep = [k for k in range(len(raw)) if k == 0 or math.dist(raw[k], raw[k - 1]) > 1e-9]
    pts = [raw[k] for k in keep]
    labels = [labels[k] for k in keep]
    if len(pts) < 2:
        raise PlanningError(f"{source}: a polyline needs two distinct points", "path.points_m")
    if tolerance_m <= 0:
        raise PlanningError(f"{source}: motion.blend_tolerance_mm must be > 0", "motion.blend_tolerance_mm")
    n = len(pts)
    lengths = [math.dist(pts[k], pts[k + 1]) for k in range(n - 1)]
    dirs = [_unit((pts[k + 1][0] - pts[k][0], pts[k + 1][1] - pts[k][1])) for k in range(n - 1)]
    # each corner's blend, as large as the tolerance and the neighbouring segments allow
    blend_at: dict[int, QuinticBlend] = {}
    for k in range(1, n - 1):
        u_in, u_out = dirs[k - 1], dirs[k]
        cos_t = max(-1.0, min(1.0, u_in[0] * u_out[0] + u_in[1] * u_out[1]))
        if cos_t > 1 - 1e-12:
            continue  # collinear: no corner
        if cos_t < -1 + 1e-6:
            raise PlanningError(f"{source}: the path reverses at point {labels[k]} ({pts[k][0]:.4f}, "
                                f"{pts[k][1]:.4f}) m: a blend cannot turn back; stop there (stop_at_corners: true) or "
                                "split the path", f"path.points_m[{labels[k]}]")
        lam, dev1 = _shape(math.acos(cos_t), u_in, u_out)
        share_in = lengths[k - 1] * (0.5 if k - 1 > 0 else 0.9)
        share_out = lengths[k] * (0.5 if k < n - 2 else 0.9)
        d = min(tolerance_m / dev1, share_in, share_out)
        blend_at[k] = QuinticBlend(pts[k], u_in, u_out, d, lam)
    # the path: lines between the blends' tangent points
    segs: list[Segment] = []
    blends: list[QuinticBlend] = []
    start = pts[0]
    for k in range(1, n):
        b = blend_at.get(k) if k < n - 1 else None
        end = tuple(b.ctrl[0]) if b is not None else pts[k]
        if math.dist(start, end) > 1e-12:
            segs.append(Line(start, end))
        if b is not None:
            segs.append(b)
            blends.append(b)
            start = tuple(b.ctrl[3])
        else:
            start = pts[k]
    path = CompositePath(segs)
    # speed caps through the blends
    caps = []
    for b in blends:
        v = vmax
        if b.max_kappa > 0:
            v = min(v, math.sqrt(amax / b.max_kappa))
        if b.max_jerk_factor > 0:
            v = min(v, (jmax / b.max_jerk_factor) ** (1.0 / 3.0))
        caps.append(0.999 * v)
    profile = _profile(path, caps, vmax, amax, jmax, source)
    dev = 0.0
    for b in blends:
        corner = b.ctrl[0] + b.d * b.u_in
        dev = max(dev, _deviation(b.points(), corner, b.u_in, b.u_out, 10 * b.d))
    return BlendedPlan(path, profile, blends, caps, dev)


def _profile(path: CompositePath, caps: list[float], vmax, amax, jmax, source) -> PiecewiseProfile:
    """Rest, cap_1 through blend 1, ..., rest: ruckig between, constant in the blends; lower
    a cap until the straight piece before or after it can reach it."""
    segs = path.segments
    for _ in range(60):
        pieces, t, s, v_now, ok = [], 0.0, 0.0, 0.0, True
        bi = 0
        k = 0
        while k < len(segs):
            seg = segs[k]
            if isinstance(seg, QuinticBlend):
                if k > 0 and isinstance(segs[k - 1], QuinticBlend) and abs(caps[bi] - caps[bi - 1]) > 1e-12:
                    caps[bi] = caps[bi - 1] = min(caps[bi], caps[bi - 1])  # back to back: one speed for both
                    ok = False
                    break
                v = caps[bi]
                dur = seg.length / v
                pieces.append(Piece(t, s, dur, v=v))
                t, s, v_now = t + dur, s + seg.length, v
                bi += 1
                k += 1
                continue
            target = caps[bi] if bi < len(caps) else 0.0  # the blend that follows, or rest at the end
            tr = _ruckig_piece(seg.length, v_now, target, vmax, amax, jmax)
            if tr is None:
                # this piece cannot go from v_now to the target: lower whichever is higher
                if bi < len(caps) and target >= v_now and target > 0:
                    caps[bi] *= 0.85
                elif bi > 0:
                    caps[bi - 1] *= 0.85
                else:
                    raise PlanningError(f"{source}: no jerk-limited profile for a {seg.length * 1e3:.3f} mm piece", "motion")
                ok = False
                break
            pieces.append(Piece(t, s, float(tr.duration), traj=tr))
            t, s, v_now = t + float(tr.duration), s + seg.length, target
            k += 1
        if ok:
            return PiecewiseProfile(pieces, path.length)
    raise PlanningError(f"{source}: the blended path's speed caps did not converge", "motion")
