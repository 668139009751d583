"""The encoder-jump check on a joint back after lost TPDOs: the HAL holds a stale joint's
last value, so the next fresh reading carries the motion of every cycle it missed.  The
bound covers the time since that joint's last fresh reading, not one period (a lossy bus with
a generous ``bus.stale_cycles_fault`` faulted ``encoder_jump`` on ordinary motion); a real
jump after stale cycles is still one."""

import numpy as np

from rpmctl import kinematics as K

from test_supervision import P0, enabled, reading  # noqa: F401  (the supervision tests' replay helpers)


def _run(profile, extra):
    prof = profile.model_copy(update={"bus": profile.bus.model_copy(update={"stale_cycles_fault": 20}),
                                      # holding, the motion is a following error: the jump alone is under test
                                      "limits": profile.limits.model_copy(update={"following_error_mm": 100.0})})
    lim = prof.limits
    v = 0.5 * lim.max_joint_velocity_rad_s  # joint 2 at half its limit
    q0 = K.inverse(K.NOMINAL, np.asarray(P0))
    st = [reading(q0, k * 1e-3) for k in range(6)]
    held = q0 + np.array([0.0, v * 5e-3, 0.0])  # its last fresh value, then 8 cycles without a TPDO from it
    st[5] = reading(held, 5e-3)
    st += [reading(held, k * 1e-3, fresh=(True, False, True)) for k in range(6, 14)]
    back = q0 + np.array([0.0, v * 14e-3 + extra, 0.0])  # 9 periods of motion in one reading
    st.append(reading(back, 14e-3))
    assert 9 * v * 1e-3 > lim.encoder_jump_factor * lim.max_joint_velocity_rad_s * 1e-3  # beyond one period's bound
    loop, rec, k = enabled(st, prof)
    loop._closure_tol = 1e9  # the jump alone is under test
    for j in range(k, 15):
        loop.step(j * 1e-3)
    return loop


def test_a_joint_back_after_lost_tpdos_is_judged_over_the_time_it_was_missing(profile):
    loop = _run(profile, 0.0)
    assert loop.fault is None, loop.fault


def test_a_real_jump_after_lost_tpdos_is_still_a_fault(profile):
    loop = _run(profile, 0.3)
    assert loop.fault is not None and loop.fault.reason == "encoder_jump", loop.fault
    assert "joint 2 moved" in loop.fault.detail and "in 9.00 ms" in loop.fault.detail, loop.fault.detail


def test_late_tpdos_of_a_stale_joint_restart_its_span(profile):
    """A TPDO that arrives after read() stopped waiting is stored but not fresh: the joint's value
    moves while it is marked stale.  Its span restarts at each such value, so a jump in one
    period after eight late cycles is judged over two periods, not nine."""
    prof = profile.model_copy(update={"bus": profile.bus.model_copy(update={"stale_cycles_fault": 20}),
                                      "limits": profile.limits.model_copy(update={"following_error_mm": 100.0})})
    lim = prof.limits
    one = lim.encoder_jump_factor * lim.max_joint_velocity_rad_s * 1e-3  # one period's bound
    v = 3.0  # rad/s
    q0 = K.inverse(K.NOMINAL, np.asarray(P0))
    st = [reading(q0, k * 1e-3) for k in range(6)]
    st += [reading(q0 + np.array([0.0, v * (k - 6) * 1e-3, 0.0]), k * 1e-3, fresh=(True, False, True))
           for k in range(6, 14)]
    jump = 4 * one  # beyond two periods' bound, well within nine
    st.append(reading(q0 + np.array([0.0, v * 8e-3 + jump, 0.0]), 14e-3))
    loop, rec, k = enabled(st, prof)
    loop._closure_tol = 1e9
    for j in range(k, 15):
        loop.step(j * 1e-3)
    assert loop.fault is not None and loop.fault.reason == "encoder_jump", loop.fault
    assert "in 2.00 ms" in loop.fault.detail, loop.fault.detail
