"""Kinematics of the 3-chain (3RRR-type, 2-DOF) redundantly actuated planar manipulator.

Everything here is pure and in SI units (m, rad).  Chain i has its actuated revolute
joint at the base point A_i, an active link of length la_i, a passive joint B_i and a
passive link of length lb_i ending at the common end-effector point O.

Conventions (PAPER.md):

* ``q``   encoder readings of the actuated joints, shape ``(..., 3)``.
* ``th``  actual joint angles, ``th = q + bias``.
* ``O``   end-effector position, shape ``(..., 2)``.
* ``S``   velocity Jacobian, ``thdot = S @ Odot``, shape ``(..., 3, 2)``.

The array functions broadcast over leading axes (calibration evaluates a whole DE
population against all samples in one call); :class:`CycleKinematics` is the scalar
path for the control cycle, written with :mod:`math` and closed-form 2x2 algebra (no
SVD, no numpy call per cycle: see ``benchmarks``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

TWO_PI = 2.0 * math.pi


class KinematicsError(ValueError):
    """A pose the kinematics cannot handle (unreachable, singular)."""


class UnreachableError(KinematicsError):
    """Inverse kinematics of a point outside a chain's annulus."""

    def __init__(self, chain: int, point_m, reach: tuple[float, float], distance: float):
        self.chain = chain
        self.point_m = tuple(float(v) for v in np.asarray(point_m).reshape(-1)[:2])
        self.reach = reach
        self.distance = distance
        super().__init__(
            f"chain {chain} cannot reach O = ({self.point_m[0] * 1e3:.3f}, {self.point_m[1] * 1e3:.3f}) mm: "
            f"|O - A{chain}| = {distance * 1e3:.3f} mm, allowed [{reach[0] * 1e3:.3f}, {reach[1] * 1e3:.3f}] mm"
        )


@dataclass(frozen=True, eq=False)
class Geometry:
    """Kinematic parameters in SI units.

    ``base`` (3, 2) m, ``active`` (3,) m, ``passive`` (3,) m, ``bias`` (3,) rad and
    ``mode`` (3,) of +1/-1 (the assembly branch of each chain).
    """

    base: np.ndarray
    active: np.ndarray
    passive: np.ndarray
    bias: np.ndarray
    mode: np.ndarray

    def __post_init__(self) -> None:
        for name, shape in (("base", (3, 2)), ("active", (3,)), ("passive", (3,)), ("bias", (3,)), ("mode", (3,))):
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != shape:
                raise ValueError(f"Geometry.{name} must have shape {shape}, got {arr.shape}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if not np.all(np.isin(self.mode, (-1.0, 1.0))):
            raise ValueError(f"Geometry.mode must be +1 or -1 per chain, got {self.mode.tolist()}")

    @classmethod
    def from_mm(cls, base_mm, active_link_mm, passive_link_mm, encoder_bias_rad=(0, 0, 0), working_mode=(1, 1, 1)):
        return cls(
            base=np.asarray(base_mm, float) * 1e-3,
            active=np.asarray(active_link_mm, float) * 1e-3,
            passive=np.asarray(passive_link_mm, float) * 1e-3,
            bias=np.asarray(encoder_bias_rad, float),
            mode=np.asarray(working_mode, float),
        )

    def to_mm_dict(self) -> dict:
        """The profile's ``geometry:`` block (mm, rad)."""
        return {
            "base_mm": [[round(float(v) * 1e3, 6) for v in row] for row in self.base],
            "active_link_mm": [round(float(v) * 1e3, 6) for v in self.active],
            "passive_link_mm": [round(float(v) * 1e3, 6) for v in self.passive],
            "encoder_bias_rad": [float(f"{v:.9g}") for v in self.bias],
            "working_mode": [int(v) for v in self.mode],
        }

    def replace(self, **kw) -> "Geometry":
        d = dict(base=self.base, active=self.active, passive=self.passive, bias=self.bias, mode=self.mode)
        d.update(kw)
        return Geometry(**d)


NOMINAL = Geometry.from_mm([[0, 250], [433, 0], [433, 500]], [244] * 3, [244] * 3)
TABLE_I = Geometry.from_mm(
    [[0, 250], [433, 2.1571], [436.5436, 500.4123]],
    [243.4827, 243.5634, 242.3579],
    [243.8194, 243.9168, 246.7952],
    [2.2215e-3, 1.2223e-3, 2.7343e-3],
)


def wrap_angle(a):
    """Wrap to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, float), TWO_PI)


# --------------------------------------------------------------------------- arrays
def active_points(g: Geometry, q) -> np.ndarray:
    """Passive joint positions B_i (..., 3, 2) from encoder readings q (..., 3)."""
    th = np.asarray(q, float) + g.bias
    return g.base + g.active[:, None] * np.stack((np.cos(th), np.sin(th)), axis=-1)


def forward_from_points(B: np.ndarray, lb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper's 2x2 linear system: O (..., 2) and its determinant (...,).

    ``B`` (..., 3, 2) passive joint positions, ``lb`` (..., 3) passive lengths.
    """
    x, y = B[..., 0], B[..., 1]
    d = x * x + y * y - lb * lb
    a11 = 2.0 * (x[..., 1] - x[..., 0])
    a12 = 2.0 * (y[..., 1] - y[..., 0])
    a21 = 2.0 * (x[..., 2] - x[..., 0])
    a22 = 2.0 * (y[..., 2] - y[..., 0])
    r1 = d[..., 1] - d[..., 0]
    r2 = d[..., 2] - d[..., 0]
    det = a11 * a22 - a12 * a21
    xo = (r1 * a22 - a12 * r2) / det
    yo = (a11 * r2 - a21 * r1) / det
    return np.stack((xo, yo), axis=-1), det


def forward(g: Geometry, q) -> np.ndarray:
    """Forward kinematics from all three encoders: O (..., 2) from q (..., 3)."""
    O, _ = forward_from_points(active_points(g, q), g.passive)
    return O


def inverse(g: Geometry, O, *, check: bool = True) -> np.ndarray:
    """Inverse kinematics: encoder readings q (..., 3) wrapped to (-pi, pi].

    Raises :class:`UnreachableError` naming the first chain (1-based) that cannot reach
    a point; with ``check=False`` unreachable entries come back as NaN.
    """
    O = np.asarray(O, float)
    rel = O[..., None, :] - g.base  # (..., 3, 2)
    L = np.hypot(rel[..., 0], rel[..., 1])
    alpha = np.arctan2(rel[..., 1], rel[..., 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        c = (g.active**2 + L**2 - g.passive**2) / (2.0 * g.active * L)
    bad = ~(np.abs(c) <= 1.0)
    if check and np.any(bad):
        idx = np.argwhere(bad)[0]
        chain = int(idx[-1])
        point = O[tuple(idx[:-1])] if O.ndim > 1 else O
        reach = (abs(g.active[chain] - g.passive[chain]), g.active[chain] + g.passive[chain])
        raise UnreachableError(chain + 1, point, reach, float(L[tuple(idx)]))
    th = alpha + g.mode * np.arccos(np.clip(c, -1.0, 1.0))
    th = np.where(bad, np.nan, th)
    return wrap_angle(th - g.bias)


def passive_angles(g: Geometry, O, q) -> np.ndarray:
    """Passive joint angles q_b (..., 3) from O (..., 2) and encoder readings q (..., 3)."""
    d = np.asarray(O, float)[..., None, :] - active_points(g, q)
    return np.arctan2(d[..., 1], d[..., 0])


def jacobian(g: Geometry, O, q=None) -> np.ndarray:
    """Velocity Jacobian S (..., 3, 2), thdot = S Odot.

    Row i is ``[cos qb_i, sin qb_i] / (la_i sin(qb_i - th_i))``.  ``q`` defaults to the
    inverse kinematics of ``O``; pass the measured readings in the control cycle.
    """
    O = np.asarray(O, float)
    if q is None:
        q = inverse(g, O)
    th = np.asarray(q, float) + g.bias
    qb = passive_angles(g, O, q)
    den = g.active * np.sin(qb - th)
    return np.stack((np.cos(qb) / den, np.sin(qb) / den), axis=-1)


def ee_velocity(S, thdot) -> np.ndarray:
    """Least-squares end-effector velocity S^+ thdot (..., 2)."""
    S = np.asarray(S, float)
    StS = np.swapaxes(S, -1, -2) @ S
    rhs = np.einsum("...ji,...j->...i", S, np.asarray(thdot, float))
    return np.linalg.solve(StS, rhs[..., None])[..., 0]


def torque_map(S) -> np.ndarray:
    """Minimum-norm torque distribution (S^T)^+ = S (S^T S)^-1, shape (..., 3, 2)."""
    S = np.asarray(S, float)
    return S @ np.linalg.inv(np.swapaxes(S, -1, -2) @ S)


def closure_residuals(g: Geometry, q) -> np.ndarray:
    """How far the three chains disagree on the end-effector point: r (..., 3) in m.

    The robot has one redundant encoder, so three readings over-determine the 2-DOF
    point by one equation.  ``r[..., i]`` is the distance by which chain i's passive link
    misses (along its length) the point where the other two chains' passive circles meet
    (the intersection nearest the forward kinematics of all three).  With a single chain
    off by e, its own entry is e and the others are e times ratios of link angles, so no
    single reading can say which chain is wrong; ``min(r)`` is the smallest single-chain
    error that explains the readings (a lower bound on the error of the wrong chain).
    NaN where two circles do not meet.
    """
    B = active_points(g, q)
    O, _ = forward_from_points(B, g.passive)
    out = np.empty(B.shape[:-2] + (3,))
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        P, Q = B[..., j, :], B[..., k, :]
        lj, lk = g.passive[j], g.passive[k]
        dv = Q - P
        d = np.hypot(dv[..., 0], dv[..., 1])
        a = (lj * lj - lk * lk + d * d) / (2.0 * d)
        with np.errstate(invalid="ignore"):
            h = np.sqrt(lj * lj - a * a)
        ex, ey = dv[..., 0] / d, dv[..., 1] / d
        mx, my = P[..., 0] + a * ex, P[..., 1] + a * ey
        # the two intersections M +- h (-ey, ex): take the one nearer O
        side = np.where((O[..., 0] - mx) * -ey + (O[..., 1] - my) * ex >= 0.0, 1.0, -1.0)
        px, py = mx - side * h * ey, my + side * h * ex
        out[..., i] = np.abs(np.hypot(px - B[..., i, 0], py - B[..., i, 1]) - g.passive[i])
    return out


class Conditioning(NamedTuple):
    """How far a pose is from the singularities.

    ``chain_sine`` (..., 3): |sin(qb_i - th_i)|, 0 when chain i is stretched or folded
    (its row of S is infinite: the boundary of its workspace).
    ``fk_inverse_condition`` (...,): 1/cond of the 2x2 forward-kinematics matrix, 0 when
    B1, B2, B3 are collinear (the 2x2 system of the paper is singular).
    ``jacobian_condition`` (...,): cond(S) = sigma_max / sigma_min.
    ``margin`` (...,): min(chain_sine, fk_inverse_condition): 1 is far from every
    singularity, 0 is on one.
    """

    chain_sine: np.ndarray
    fk_inverse_condition: np.ndarray
    jacobian_condition: np.ndarray
    margin: np.ndarray


def _inv_cond_2x2(A: np.ndarray) -> np.ndarray:
    """sigma_min / sigma_max of (..., 2, 2) matrices, closed form."""
    fro2 = np.sum(A * A, axis=(-1, -2))
    det = np.abs(A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0])
    disc = np.sqrt(np.maximum(fro2 * fro2 - 4.0 * det * det, 0.0))
    smax2 = 0.5 * (fro2 + disc)
    smin2 = np.maximum(0.5 * (fro2 - disc), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(np.where(smax2 > 0, smin2 / smax2, 0.0))


def conditioning(g: Geometry, O, q=None) -> Conditioning:
    O = np.asarray(O, float)
    if q is None:
        q = inverse(g, O)
    th = np.asarray(q, float) + g.bias
    qb = passive_angles(g, O, q)
    chain_sine = np.abs(np.sin(qb - th))
    B = active_points(g, q)
    A = np.stack((B[..., 1, :] - B[..., 0, :], B[..., 2, :] - B[..., 0, :]), axis=-2)
    fk_ic = _inv_cond_2x2(A)
    S = jacobian(g, O, q)
    StS = np.swapaxes(S, -1, -2) @ S  # eigenvalues are sigma^2
    with np.errstate(divide="ignore"):
        jc = 1.0 / _inv_cond_2x2(StS) ** 0.5
    return Conditioning(chain_sine, fk_ic, jc, np.minimum(chain_sine.min(axis=-1), fk_ic))


def aj_rmse(g: Geometry, q) -> float:
    """Actuated-joint RMS error (PAPER.md eq. 18) of geometry ``g`` on readings ``q`` (M, 3).

    O from forward kinematics of the readings, then q_hat by inverse kinematics, both with
    ``g``; RMS over all samples of the sum over the three joints.
    """
    q = np.asarray(q, float)
    qhat = inverse(g, forward(g, q))
    err = wrap_angle(qhat - q)
    return float(np.sqrt(np.sum(err**2) / q.shape[0]))


def circle_points(center_m, radius_m: float, n: int, turns: float = 1.0) -> np.ndarray:
    t = np.linspace(0.0, TWO_PI * turns, n, endpoint=False)
    c = np.asarray(center_m, float)
    return c + radius_m * np.stack((np.cos(t), np.sin(t)), axis=-1)


# --------------------------------------------------------------------------- scalar
class CycleKinematics:
    """Scalar FK, Jacobian, S^+ and (S^T)^+ for the control cycle, in plain floats.

    One object per geometry, built before the loop; every method allocates only a few
    tuples.  Consistent with the array functions to rounding (tests).
    """

    __slots__ = ("ax", "ay", "la", "lb2", "bias", "_last")

    def __init__(self, g: Geometry) -> None:
        self.ax = tuple(float(v) for v in g.base[:, 0])
        self.ay = tuple(float(v) for v in g.base[:, 1])
        self.la = tuple(float(v) for v in g.active)
        self.lb2 = tuple(float(v) ** 2 for v in g.passive)
        self.bias = tuple(float(v) for v in g.bias)
        # the reading of the last forward_jacobian() and its elbow points (one tuple, swapped
        # whole), which closure() of the same reading reuses: the same floats, no trigonometry
        self._last = (math.nan,) * 9

    def forward_jacobian(self, q0: float, q1: float, q2: float):
        """O and S from encoder readings: returns (x, y, S) with S a 6-tuple row-major.

        Also returns ``margin``: min over chains of |sin(qb - th)| (serial singularity).
        """
        ax, ay, la, lb2, bias = self.ax, self.ay, self.la, self.lb2, self.bias
        cos, sin = math.cos, math.sin
        t0 = q0 + bias[0]
        t1 = q1 + bias[1]
        t2 = q2 + bias[2]
        c0, s0, c1, s1, c2, s2 = cos(t0), sin(t0), cos(t1), sin(t1), cos(t2), sin(t2)
        bx0 = ax[0] + la[0] * c0
        by0 = ay[0] + la[0] * s0
        bx1 = ax[1] + la[1] * c1
        by1 = ay[1] + la[1] * s1
        bx2 = ax[2] + la[2] * c2
        by2 = ay[2] + la[2] * s2
        d0 = bx0 * bx0 + by0 * by0 - lb2[0]
        d1 = bx1 * bx1 + by1 * by1 - lb2[1]
        d2 = bx2 * bx2 + by2 * by2 - lb2[2]
        a11 = 2.0 * (bx1 - bx0)
        a12 = 2.0 * (by1 - by0)
        a21 = 2.0 * (bx2 - bx0)
        a22 = 2.0 * (by2 - by0)
        r1 = d1 - d0
        r2 = d2 - d0
        det = a11 * a22 - a12 * a21
        x = (r1 * a22 - a12 * r2) / det
        y = (a11 * r2 - a21 * r1) / det
        # rows of S: u(qb_i) / (la_i sin(qb_i - th_i)), with u(qb_i) = (O - B_i)/|O - B_i|
        ux0, uy0 = x - bx0, y - by0
        ux1, uy1 = x - bx1, y - by1
        ux2, uy2 = x - bx2, y - by2
        n0 = math.hypot(ux0, uy0)
        n1 = math.hypot(ux1, uy1)
        n2 = math.hypot(ux2, uy2)
        # sin(qb - th) = cos(th) sin(qb) - sin(th) cos(qb)
        sn0 = (c0 * uy0 - s0 * ux0) / n0
        sn1 = (c1 * uy1 - s1 * ux1) / n1
        sn2 = (c2 * uy2 - s2 * ux2) / n2
        k0 = 1.0 / (la[0] * sn0 * n0)
        k1 = 1.0 / (la[1] * sn1 * n1)
        k2 = 1.0 / (la[2] * sn2 * n2)
        S = (ux0 * k0, uy0 * k0, ux1 * k1, uy1 * k1, ux2 * k2, uy2 * k2)
        margin = min(abs(sn0), abs(sn1), abs(sn2))
        self._last = (q0, q1, q2, bx0, by0, bx1, by1, bx2, by2)
        return x, y, S, margin

    def closure(self, q0: float, q1: float, q2: float, x: float, y: float):
        """:func:`closure_residuals` for one reading, in plain floats: (r1, r2, r3) in m.

        ``(x, y)`` is the forward kinematics of the same reading (it picks the branch).
        A pair of circles that does not meet gives ``inf`` for the chain left out.
        """
        lb2 = self.lb2
        lq0, lq1, lq2, bx0, by0, bx1, by1, bx2, by2 = self._last
        if not (lq0 == q0 and lq1 == q1 and lq2 == q2):  # not the reading forward_jacobian() just took
            ax, ay, la, bias = self.ax, self.ay, self.la, self.bias
            cos, sin = math.cos, math.sin
            t0, t1, t2 = q0 + bias[0], q1 + bias[1], q2 + bias[2]
            bx0, by0 = ax[0] + la[0] * cos(t0), ay[0] + la[0] * sin(t0)
            bx1, by1 = ax[1] + la[1] * cos(t1), ay[1] + la[1] * sin(t1)
            bx2, by2 = ax[2] + la[2] * cos(t2), ay[2] + la[2] * sin(t2)
        return (_miss(bx1, by1, lb2[1], bx2, by2, lb2[2], bx0, by0, lb2[0], x, y),
                _miss(bx2, by2, lb2[2], bx0, by0, lb2[0], bx1, by1, lb2[1], x, y),
                _miss(bx0, by0, lb2[0], bx1, by1, lb2[1], bx2, by2, lb2[2], x, y))

    @staticmethod
    def velocity(S, w0: float, w1: float, w2: float):
        """S^+ thdot via the 2x2 normal equations."""
        s00, s01, s10, s11, s20, s21 = S
        m00 = s00 * s00 + s10 * s10 + s20 * s20
        m01 = s00 * s01 + s10 * s11 + s20 * s21
        m11 = s01 * s01 + s11 * s11 + s21 * s21
        b0 = s00 * w0 + s10 * w1 + s20 * w2
        b1 = s01 * w0 + s11 * w1 + s21 * w2
        idet = 1.0 / (m00 * m11 - m01 * m01)
        return (m11 * b0 - m01 * b1) * idet, (m00 * b1 - m01 * b0) * idet

    @staticmethod
    def torques(S, fx: float, fy: float):
        """tau = S (S^T S)^-1 F: the minimum-norm torques with S^T tau = F."""
        s00, s01, s10, s11, s20, s21 = S
        m00 = s00 * s00 + s10 * s10 + s20 * s20
        m01 = s00 * s01 + s10 * s11 + s20 * s21
        m11 = s01 * s01 + s11 * s11 + s21 * s21
        idet = 1.0 / (m00 * m11 - m01 * m01)
        gx = (m11 * fx - m01 * fy) * idet
        gy = (m00 * fy - m01 * fx) * idet
        return s00 * gx + s01 * gy, s10 * gx + s11 * gy, s20 * gx + s21 * gy


def _miss(jx, jy, j2, kx, ky, k2, ix, iy, i2, x, y) -> float:
    """How far circle i misses the intersection of circles j and k nearest (x, y)."""
    dx, dy = kx - jx, ky - jy
    d2 = dx * dx + dy * dy
    d = math.sqrt(d2)
    a = (j2 - k2 + d2) / (2.0 * d)
    h2 = j2 - a * a
    if h2 < 0.0:
        return math.inf
    ex, ey = dx / d, dy / d
    mx, my = jx + a * ex, jy + a * ey
    h = math.sqrt(h2)
    if (x - mx) * -ey + (y - my) * ex < 0.0:
        h = -h
    px, py = mx - h * ey - ix, my + h * ex - iy
    return abs(math.sqrt(px * px + py * py) - math.sqrt(i2))
