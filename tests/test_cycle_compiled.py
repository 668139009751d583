"""rpmctl/_cycle.c is the controller's per-cycle arithmetic of rpmctl/control.py and
rpmctl/kinematics.py, operation for operation: the same doubles, the same errors, the same
state after an error.  An install without a C compiler runs the Python code."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from rpmctl import config as C
from rpmctl import control
from rpmctl import kinematics as K
from rpmctl.loop import ControlLoop


@pytest.fixture(scope="module")
def prof():
    return C.load_profile()


def _pair(prof, filter_hz=None):
    g = prof.geometry.to_geometry()
    c = prof.control
    hz = c.velocity_filter_hz if filter_hz is None else filter_hz
    py = control.Estimator(g, prof.period_s, hz, compiled=False), control.TaskPD(
        c.kp_n_per_m, c.kv_n_s_per_m, c.torque_limit_nm, compiled=False)
    cc = control.Estimator(g, prof.period_s, hz), control.TaskPD(c.kp_n_per_m, c.kv_n_s_per_m, c.torque_limit_nm)
    return py, cc


def _home(prof):
    g = prof.geometry.to_geometry()
    return tuple(float(v) for v in K.inverse(g, g.base.mean(axis=0)))


def _outcome(fn, *args):
    try:
        return ("ok", fn(*args))
    except Exception as err:  # noqa: BLE001 - the error itself is compared
        return ("raised", type(err), str(err))


def _same(a, b):
    """Equal as doubles, NaN equal to NaN, and the same types (an Estimate stays an Estimate)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return (math.isnan(a) and math.isnan(b)) or (a == b and math.copysign(1, a) == math.copysign(1, b))
    return a == b


def test_the_compiled_form_is_built_and_used_by_the_loop(prof):
    """The README's install builds it; the loop runs it unless told otherwise."""
    assert control._compiled is not None, "rpmctl/_cycle.c was not built (pip install -e . needs a C compiler)"
    (pe, pp), (ce, cp) = _pair(prof)
    assert ce.compiled and cp.compiled and not pe.compiled and not pp.compiled
    from rpmctl_hal.replay import ReplayHardware

    loop = ControlLoop(ReplayHardware([]), prof)
    assert loop.est.compiled and loop.pd.compiled and loop._kin is loop.est.kin


def test_a_wandering_reading_gives_the_same_doubles_in_both_forms(prof):
    """20000 readings around the workspace with jittered and missing intervals, encoder wraps
    by whole turns, references off the estimate, saturating gains: every Estimate, closure
    residual and ControlOutput identical."""
    (pe, pp), (ce, cp) = _pair(prof)
    rng = random.Random(7)
    q = list(_home(prof))
    saturated = wrapped = 0
    for k in range(20000):
        for i in range(3):
            q[i] += rng.gauss(0.0, 0.004)
        qq = tuple(q)
        if k % 997 == 0:  # a reading one turn on: a wrap, not motion
            qq = (qq[0] + 2 * math.pi, qq[1], qq[2] - 2 * math.pi)
            wrapped += 1
        dt = rng.choice([None, prof.period_s, 0.0, prof.period_s * 1.1, prof.period_s + 1e-10, 3 * prof.period_s])
        a, b = _outcome(pe.update, qq, dt), _outcome(ce.update, qq, dt)
        assert _same(a, b), (k, a, b)
        assert _same(pe._w, ce._w) and pe._prev == ce._prev
        if a[0] != "ok":
            continue
        ea, eb = a[1], b[1]
        ca = _outcome(pe.kin.closure, *qq, ea.x, ea.y)
        cb = _outcome(ce.kin.closure, *qq, eb.x, eb.y)
        assert _same(ca, cb), (k, ca, cb)
        # closure of a reading that is not the last one (the elbow points recomputed)
        other = (qq[0] + 1e-3, qq[1], qq[2])
        assert _same(_outcome(pe.kin.closure, *other, ea.x, ea.y), _outcome(ce.kin.closure, *other, eb.x, eb.y))
        rx, ry = ea.x + rng.gauss(0.0, 0.003), ea.y + rng.gauss(0.0, 0.003)
        if k % 5 == 0:
            rx += rng.choice([-1, 1]) * 0.2  # far off: the torques saturate and scale
        rv = (rng.gauss(0.0, 0.1), rng.gauss(0.0, 0.1))
        oa, ob = _outcome(pp.compute, ea, rx, ry, *rv), _outcome(cp.compute, eb, rx, ry, *rv)
        assert _same(oa, ob), (k, oa, ob)
        saturated += oa[0] == "ok" and oa[1].saturated
    assert saturated > 100 and wrapped > 10


finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)
anything = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, math.pi, -math.pi]))


@settings(max_examples=400, deadline=None)
@example(q=(math.nan, 0.5, 0.5), prev=(0.0, 0.5, 0.5), dt=None, x=0.3, y=0.25, r=(0.3, 0.25, 0.0, 0.0), w=(0, 0, 0))
@example(q=(math.pi, -math.pi, 0.5), prev=(0.0, 0.0, 0.5), dt=-0.0, x=0.3, y=0.25, r=(0.3, 0.25, 0.0, 0.0),
         w=(1.0, -1.0, 0.0))  # a turn of exactly +-pi (round half to even), dt -0.0 is falsy
@example(q=(3 * math.pi, -5 * math.pi, 0.5), prev=(0.0, 0.0, 0.5), dt=0.001, x=0.3, y=0.25,
         r=(0.3, 0.25, 0.0, 0.0), w=(0, 0, 0))  # 1.5 and -2.5 turns: half to even both ways
@given(q=st.tuples(anything, anything, anything), prev=st.tuples(anything, anything, anything),
       dt=st.one_of(st.none(), anything), x=anything, y=anything, r=st.tuples(anything, anything, finite, finite),
       w=st.tuples(finite, finite, finite))
def test_any_input_gives_the_same_result_or_the_same_error(prof, q, prev, dt, x, y, r, w):
    """NaN, infinities, zero divisions, readings no chain closes on: the same doubles or the
    same exception (type and message), and an update that raised changes no state."""
    (pe, pp), (ce, cp) = _pair(prof)
    for e in (pe, ce):
        e._prev, e._w = prev, w
    a, b = _outcome(pe.update, q, dt), _outcome(ce.update, q, dt)
    assert _same(a, b), (a, b)
    assert _same(pe._w, ce._w) and _same(pe._prev, ce._prev)
    if a[0] == "raised":
        assert pe._w == w and pe._prev == prev
    assert _same(_outcome(pe.kin.closure, *q, x, y), _outcome(ce.kin.closure, *q, x, y))
    if a[0] == "ok":
        assert _same(_outcome(pp.compute, a[1], *r), _outcome(cp.compute, b[1], *r))


def test_a_raw_estimator_and_a_singular_reading_agree(prof):
    """No filter (velocity_filter_hz 0), and the readings at which the Jacobian is singular
    (two active links folded onto their passive ones): the same values or the same error."""
    (pe, _), (ce, _) = _pair(prof, filter_hz=0.0)
    g = prof.geometry.to_geometry()
    q0 = _home(prof)
    for s in (0.0, 1e-12, 0.5, math.pi, 2 * math.pi, -math.pi / 2):
        qq = (q0[0] + s, q0[1] - s, q0[2])
        assert _same(_outcome(pe.update, qq, None), _outcome(ce.update, qq, None))
    # all three base joints in one place: forward kinematics divides by zero in both forms
    flat = g.replace(base=g.base * 0.0)
    pa, ca = control.Estimator(flat, prof.period_s, 0.0, compiled=False), control.Estimator(flat, prof.period_s, 0.0)
    a = _outcome(pa.update, q0, None)
    assert a[0] == "raised" and a[1] is ZeroDivisionError, a
    assert _same(a, _outcome(ca.update, q0, None))


def test_the_boundaries_of_the_filter_and_of_the_circle_test_are_the_same(prof):
    """Exact boundaries the random inputs never hit: an interval exactly 1e-9 s off the period
    (the nominal-period constant is taken at <=), two circles exactly tangent (h^2 = 0 is a
    meeting, not a miss) and a point exactly on the line of centres (the branch test is < 0)."""
    g = prof.geometry.to_geometry()
    for compiled in (False, True):
        assert control.Estimator(g, 1e-9, 50.0, compiled=compiled).compiled is compiled
    pe, ce = (control.Estimator(g, 1e-9, 50.0, compiled=c) for c in (False, True))
    q0 = _home(prof)
    q1 = (q0[0] + 1e-6, q0[1], q0[2])
    for e in (pe, ce):
        e.update(q0, None)
    assert 2e-9 - 1e-9 == 1e-9  # |h - period| exactly 1e-9: the precomputed alpha
    a, b = pe.update(q1, 2e-9), ce.update(q1, 2e-9)
    assert _same(a, b), (a, b)
    assert a.qd[0] == pytest.approx(pe.alpha * 1e-6 / 2e-9), a.qd  # (not 2e-9 / (2e-9 + tau))
    # elbows on the base joints (active links of length 0): circles of radius 1 at distance 2 meet
    # in one point; of radius 1.5, the point (1, 0) is on the line of the centres
    for lb, x, y, want in ((1.0, 1.0, 0.3, None), (1.5, 1.0, 0.0, None)):
        flat = K.Geometry(base=[[0.0, 0.0], [2.0, 0.0], [1.0, 5.0]], active=[0.0] * 3, passive=[lb] * 3,
                          bias=[0.0] * 3, mode=[1.0] * 3)
        kp, kc = (control.Estimator(flat, 1e-3, 0.0, compiled=c).kin for c in (False, True))
        ra, rb = kp.closure(0.0, 0.0, 0.0, x, y), kc.closure(0.0, 0.0, 0.0, x, y)
        assert _same(ra, rb), (lb, ra, rb)
        assert math.isfinite(ra[2]), ra  # chains 1 and 2 meet: chain 3's miss is a distance
