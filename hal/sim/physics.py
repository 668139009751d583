"""Rigid-body dynamics of the closed chain, in task space, for the simulator.

Generalised coordinates: the end-effector position X (2,).  Each chain's actuated angle
th_i(X) comes from the loop closure (the chain's own inverse kinematics), so

    thdot_i  = S_i(X) . Xdot
    thddot_i = S_i(X) . Xddot + c_i(X, Xdot)
    c_i      = (la_i cos(qb_i - th_i) thdot_i^2 + lb_i qbdot_i^2) / (la_i sin(qb_i - th_i))

(differentiate O = A + la u(th) + lb u(qb) twice and project on u(qb)).  The kinetic
energy is T = 1/2 m_O |Xdot|^2 + 1/2 sum J_i thdot_i^2 with

    J_i = rotor inertia * gear^2 + active link inertia about A_i + (m_b / 2) la_i^2
    m_O = end-effector mass + sum m_b / 2

(each passive link lumped half at B_i and half at O: the documented model).  Lagrange's
equations then reduce, because the Christoffel terms of the S_i cancel, to

    M(X) Xddot + S^T (J o c) = S^T (tau - friction),   M = m_O I + S^T diag(J) S

which is the issue's M(X) Xddot + C(X, Xdot) Xdot = S^T (tau - friction), with
friction_i = b_i thdot_i + fc_i tanh(thdot_i / eps).  Integrated with classical RK4 at the
loop period, in scalar closed forms (no numpy, no trigonometric call but one tanh per chain
per evaluation; energy drift ~1e-13 per second in free motion: see the tests).

This module deliberately does not import rpmctl's kinematics: the simulated robot is an
independent implementation that the controller's model is tested against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PROTOCOL = 1  # the compiled module's calling convention this file speaks

try:  # the same arithmetic compiled (hal/sim/_physics.c); optional: this module is the model
    from . import _physics as _compiled
except ImportError:  # not built (no C compiler at install): the Python code below runs
    _compiled = None
if _compiled is not None and getattr(_compiled, "PROTOCOL", None) != PROTOCOL:
    # an in-place build older than this file (an editable install after a pull): not used
    import logging

    logging.getLogger(__name__).warning("%s speaks protocol %s, not %d: the Python physics runs (rebuild: pip "
                                        "install -e .)", _compiled.__file__, getattr(_compiled, "PROTOCOL", None),
                                        PROTOCOL)
    _compiled = None


class PhysicsError(RuntimeError):
    """The simulated mechanism left its assembly (a chain cannot close)."""


@dataclass(frozen=True)
class ChainParams:
    ax: float
    ay: float
    la: float
    lb: float
    mode: float
    inertia: float  # J_i, kg m^2 at the joint
    viscous: float  # N m s / rad
    coulomb: float  # N m
    eps: float  # rad/s


def _positive_mass(value) -> float:
    """The point mass: finite and > 0, so that with the joints' inertias >= 0 (the sim build's
    ranges) the task-space mass matrix m I + sum J s s^T is positive definite, its
    determinant >= m^2: no division by zero in either form of the step, no 0 * inf."""
    m = float(value)
    if not (math.isfinite(m) and m > 0.0):
        raise ValueError(f"point_mass: must be finite and > 0 kg, got {value!r}")
    return m


class RobotPhysics:
    """The true robot: task-space state (X, Xdot) and continuous joint angles.

    Per evaluation each chain costs one square root and one tanh (friction): the elbow
    direction u(th) = cos(phi + m gamma), sin(...) is r rotated by m gamma, with cos(gamma) / L
    and sin(gamma) / L from the law of cosines (no atan2, acos, or |r|), and
    u(qb) = (r - la u(th)) / lb.  The angles themselves (one atan2 per chain) are needed only
    once per step, for the continuous joint angles.  (The form with |r| and two square roots,
    as first written, agrees to rounding: tests/test_physics.py runs both.)
    """

    def __init__(self, chains: tuple[ChainParams, ChainParams, ChainParams], point_mass: float, x0, v0=(0.0, 0.0),
                 compiled: bool = True):
        self._point_mass = _positive_mass(point_mass)
        self._use_compiled = compiled and _compiled is not None
        self.chains = chains
        self.x, self.y = float(x0[0]), float(x0[1])
        self.vx, self.vy = float(v0[0]), float(v0[1])
        self.work_in = 0.0  # integral of thdot . tau
        self.work_friction = 0.0  # integral of thdot . friction (>= 0)
        self.time = 0.0
        th = self._angles(self.x, self.y)
        self._th = list(th)  # continuous (unwrapped) joint angles
        self._w = [0.0, 0.0, 0.0]
        self._update_joints()

    @property
    def chains(self) -> tuple[ChainParams, ChainParams, ChainParams]:
        return self._chains

    @chains.setter
    def chains(self, chains) -> None:
        """The per-chain constants of the cyclic code, as plain floats (set again when chains change)."""
        chains = tuple(chains)
        for c in chains:
            if c.mode not in (1.0, -1.0):
                raise ValueError(f"working mode must be +1 or -1, not {c.mode}")
        self._chains = chains
        self._k = tuple((c.ax, c.ay, c.la, c.lb, c.mode, c.la * c.la - c.lb * c.lb, 0.5 / c.la, 1.0 / c.lb)
                        for c in chains)
        # the cyclic code's: ax, ay, la, mode, la^2 - lb^2, 1 / (2 la), -la, J la, J lb^2, J, b, fc, 1 / eps
        self._kc = tuple((c.ax, c.ay, c.la, c.mode, c.la * c.la - c.lb * c.lb, 0.5 / c.la, -c.la, c.inertia * c.la,
                          c.inertia * c.lb * c.lb, c.inertia, c.viscous, c.coulomb, 1.0 / c.eps) for c in chains)
        self._kj = tuple(k[:7] for k in self._kc)  # _update_joints' part
        self._set_model()

    @property
    def point_mass(self) -> float:
        return self._point_mass

    @point_mass.setter
    def point_mass(self, value: float) -> None:
        self._point_mass = _positive_mass(value)
        self._set_model()

    @property
    def compiled(self) -> bool:
        """True when step() runs the compiled form of this module's arithmetic (bit for bit the
        same doubles); False for the Python code (not built, or asked for)."""
        return self._model is not None

    def use_compiled(self, on: bool) -> None:
        self._use_compiled = bool(on) and _compiled is not None
        self._set_model()

    def _set_model(self) -> None:
        self._model = _compiled.make(self._kc, self._point_mass) if self._use_compiled else None

    # ----------------------------------------------------------- kinematics
    def _chain(self, i: int, x: float, y: float):
        """cos th, sin th, cos qb, sin qb, sin(qb - th), cos(qb - th) of chain i at O = (x, y)."""
        ax, ay, la, lb, m, d2, h2la, ilb = self._k[i]
        rx, ry = x - ax, y - ay
        L2 = rx * rx + ry * ry
        L = math.sqrt(L2)
        iL = 1.0 / L
        cosg = (d2 + L2) * h2la * iL
        if not -1.0 < cosg < 1.0:
            raise PhysicsError(f"chain cannot close at ({x * 1e3:.2f}, {y * 1e3:.2f}) mm")
        sing = m * math.sqrt(1.0 - cosg * cosg)
        cp, sp = rx * iL, ry * iL
        ct, st = cp * cosg - sp * sing, sp * cosg + cp * sing
        return ct, st, (rx - la * ct) * ilb, (ry - la * st) * ilb, (ry * ct - rx * st) * ilb, \
            (rx * ct + ry * st - la) * ilb

    def _angles(self, x, y):
        """th_i = atan2(r_i) + mode_i acos(cos gamma_i): the branch the continuous angles start on."""
        out = []
        for ax, ay, la, lb, m, d2, h2la, ilb in self._k:
            self._chain(len(out), x, y)  # raises if the chain cannot close
            rx, ry = x - ax, y - ay
            L2 = rx * rx + ry * ry
            out.append(math.atan2(ry, rx) + m * math.acos((d2 + L2) * h2la / math.sqrt(L2)))
        return tuple(out)

    # ----------------------------------------------------------- dynamics
    def _eval(self, x, y, vx, vy, tau):
        """Xddot and the powers (thdot . tau, thdot . friction) at one state.

        Per chain, with r = O - A, L2 = |r|^2 and A' = L cos(gamma) = (la^2 - lb^2 + L2) / (2 la):
        a = cos(gamma) / L = A' / L2 and b = mode sin(gamma) / L = mode sqrt(1 / L2 - a^2), so that
        u(th) = (rx a - ry b, ry a + rx b); then la sin(qb - th) = -la b L2, lb cos(qb - th) = A' - la,
        and the row of S is (r - la u(th)) / (la lb sin(qb - th)) * lb.
        """
        sqrt, tanh = math.sqrt, math.tanh
        m00 = m11 = self._point_mass
        m01 = fx = fy = p_in = p_fr = 0.0
        for (ax, ay, la, m, d2, h2la, nla, Jla, Jlb2, J, visc, coul, ieps), t in zip(self._kc, tau):
            rx = x - ax
            ry = y - ay
            L2 = rx * rx + ry * ry
            if not L2 > 0.0:  # O on the base joint
                raise PhysicsError(f"chain cannot close at ({x * 1e3:.2f}, {y * 1e3:.2f}) mm")
            Ac = (d2 + L2) * h2la  # L cos(gamma)
            iL2 = 1.0 / L2
            a = Ac * iL2
            b2 = iL2 - a * a  # sin(gamma)^2 / L2
            if not b2 > 0.0:
                raise PhysicsError(f"chain cannot close at ({x * 1e3:.2f}, {y * 1e3:.2f}) mm")
            b = m * sqrt(b2)
            ct = rx * a - ry * b  # u(th)
            st = ry * a + rx * b
            bL2 = b * L2  # -lb sin(qb - th)
            kk = 1.0 / (nla * bL2)  # 1 / (la lb sin(qb - th))
            s0 = (rx - la * ct) * kk  # row of S
            s1 = (ry - la * st) * kk
            w = s0 * vx + s1 * vy  # thdot
            wb = (ct * vx + st * vy) / bL2  # qbdot
            Jconv = (Jla * (Ac - la) * w * w + Jlb2 * wb * wb) * kk  # J c
            fr = visc * w + coul * tanh(w * ieps)
            Js0 = J * s0
            Js1 = J * s1
            m00 += Js0 * s0
            m01 += Js0 * s1
            m11 += Js1 * s1
            g = t - fr - Jconv  # generalised joint force
            fx += s0 * g
            fy += s1 * g
            p_in += w * t
            p_fr += w * fr
        idet = 1.0 / (m00 * m11 - m01 * m01)
        return (m11 * fx - m01 * fy) * idet, (m00 * fy - m01 * fx) * idet, p_in, p_fr

    def step(self, tau, dt: float) -> None:
        """Advance by dt with joint torques tau (held constant over the step), RK4."""
        if len(tau) != 3:  # (both forms: the compiled one would index past it, zip() would drop chains)
            raise ValueError(f"tau: three joint torques (N m), got {len(tau)}")
        if self._model is not None:
            r = _compiled.step(self._model, self.x, self.y, self.vx, self.vy, tau[0], tau[1], tau[2], dt,
                               *self._th)
            if len(r) == 12:
                self.x, self.y, self.vx, self.vy, win, wfr, t0, t1, t2, w0, w1, w2 = r
                self.work_in += win
                self.work_friction += wfr
                self.time += dt
                th, w = self._th, self._w
                th[0], th[1], th[2] = t0, t1, t2
                w[0], w[1], w[2] = w0, w1, w2
                return
            if r[0] is False:  # chain n fails at the new state: as step() and _update_joints do
                self.x, self.y, self.vx, self.vy, win, wfr, n = r[1:8]
                self.work_in += win
                self.work_friction += wfr
                self.time += dt
                self._th[:n] = r[8:8 + n]
                self._w[:n] = r[11:11 + n]
            raise PhysicsError(f"chain cannot close at ({r[1] * 1e3:.2f}, {r[2] * 1e3:.2f}) mm")
        ev = self._eval
        x, y, vx, vy = self.x, self.y, self.vx, self.vy
        a1x, a1y, p1, q1 = ev(x, y, vx, vy, tau)
        h = 0.5 * dt
        x2, y2, vx2, vy2 = x + h * vx, y + h * vy, vx + h * a1x, vy + h * a1y
        a2x, a2y, p2, q2 = ev(x2, y2, vx2, vy2, tau)
        x3, y3, vx3, vy3 = x + h * vx2, y + h * vy2, vx + h * a2x, vy + h * a2y
        a3x, a3y, p3, q3 = ev(x3, y3, vx3, vy3, tau)
        x4, y4, vx4, vy4 = x + dt * vx3, y + dt * vy3, vx + dt * a3x, vy + dt * a3y
        a4x, a4y, p4, q4 = ev(x4, y4, vx4, vy4, tau)
        s = dt / 6.0
        self.x = x + s * (vx + 2 * vx2 + 2 * vx3 + vx4)
        self.y = y + s * (vy + 2 * vy2 + 2 * vy3 + vy4)
        self.vx = vx + s * (a1x + 2 * a2x + 2 * a3x + a4x)
        self.vy = vy + s * (a1y + 2 * a2y + 2 * a3y + a4y)
        self.work_in += s * (p1 + 2 * p2 + 2 * p3 + p4)
        self.work_friction += s * (q1 + 2 * q2 + 2 * q3 + q4)
        self.time += dt
        self._update_joints()

    def _update_joints(self) -> None:
        """Continuous joint angles and joint rates at the current state, in one pass (as _eval)."""
        prev = self._th
        w = self._w
        x, y, vx, vy = self.x, self.y, self.vx, self.vy
        two_pi = 2.0 * math.pi
        sqrt, atan2 = math.sqrt, math.atan2
        i = 0
        for ax, ay, la, m, d2, h2la, nla in self._kj:
            rx = x - ax
            ry = y - ay
            L2 = rx * rx + ry * ry
            if not L2 > 0.0:  # O on the base joint
                raise PhysicsError(f"chain cannot close at ({x * 1e3:.2f}, {y * 1e3:.2f}) mm")
            iL2 = 1.0 / L2
            a = (d2 + L2) * h2la * iL2
            b2 = iL2 - a * a
            if not b2 > 0.0:
                raise PhysicsError(f"chain cannot close at ({x * 1e3:.2f}, {y * 1e3:.2f}) mm")
            b = m * sqrt(b2)
            ct = rx * a - ry * b
            st = ry * a + rx * b
            d = atan2(st, ct) - prev[i]
            if not -math.pi < d < math.pi:  # the angle came round through atan2's cut
                d -= two_pi * round(d / two_pi)
            prev[i] += d
            # thdot = u(qb) . Xdot / (la sin(qb - th)), u(qb) = (r - la u(th)) / lb
            w[i] = ((rx - la * ct) * vx + (ry - la * st) * vy) / (nla * b * L2)
            i += 1

    # ----------------------------------------------------------- views
    @property
    def position(self) -> tuple[float, float]:
        return self.x, self.y

    @property
    def velocity(self) -> tuple[float, float]:
        return self.vx, self.vy

    def joint_angles(self) -> tuple[float, float, float]:
        """Continuous actuated joint angles th_i (rad)."""
        return tuple(self._th)

    def joint_velocities(self) -> tuple[float, float, float]:
        """Joint rates th_i dot (rad/s) at the current state."""
        return tuple(self._w)

    def kinetic_energy(self, x=None, y=None, vx=None, vy=None) -> float:
        x = self.x if x is None else x
        y = self.y if y is None else y
        vx = self.vx if vx is None else vx
        vy = self.vy if vy is None else vy
        T = 0.5 * self.point_mass * (vx * vx + vy * vy)
        for i, c in enumerate(self.chains):
            _, _, cq, sq, sn, _ = self._chain(i, x, y)
            w = (cq * vx + sq * vy) / (c.la * sn)
            T += 0.5 * c.inertia * w * w
        return T

    def accel(self, X, V, tau) -> np.ndarray:
        ax, ay, _, _ = self._eval(X[0], X[1], V[0], V[1], tau)
        return np.array([ax, ay])

    def jacobian(self, X) -> np.ndarray:
        rows = []
        for i, c in enumerate(self.chains):
            _, _, cq, sq, sn, _ = self._chain(i, X[0], X[1])
            rows.append((cq / (c.la * sn), sq / (c.la * sn)))
        return np.array(rows)

    def inverse_dynamics(self, X, V, A) -> np.ndarray:
        """The minimum-norm joint torques that produce Xddot = A at (X, V)."""
        S = self.jacobian(X)
        zero = (0.0, 0.0, 0.0)
        # generalised force needed: M A + S^T (J c + friction) = S^T tau
        ax0, ay0, _, _ = self._eval(X[0], X[1], V[0], V[1], zero)  # A with tau = 0
        M = self.mass_matrix(X)
        F = M @ (np.asarray(A, float) - np.array([ax0, ay0]))
        return S @ np.linalg.solve(S.T @ S, F)

    def mass_matrix(self, X) -> np.ndarray:
        S = self.jacobian(X)
        J = np.array([c.inertia for c in self.chains])
        return self.point_mass * np.eye(2) + S.T @ (J[:, None] * S)
