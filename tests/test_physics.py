"""The simulator's physics: energy, inverse dynamics, work-energy with friction."""

import math

import numpy as np
import pytest

from rpmctl_hal.sim.physics import ChainParams
from rpmctl import kinematics as K
from rpmctl.rig import build_physics


def physics(build, profile, friction=True, v0=(0.15, -0.08)):
    p = build_physics(profile, build)
    if not friction:
        p.chains = tuple(ChainParams(c.ax, c.ay, c.la, c.lb, c.mode, c.inertia, 0.0, 0.0, c.eps) for c in p.chains)
    p.vx, p.vy = v0
    p._update_joints()
    return p


def test_energy_conserved_in_free_motion(profile, build):
    p = physics(build, profile, friction=False)
    E0 = p.kinetic_energy()
    dt = profile.period_s
    for _ in range(int(round(1.0 / dt))):
        p.step((0.0, 0.0, 0.0), dt)
    assert abs(p.kinetic_energy() - E0) / E0 <= 1e-9
    # and it really moved through the workspace
    assert np.hypot(p.x - 0.29, p.y - 0.25) > 0.05


def test_inverse_dynamics_against_finite_differences_of_the_lagrangian(profile, build):
    """d/dt(dT/dXdot) - dT/dX computed by finite differences equals S^T tau."""
    p = physics(build, profile, friction=False)
    X = np.array([0.31, 0.24])
    V = np.array([0.12, -0.2])
    A = np.array([1.5, 0.7])
    tau = p.inverse_dynamics(X, V, A)
    S = p.jacobian(X)
    Q = S.T @ tau  # generalised force

    def T(x, v):
        return p.kinetic_energy(x[0], x[1], v[0], v[1])

    def dT_dv(x, v, h=1e-6):
        return np.array([(T(x, v + h * e) - T(x, v - h * e)) / (2 * h) for e in np.eye(2)])

    def dT_dx(x, v, h=1e-6):
        return np.array([(T(x + h * e, v) - T(x - h * e, v)) / (2 * h) for e in np.eye(2)])

    dt = 1e-5
    ddt = (dT_dv(X + V * dt + 0.5 * A * dt**2, V + A * dt) - dT_dv(X - V * dt + 0.5 * A * dt**2, V - A * dt)) / (2 * dt)
    lag = ddt - dT_dx(X, V)
    assert np.allclose(lag, Q, rtol=1e-5, atol=1e-6 * np.abs(Q).max())
    # forward dynamics undoes inverse dynamics
    assert np.allclose(p.accel(X, V, tuple(tau)), A, atol=1e-9)


@pytest.mark.parametrize("substeps,tol", [(1, 2e-6), (10, 1e-9)])
def test_work_energy_balance_with_friction_and_torque(profile, build, substeps, tol):
    """T(t) - T(0) = work of the motors - work of friction.  At the loop period the
    Coulomb kink limits RK4 to ~1e-6 of the energy scale; ten substeps give 1e-9 (4th order)."""
    p = physics(build, profile, friction=True)
    E0 = p.kinetic_energy()
    dt = profile.period_s / substeps
    for k in range(1000 * substeps):
        t = k * dt
        tau = (0.6 * np.sin(7 * t), -0.4, 0.3 * np.cos(3 * t))
        p.step(tau, dt)
    balance = p.kinetic_energy() - E0 - (p.work_in - p.work_friction)
    assert p.work_friction > 0.01 * E0
    assert abs(balance) <= tol * max(E0, p.work_in, p.work_friction)


def test_physics_matches_the_controller_kinematics(profile, build):
    p = physics(build, profile)
    g = build.geometry.to_geometry()
    X = np.array([p.x, p.y])
    th = np.array(p.joint_angles())
    q = th - g.bias
    assert np.allclose(K.forward(g, q), X, atol=1e-12)
    assert np.allclose(p.jacobian(X), K.jacobian(g, X), atol=1e-12)


def test_task_space_mass_is_a_few_kg(profile, build):
    p = physics(build, profile)
    ev = np.linalg.eigvalsh(p.mass_matrix(np.array([0.29, 0.25])))
    assert 1.0 < ev.min() and ev.max() < 10.0


def _reference_accel(p, x, y, vx, vy, tau):
    """The trigonometric form of the model (atan2/acos per chain, as first written): Xddot."""
    import math

    m00 = m11 = p.point_mass
    m01 = fx = fy = 0.0
    for c, t in zip(p.chains, tau):
        rx, ry = x - c.ax, y - c.ay
        L = math.hypot(rx, ry)
        th = math.atan2(ry, rx) + c.mode * math.acos((c.la**2 + L * L - c.lb**2) / (2 * c.la * L))
        qb = math.atan2(ry - c.la * math.sin(th), rx - c.la * math.cos(th))
        sn, cs = math.sin(qb - th), math.cos(qb - th)
        s0, s1 = math.cos(qb) / (c.la * sn), math.sin(qb) / (c.la * sn)
        w = s0 * vx + s1 * vy
        wb = (math.cos(th) * vx + math.sin(th) * vy) / (-c.lb * sn)
        conv = (c.la * cs * w * w + c.lb * wb * wb) / (c.la * sn)
        g = t - (c.viscous * w + c.coulomb * math.tanh(w / c.eps)) - c.inertia * conv
        m00 += c.inertia * s0 * s0
        m01 += c.inertia * s0 * s1
        m11 += c.inertia * s1 * s1
        fx += s0 * g
        fy += s1 * g
    det = m00 * m11 - m01 * m01
    return (m11 * fx - m01 * fy) / det, (m00 * fy - m01 * fx) / det


def test_scalar_closed_forms_match_the_trigonometric_model(profile, build):
    """The per-substep code (no atan2/acos/sin/cos) is the same model to rounding, over the workspace."""
    p = physics(build, profile)
    rng = np.random.default_rng(7)
    for _ in range(500):
        x, y = 0.29 + rng.uniform(-0.12, 0.12), 0.25 + rng.uniform(-0.12, 0.12)
        vx, vy = rng.normal(0.0, 0.3, 2)
        tau = tuple(rng.normal(0.0, 1.0, 3))
        ax, ay, _, _ = p._eval(x, y, vx, vy, tau)
        rx, ry = _reference_accel(p, x, y, vx, vy, tau)
        assert abs(ax - rx) <= 1e-9 * (1 + abs(rx)) and abs(ay - ry) <= 1e-9 * (1 + abs(ry))


def test_lockstep_physics_repeats_bit_for_bit(profile, build):
    runs = []
    for _ in range(2):
        p = physics(build, profile)
        for k in range(500):
            p.step((0.3 * np.sin(0.01 * k), -0.2, 0.1), profile.period_s)
        runs.append((p.x, p.y, p.vx, p.vy, p.joint_angles(), p.work_in, p.work_friction))
    assert runs[0] == runs[1]


def _expanded_eval(p, x, y, vx, vy, tau):
    """The per-substep code as first written in closed form (|r|, cos and sin of gamma, two square
    roots per chain): the same model as RobotPhysics._eval, with other roundings."""
    m00 = m11 = p.point_mass
    m01 = fx = fy = p_in = p_fr = 0.0
    for c, t in zip(p.chains, tau):
        la, lb, ilb = c.la, c.lb, 1.0 / c.lb
        rx, ry = x - c.ax, y - c.ay
        L2 = rx * rx + ry * ry
        iL = 1.0 / math.sqrt(L2)
        cosg = (la * la - lb * lb + L2) * (0.5 / la) * iL
        sing = c.mode * math.sqrt(1.0 - cosg * cosg)
        cp, sp = rx * iL, ry * iL
        ct, st = cp * cosg - sp * sing, sp * cosg + cp * sing
        lsn = ry * ct - rx * st
        k = lb / (la * lsn)
        s0, s1 = (rx - la * ct) * ilb * k, (ry - la * st) * ilb * k
        w = s0 * vx + s1 * vy
        wb = (ct * vx + st * vy) * (-1.0 / lsn)
        conv = ((rx * ct + ry * st - la) * ilb * la * w * w + lb * wb * wb) * k
        fr = c.viscous * w + c.coulomb * math.tanh(w * (1.0 / c.eps))
        m00 += c.inertia * s0 * s0
        m01 += c.inertia * s0 * s1
        m11 += c.inertia * s1 * s1
        g = t - fr - c.inertia * conv
        fx += s0 * g
        fy += s1 * g
        p_in += w * t
        p_fr += w * fr
    idet = 1.0 / (m00 * m11 - m01 * m01)
    return (m11 * fx - m01 * fy) * idet, (m00 * fy - m01 * fx) * idet, p_in, p_fr


def test_rk4_matches_the_expanded_closed_forms_over_thousands_of_steps(profile, build):
    """The one-square-root form integrates to the same trajectory as the expanded form, to
    rounding (1e-12 m over 4 s of varying torques, friction on)."""
    new, old = physics(build, profile), physics(build, profile)
    old.use_compiled(False)  # (the compiled step never calls _eval)
    old._eval = lambda x, y, vx, vy, tau: _expanded_eval(old, x, y, vx, vy, tau)
    worst = [0.0, 0.0, 0.0]
    reach = 0.0
    for k in range(4000):
        t = k * profile.period_s
        tau = (0.6 * math.sin(7 * t), -0.4 + 0.3 * math.cos(2 * t), 0.3 * math.cos(3 * t))
        new.step(tau, profile.period_s)
        old.step(tau, profile.period_s)
        worst[0] = max(worst[0], abs(new.x - old.x), abs(new.y - old.y))
        worst[1] = max(worst[1], abs(new.vx - old.vx), abs(new.vy - old.vy))
        worst[2] = max(worst[2], *(abs(a - b) for a, b in zip(new.joint_angles(), old.joint_angles())))
        reach = max(reach, math.hypot(new.x - 0.29, new.y - 0.25))
    assert reach > 0.005  # it moved
    assert worst[0] < 1e-12 and worst[1] < 1e-10 and worst[2] < 1e-11, worst
    assert abs(new.work_in - old.work_in) <= 1e-9 * abs(old.work_in)
    assert abs(new.work_friction - old.work_friction) <= 1e-9 * old.work_friction


def test_the_compiled_step_is_the_python_step_bit_for_bit(profile, build):
    """hal/sim/_physics.c is the same arithmetic as this module's Python code, operation for
    operation: 4 s of varying torques with friction, across a fast swing, give identical
    doubles (state, works, continuous angles, rates).  The README's install builds it; an
    install without a C compiler runs the Python code (RobotPhysics.compiled is False)."""
    from rpmctl_hal.sim import physics as P

    assert P._compiled is not None, "hal/sim/_physics.c was not built (pip install -e . needs a C compiler)"
    fast, slow = physics(build, profile), physics(build, profile)
    slow.use_compiled(False)
    assert fast.compiled and not slow.compiled
    moved = 0.0
    for k in range(4000):
        t = k * profile.period_s
        tau = (0.9 * math.sin(7 * t), -0.6 + 0.5 * math.cos(2 * t), 0.4 * math.cos(3 * t))
        fast.step(tau, profile.period_s)
        slow.step(tau, profile.period_s)
        got = (fast.x, fast.y, fast.vx, fast.vy, fast.work_in, fast.work_friction, fast.time,
               *fast.joint_angles(), *fast.joint_velocities())
        want = (slow.x, slow.y, slow.vx, slow.vy, slow.work_in, slow.work_friction, slow.time,
                *slow.joint_angles(), *slow.joint_velocities())
        assert got == want, (k, got, want)
        moved = max(moved, math.hypot(fast.x - 0.29, fast.y - 0.25))
    assert moved > 0.005


def test_the_compiled_step_fails_where_the_python_step_fails(profile, build):
    """Thrown out of the workspace in one step, at speeds around the one where a chain first
    cannot close (found by bisection, in several directions), both forms either take the
    same step or raise PhysicsError naming the same point and leave the same state behind."""
    from rpmctl_hal.sim.physics import PhysicsError

    def run(compiled, speed, ang):
        p = physics(build, profile, v0=(speed * math.cos(ang), speed * math.sin(ang)))
        p.use_compiled(compiled)
        err = None
        try:
            p.step((0.5, -0.5, 0.2), profile.period_s)
        except PhysicsError as e:
            err = str(e)
        return err, p.x, p.y, p.vx, p.vy, p.work_in, p.work_friction, p.time, p.joint_angles(), p.joint_velocities()

    failures = 0
    for ang in (0.0, 1.3, 2.5, 4.0, 5.5):
        lo, hi = 0.0, 2000.0  # m/s: 2 m in a 1 ms step leaves any workspace
        assert run(False, hi, ang)[0] is not None
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if run(False, mid, ang)[0] is not None else (mid, hi)
        for k in range(-20, 21):
            speed = hi * (1 + k * 1e-12)
            a, b = run(True, speed, ang), run(False, speed, ang)
            assert a == b, (ang, speed, a, b)
            failures += a[0] is not None
    assert failures >= 5


@pytest.mark.parametrize("compiled", [True, False])
def test_bad_torques_and_masses_are_refused_alike_by_both_forms(profile, build, compiled):
    """Three torques, a positive point mass: the same ValueError naming the field in both forms
    of the step (before, a short tau dropped chains in Python's zip and indexed past the end in
    C, and a zero mass divided by zero in Python and gave inf in C)."""
    p = physics(build, profile)
    p.use_compiled(compiled)
    state = (p.x, p.y, p.vx, p.vy, list(p._th))
    for tau in ((0.1, 0.2), (0.1, 0.2, 0.3, 0.4)):
        with pytest.raises(ValueError, match="tau: three joint torques"):
            p.step(tau, profile.period_s)
    assert (p.x, p.y, p.vx, p.vy, list(p._th)) == state  # refused before any change
    for m in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="point_mass: must be finite and > 0 kg"):
            p.point_mass = m
        with pytest.raises(ValueError, match="point_mass: must be finite and > 0 kg"):
            type(p)(p.chains, m, (p.x, p.y))
