"""Estimator and task-space PD: the per-cycle numerics, in plain floats.

Estimator: O by forward kinematics of all three encoders; joint rates by differencing
the encoder angles (wrapped) over the time between their samples (the SYNC times, not the
loop's schedule), through a first-order low-pass of cut-off ``velocity_filter_hz`` (0 =
raw) discretised for that interval; Odot = S^+ thdot with the 2x2 normal equations.

Controller (the paper's): F = Kp e + Kv edot, tau = S (S^T S)^-1 F, the minimum-norm
torques with S^T tau = F.  Saturation scales the whole torque vector so that no joint
exceeds its limit: the direction of the task force is kept.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from .kinematics import CycleKinematics, Geometry

TWO_PI = 2.0 * math.pi
PROTOCOL = 1  # the compiled module's calling convention this file speaks

try:  # the same arithmetic compiled (rpmctl/_cycle.c); optional: this module is the model
    from . import _cycle as _compiled
except ImportError:  # not built (no C compiler at install): the Python code below runs
    _compiled = None
if _compiled is not None and getattr(_compiled, "PROTOCOL", None) != PROTOCOL:
    # an in-place build older than this file (an editable install after a pull): not used
    import logging

    logging.getLogger(__name__).warning("%s speaks protocol %s, not %d: the Python estimator and controller run "
                                        "(rebuild: pip install -e .)", _compiled.__file__,
                                        getattr(_compiled, "PROTOCOL", None), PROTOCOL)
    _compiled = None


class Estimate(NamedTuple):  # immutable; a named tuple is built 3x faster than a frozen dataclass
    x: float
    y: float
    vx: float
    vy: float
    S: tuple
    margin: float
    qd: tuple[float, float, float]


class Estimator:
    """``kin``: the forward kinematics and closure of the last reading (the loop's closure check
    reuses the elbow points of the reading update() just took)."""

    def __init__(self, geometry: Geometry, period_s: float, filter_hz: float, compiled: bool = True):
        self.geometry = geometry
        self.period = period_s
        self.tau = 0.0 if filter_hz <= 0 else 1.0 / (TWO_PI * filter_hz)
        self.alpha = period_s / (period_s + self.tau)  # at the nominal period
        self._prev = None
        self._w = (0.0, 0.0, 0.0)  # the filtered joint rates (rad/s), replaced whole each update
        self.use_compiled(compiled)

    @property
    def compiled(self) -> bool:
        return self._c_update is not None

    def use_compiled(self, flag: bool) -> None:
        """Run rpmctl/_cycle.c (when built) or this module's Python code: the same doubles."""
        py = CycleKinematics(self.geometry)
        if flag and _compiled is not None:
            self.kin = _compiled.Kin(py.ax, py.ay, py.la, py.lb2, py.bias, Estimate)
            self._c_update = self.kin.update
        else:
            self.kin = py
            self._c_update = None

    def reset(self) -> None:
        self._prev = None
        self._w = (0.0, 0.0, 0.0)

    def resume(self, qd) -> None:
        """Take up at a reading whose predecessor is unknown, with the rates ``qd`` the estimator
        had after it (replay across cycles a log lacks): the next update() returns those rates
        for that reading, as the live estimator did, and filters on from there."""
        self._prev = None
        self._w = (float(qd[0]), float(qd[1]), float(qd[2]))

    def update(self, q, dt: float | None = None) -> Estimate:
        """``dt``: the time since the previous reading was sampled (default: the period).
        A reading that raises (a division by zero, a NaN angle's turn) changes no state."""
        c = self._c_update
        if c is not None:
            e = c(q, self._prev, self._w, dt, self.period, self.alpha, self.tau)
            self._w = e[6]
            self._prev = q
            return e
        q0, q1, q2 = q
        x, y, S, margin = self.kin.forward_jacobian(q0, q1, q2)
        w0, w1, w2 = self._w
        p = self._prev
        if p is not None:
            h = dt or self.period
            inv_h = 1.0 / h
            # the low-pass for this interval (a jittered clock is no bias); on the nominal
            # period exactly the precomputed constant, so lockstep runs and replays repeat bit for bit
            a = self.alpha if abs(h - self.period) <= 1e-9 else h / (h + self.tau)
            d0, d1, d2 = q0 - p[0], q1 - p[1], q2 - p[2]
            # a jump by a whole turn is a wrap of the reading, not motion
            if not (-math.pi < d0 < math.pi):
                d0 -= TWO_PI * round(d0 / TWO_PI)
            if not (-math.pi < d1 < math.pi):
                d1 -= TWO_PI * round(d1 / TWO_PI)
            if not (-math.pi < d2 < math.pi):
                d2 -= TWO_PI * round(d2 / TWO_PI)
            w0 += a * (d0 * inv_h - w0)
            w1 += a * (d1 * inv_h - w1)
            w2 += a * (d2 * inv_h - w2)
            qd = (w0, w1, w2)
        else:
            qd = self._w
        # CycleKinematics.velocity written out (the same operations): S^+ thdot, 2x2 normal equations
        s00, s01, s10, s11, s20, s21 = S
        m00 = s00 * s00 + s10 * s10 + s20 * s20
        m01 = s00 * s01 + s10 * s11 + s20 * s21
        m11 = s01 * s01 + s11 * s11 + s21 * s21
        b0 = s00 * w0 + s10 * w1 + s20 * w2
        b1 = s01 * w0 + s11 * w1 + s21 * w2
        idet = 1.0 / (m00 * m11 - m01 * m01)
        self._w = qd
        self._prev = q
        return Estimate(x, y, (m11 * b0 - m01 * b1) * idet, (m00 * b1 - m01 * b0) * idet, S, margin, qd)


class ControlOutput(NamedTuple):
    tau: tuple[float, float, float]
    fx: float
    fy: float
    ex: float
    ey: float
    scale: float
    saturated: bool


class TaskPD:
    """The gains and limits are fixed at construction (the compiled form takes them as one
    tuple built here): new gains, a new TaskPD (as a profile change builds a new loop)."""

    def __init__(self, kp, kv, torque_limit, compiled: bool = True):
        self.kpx, self.kpy = float(kp[0]), float(kp[1])
        self.kvx, self.kvy = float(kv[0]), float(kv[1])
        self.limit = tuple(float(v) for v in torque_limit)
        self._gains = (self.kpx, self.kpy, self.kvx, self.kvy) + self.limit
        self.use_compiled(compiled)

    @property
    def compiled(self) -> bool:
        return self._c_pd is not None

    def use_compiled(self, flag: bool) -> None:
        """Run rpmctl/_cycle.c (when built) or this module's Python code: the same doubles."""
        self._c_pd = _compiled.pd if flag and _compiled is not None else None

    def compute(self, est: Estimate, rx, ry, rvx, rvy) -> ControlOutput:
        c = self._c_pd
        if c is not None:
            return c(est, rx, ry, rvx, rvy, self._gains, ControlOutput)
        ex, ey = rx - est.x, ry - est.y
        fx = self.kpx * ex + self.kvx * (rvx - est.vx)
        fy = self.kpy * ey + self.kvy * (rvy - est.vy)
        # CycleKinematics.torques written out (the same operations): tau = S (S^T S)^-1 F
        s00, s01, s10, s11, s20, s21 = est.S
        m00 = s00 * s00 + s10 * s10 + s20 * s20
        m01 = s00 * s01 + s10 * s11 + s20 * s21
        m11 = s01 * s01 + s11 * s11 + s21 * s21
        idet = 1.0 / (m00 * m11 - m01 * m01)
        gx = (m11 * fx - m01 * fy) * idet
        gy = (m00 * fy - m01 * fx) * idet
        t0, t1, t2 = s00 * gx + s01 * gy, s10 * gx + s11 * gy, s20 * gx + s21 * gy
        lim = self.limit
        r = max(abs(t0) / lim[0], abs(t1) / lim[1], abs(t2) / lim[2])
        if r > 1.0:
            s = 1.0 / r
            return ControlOutput((t0 * s, t1 * s, t2 * s), fx, fy, ex, ey, s, True)
        return ControlOutput((t0, t1, t2), fx, fy, ex, ey, 1.0, False)
