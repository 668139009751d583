"""Supervision that holds when the host misbehaves (issue 13), and the loop as the one owner
of the cycle (issue 14, 19): deterministic, on recorded joint states and fake clocks."""

import json
import math
import threading
import time

import numpy as np
import pytest

from rpmctl_hal import cia402
from rpmctl_hal.errors import HalOperationError
from rpmctl_hal.replay import ReplayHardware
from rpmctl_hal.sim.faults import FaultEvent
from rpmctl_hal.types import HalEvent, HalEventKind, JointState, Lifecycle
from rpmctl import config as C
from rpmctl import kinematics as K
from rpmctl.errors import SafetyFault
from rpmctl.loop import ControlLoop, Mode
from rpmctl.runner import RealtimeSession, Runner
from rpmctl.trajectory import Phase, Plan

P0 = (0.29, 0.25)
OE = 0x0237  # OPERATION ENABLED
SOD = 0x0250  # SWITCH ON DISABLED


def reading(q, t, fresh=(True, True, True), sw=OE, events=(), sample_time=None):
    return JointState(t, tuple(float(v) for v in q), (math.nan,) * 3, (math.nan,) * 3, (0, 0, 0), (sw,) * 3,
                      tuple(fresh), tuple(events), t if sample_time is None else sample_time)


def at_pose(n, point=P0, g=K.NOMINAL, dt=1e-3, **kw):
    q = K.inverse(g, np.asarray(point))
    return [reading(q, k * dt, **kw) for k in range(n)]


class Events:
    """A recorder that keeps the events (and ignores the data)."""

    dropped = 0

    def __init__(self):
        self.events = []

    def event(self, t, level, message):
        self.events.append((t, level, message))

    def record(self, *a):
        pass

    def errors(self):
        return [m for _, lvl, m in self.events if lvl == "error"]


def make(states, profile, hw_cls=ReplayHardware):
    hw = hw_cls(states)
    hw.configure()
    rec = Events()
    return ControlLoop(hw, profile, recorder=rec), rec


def cycle_until_holding(loop, detail=lambda: None) -> int:
    """Enable the way every caller does: two fresh readings, a request, then cycles (1 ms
    apart) until the HAL confirms.  Returns the next cycle's index."""
    k = 0
    while k < 2:  # two fresh readings of all three drives
        loop.step(k * 1e-3)
        k += 1
    loop.request_enable(k * 1e-3)
    while loop.mode is not Mode.HOLD:
        loop.step(k * 1e-3)
        k += 1
        assert k < 10, (loop.mode, detail())
    return k


def enabled(states, profile, hw_cls=ReplayHardware):
    """A loop holding; returns (loop, recorder, next cycle index)."""
    loop, rec = make(states, profile, hw_cls)
    return loop, rec, cycle_until_holding(loop, lambda: rec.events)


def hold_plan(point, duration=0.05, name="hold-here"):
    return Plan([Phase("path-hold", 0.0, duration, None, None, point)], name=name)


# ------------------------------------------------------------------ stalls, measured in time
def test_one_long_stall_faults_and_reports_its_length(profile):
    loop, rec, k = enabled(at_pose(50), profile)
    now = k * 1e-3
    loop.step(now)
    loop.step(now + 2.0, missed=2000)  # one 2 s stall: a single late wake-up, not a streak
    assert loop.mode is Mode.FAULT and loop.hw.state is Lifecycle.FAULT
    assert loop.fault.reason == "stall"
    assert loop.fault.detail == ("2.000 s since the last completed cycle (2000 cycles missed; "
                                 "limits.max_stall_s = 0.05 s)")
    assert rec.errors() == ["FAULT stall: " + loop.fault.detail]


def test_a_gap_within_the_limit_is_only_counted(profile):
    loop, rec, k = enabled(at_pose(50), profile)
    gap = 0.8 * profile.limits.max_stall_s
    loop.step(k * 1e-3)
    loop.step(k * 1e-3 + gap, missed=int(gap / 1e-3) - 1)
    assert loop.mode is Mode.HOLD and loop.fault is None
    assert loop.max_gap_s == pytest.approx(gap)


def test_a_pause_with_every_drive_disabled_is_no_stall(profile):
    loop, rec = make(at_pose(10, sw=SOD), profile)
    loop.step(0.0)
    loop.step(5.0, missed=5000)
    assert loop.mode is Mode.IDLE and loop.fault is None


def fake_clock():
    t = [0]

    def clock():
        return t[0]

    def sleep(s):
        t[0] += int(round(s * 1e9))

    return t, clock, sleep


def test_injected_loop_stall_on_a_fake_clock_faults_with_its_length(profile):
    """The runner blocks the loop thread (here: the fake clock's sleep) for 2 s at t = 0.02 s."""
    t, clock, sleep = fake_clock()
    loop, rec = make(at_pose(100), profile)
    r = Runner(loop, lockstep=False, realtime_setup=False, clock_ns=clock, sleep=sleep,
               faults=[FaultEvent("loop_stall", at_time_s=0.02, value=2.0),
                       FaultEvent("send_error", at_time_s=0.01)])  # not the runner's: ignored here
    r.run(lambda: loop.cycle >= 3)
    loop.enable(r.now)
    assert loop.mode is Mode.HOLD
    r.run(lambda: loop.mode is Mode.FAULT, max_s=5.0)
    assert loop.fault.reason == "stall"
    assert loop.fault.detail.startswith("2.00")  # 2.000 or 2.001 s: the stall plus the cycle it cost
    assert "cycles missed" in loop.fault.detail
    assert r.stats.stalls_injected == 1 and r.stats.missed >= 1999
    assert any("injected loop_stall: the loop thread blocks for 2.000 s" in m for _, _, m in rec.events)


def test_injected_loop_stall_in_lockstep_jumps_the_clock(profile):
    loop, rec = make(at_pose(100), profile)
    r = Runner(loop, lockstep=True, faults=[FaultEvent("loop_stall", at_cycle=10, value=1.0)])
    r.run(lambda: loop.cycle >= 3)
    loop.enable(r.now)
    r.run(lambda: loop.mode is Mode.FAULT, max_s=2.0)
    assert loop.fault.reason == "stall" and loop.fault.detail.startswith("1.001 s since the last completed cycle")
    assert r.stats.missed == 1000


def test_a_pause_between_runs_with_torque_on_is_not_left_out(profile):
    t, clock, sleep = fake_clock()
    loop, rec = make(at_pose(100), profile)
    r = Runner(loop, lockstep=False, realtime_setup=False, clock_ns=clock, sleep=sleep)
    r.run(lambda: loop.cycle >= 3)
    loop.enable(r.now)
    t[0] += 200_000_000  # 0.2 s of planning on the loop's thread, with the drives enabled
    r.run(lambda: True)
    assert r.stats.missed == 199 and r.stats.idle_pause_s == 0.0
    assert loop.fault.reason == "stall" and loop.fault.detail.startswith("0.200 s since the last completed cycle")


def test_a_pause_between_runs_while_disabled_reanchors(profile):
    t, clock, sleep = fake_clock()
    loop, rec = make(at_pose(100, sw=SOD), profile)
    r = Runner(loop, lockstep=False, realtime_setup=False, clock_ns=clock, sleep=sleep)
    r.run(lambda: loop.cycle >= 3)
    t[0] += 200_000_000
    r.run(lambda: True)
    assert r.stats.missed == 0 and r.stats.idle_pause_s == pytest.approx(0.2)
    assert loop.mode is Mode.IDLE and loop.fault is None


def test_a_log_opened_before_the_first_cycle_is_stamped_on_the_loop_clock(profile):
    """A log takes the wall time of loop time 0 when it opens (open_recorder): in real time that
    starts the loop's clock, so the start-up pause before the first cycle (0.47 s measured in a
    standalone track: connecting, commissioning) is loop time and the cycles after it are
    stamped when they happened, not that much earlier."""
    t, clock, sleep = fake_clock()
    loop, rec = make(at_pose(100, sw=SOD), profile)
    r = Runner(loop, lockstep=False, realtime_setup=False, clock_ns=clock, sleep=sleep)
    wall0 = time.time_ns()
    epoch = r.epoch_wall_ns()
    assert abs(epoch - wall0) < 50_000_000  # loop time 0 is now
    t[0] += 470_000_000  # the log is open; the first run starts 0.47 s later
    r.run(lambda: loop.cycle >= 3)
    assert r.now == pytest.approx(0.473, abs=1e-6), r.now  # on the same clock as the log's epoch
    assert r.stats.missed == 0 and r.stats.idle_pause_s == pytest.approx(0.47)
    assert r.epoch_wall_ns() - epoch < 50_000_000  # asked again: the same epoch


def test_realtime_setup_once_per_session_across_runs(profile, monkeypatch):
    import rpmctl.runner as R

    calls = []

    def refuse(*a):
        calls.append(a)
        raise PermissionError(1, "not permitted (test)")

    monkeypatch.setattr(R.os, "sched_setscheduler", refuse)
    monkeypatch.setattr(R.RealtimeSession, "collect", lambda self: None)
    t, clock, sleep = fake_clock()
    loop, rec = make(at_pose(100, sw=SOD), profile)
    session = RealtimeSession(enabled=True)
    r = Runner(loop, lockstep=False, realtime=session, clock_ns=clock, sleep=sleep)
    try:
        for _ in range(3):
            r.run(lambda: True)
        assert len(calls) == 1 and session.is_open
        assert r.stats.realtime["sched_fifo"].startswith("refused")
        r.finish()
        assert session.is_open  # the caller's session: the runner does not close it
    finally:
        session.close()
    assert not session.is_open


# ------------------------------------------------------------------ HAL errors
class FailingReplay(ReplayHardware):
    fail_read_at = None
    fail_write_at = None

    def _read(self, now):
        if self.fail_read_at is not None and self._i >= self.fail_read_at:
            raise HalOperationError("sending SYNC failed: injected send_error")
        return super()._read(now)

    def _write(self, command):
        if self.fail_write_at is not None and self._i >= self.fail_write_at:
            raise HalOperationError("sending RPDOs failed: [Errno 105] No buffer space available")
        super()._write(command)


@pytest.mark.parametrize("where,attr,text", [
    ("read()", "fail_read_at", "HalOperationError: sending SYNC failed: injected send_error"),
    ("write()", "fail_write_at", "HalOperationError: sending RPDOs failed: [Errno 105] No buffer space available"),
])
def test_a_hal_exception_is_a_group_fault_never_an_exception(profile, where, attr, text):
    loop, rec, k = enabled(at_pose(60), profile, FailingReplay)
    setattr(loop.hw, attr, k + 5)
    for j in range(k, k + 20):
        loop.step(j * 1e-3)  # never raises
    assert loop.mode is Mode.FAULT and loop.hw.state is Lifecycle.FAULT
    assert loop.fault.reason == "hal_error"
    assert loop.fault.detail == f"{where} raised {text}"
    assert rec.errors()[0] == f"FAULT hal_error: {where} raised {text}"
    if where == "read()":  # the bus stays broken: every cycle's read fails, counted, not one event each
        assert loop.hal_errors == 15 and len(rec.errors()) <= 4
    assert loop.snapshot()["fault"] == {"reason": "hal_error", "detail": f"{where} raised {text}"}


def test_a_failing_listener_is_a_fault_not_an_exception(profile):
    loop, rec, k = enabled(at_pose(20), profile)

    def broken(lp, now, js, est):
        raise ZeroDivisionError("float division by zero")

    loop.listeners.append(broken)
    loop.step(k * 1e-3)
    assert loop.fault.reason == "internal_error"
    assert loop.fault.detail == "the cycle raised ZeroDivisionError: float division by zero"


# ------------------------------------------------------------------ enabling
def test_enable_is_refused_until_all_three_drives_sent_fresh_readings(profile):
    states = at_pose(3, fresh=(True, False, True)) + at_pose(10)
    loop, rec = make(states, profile)
    with pytest.raises(SafetyFault) as e:
        loop.request_enable(0.0)
    assert e.value.reason == "not_ready" and e.value.detail == "no reading from the drives yet"
    loop.step(0.0)
    with pytest.raises(SafetyFault, match="not_ready: no fresh reading from drive 2 in the last cycle"):
        loop.request_enable(0.0)
    assert loop.snapshot()["ready"] is False and "drive 2" in loop.snapshot()["not_ready"]
    for k in range(1, 4):
        loop.step(k * 1e-3)
    with pytest.raises(SafetyFault, match="waiting for fresh readings of all three drives"):
        loop.request_enable(3e-3)  # one fresh cycle is not enough
    loop.step(4e-3)
    assert loop.snapshot()["ready"] is True and loop.snapshot()["not_ready"] is None
    loop.request_enable(4e-3)
    assert loop.hw.state is Lifecycle.INACTIVE  # nothing enabled until the next cycle


def test_enable_is_refused_on_a_stale_estimate(profile):
    loop, rec = make(at_pose(10), profile)
    for k in range(3):
        loop.step(k * 1e-3)
    with pytest.raises(SafetyFault, match=r"not_ready: the last reading is 1\.998 s old: the loop is not cycling"):
        loop.request_enable(2.0)


def test_enable_holds_the_measured_pose_never_a_default(profile):
    point = (0.31, 0.27)
    loop, rec, k = enabled(at_pose(20, point), profile)
    assert loop.hold == pytest.approx(point, abs=1e-9)
    assert any(m == "enabled, holding (310.00, 270.00) mm" for _, _, m in rec.events)
    loop.step(k * 1e-3)
    tau = loop.hw.commands[-1].torque
    assert max(map(abs, tau)) < 1e-6  # holding where it is: no force toward anything


def test_enable_in_fault_names_the_fault(profile):
    loop, rec, k = enabled(at_pose(20), profile)
    loop.external_fault(k * 1e-3, "estop", "emergency stop")
    with pytest.raises(SafetyFault, match=r"fault_active: reset the fault before enabling \(emergency stop\)"):
        loop.request_enable(k * 1e-3)
    loop.request_reset()
    loop.step(k * 1e-3)  # RESETTING
    loop.step((k + 1) * 1e-3)  # the HAL confirms: IDLE
    assert loop.mode is Mode.IDLE and loop.fault is None


# ------------------------------------------------------------------ closure
def test_closure_refuses_a_wrong_gear_before_any_torque(profile):
    """Joint 2's drive says 51:1 where the drive has 50:1; the robot is the Table I build."""
    q = K.inverse(K.TABLE_I, np.asarray(P0))
    wrong = q * np.array([1.0, 50 / 51, 1.0])
    loop, rec = make([reading(wrong, k * 1e-3) for k in range(10)], profile)
    for k in range(3):
        loop.step(k * 1e-3)
    r = K.closure_residuals(K.NOMINAL, wrong) * 1e3
    with pytest.raises(SafetyFault) as e:
        loop.request_enable(2e-3)
    msg = str(e.value)
    assert msg.startswith(f"not_ready: closure check failed: the three encoders disagree on the end-effector "
                          f"point by {r.min():.2f} mm")
    assert f"chain 2 misses the point of chains 1 and 3 by {r[1]:.2f} mm" in msg
    assert f"limits.closure_tolerance_mm = {profile.limits.closure_tolerance_mm:g}" in msg and "gear_ratio" in msg
    assert r.min() > 10  # measured: 12.9 mm at the start pose
    assert loop.hw.state is Lifecycle.INACTIVE and loop.hw.commands == []


def test_the_table1_build_passes_the_closure_check_with_the_nominal_profile(profile):
    q = K.inverse(K.TABLE_I, np.asarray(P0))
    loop, rec = make([reading(q, k * 1e-3) for k in range(10)], profile)
    for k in range(3):
        loop.step(k * 1e-3)
    assert loop.not_ready is None
    assert 0.2 < loop.snapshot()["closure_mm"] < 0.4  # measured: 0.28 mm here, at most 3.2 mm anywhere


def test_closure_is_watched_while_holding(profile):
    q = K.inverse(K.NOMINAL, np.asarray(P0))
    good = [reading(q, k * 1e-3) for k in range(10)]
    slipped = [reading(q + np.array([0.0, 0.0, 0.05]), (10 + k) * 1e-3) for k in range(10)]  # a lost 2.9 deg
    loop, rec, k = enabled(good + slipped, profile)
    loop._jump = 1e9  # a jump this size also trips the encoder-jump check: here the closure must see it
    for j in range(k, 12):
        loop.step(j * 1e-3)
    assert loop.fault.reason == "closure"
    assert loop.fault.detail.startswith("the three encoders disagree on the end-effector point by")
    assert loop.hw.state is Lifecycle.FAULT


# ------------------------------------------------------------------ velocity from the sample time
def test_velocity_over_the_sample_time_is_unbiased_on_a_jittered_clock(profile):
    """Constant joint rates; SYNC goes out late by a jittered amount each cycle (the wake-up
    lateness), the encoders are sampled then.  Over the sample time the rates come out
    exact on every cycle; over the scheduled time they are off by tens of per cent."""
    rng = np.random.default_rng(7)
    n, period = 400, 1e-3
    late = np.minimum(rng.lognormal(np.log(100e-6), 0.6, n), 0.9e-3)  # p50 100 us, p99 ~400 us
    ts = np.arange(n) * period + late
    rates = np.array([0.3, -0.2, 0.25])  # rad/s
    q0 = K.inverse(K.NOMINAL, np.asarray(P0))

    def run(sample_time):
        states = [reading(q0 + rates * ts[k], k * period, sample_time=(ts[k] if sample_time else k * period))
                  for k in range(n)]
        loop, _ = make(states, profile)
        out = []
        for k in range(n):
            loop.step(k * period)
            out.append(loop.last.qd)
        return np.array(out)[100:]  # after the 150 Hz filter has settled

    exact = run(True)
    rel = (exact - rates) / rates
    assert np.abs(rel).max() < 1e-6 and abs(rel.mean()) < 1e-7
    naive = run(False)
    nrel = np.abs((naive - rates) / rates)
    assert np.percentile(nrel, 99) > 0.1  # what the scheduled time gives on the same data


# ------------------------------------------------------------------ error frames by severity
def test_error_frames_by_severity(profile):
    ev = {s: HalEvent(HalEventKind.BUS_ERROR, None, 0x20, m, s) for s, m in
          (("info", "ACK error"), ("warning", "error passive"), ("fault", "bus off"))}
    states = at_pose(3) + [reading(q, (3 + k) * 1e-3, events=(ev["info"],)) for k, q in
                           enumerate([K.inverse(K.NOMINAL, np.asarray(P0))] * 5)]
    states += [reading(K.inverse(K.NOMINAL, np.asarray(P0)), 8e-3 + k * 1e-3, events=(ev["warning"],)) for k in range(3)]
    states += [reading(K.inverse(K.NOMINAL, np.asarray(P0)), 11e-3, events=(ev["fault"],))] + at_pose(3)
    loop, rec, k = enabled(states, profile)
    for j in range(k, 11):
        loop.step(j * 1e-3)
    assert loop.mode is Mode.HOLD and loop.bus_errors >= 4
    infos = [m for _, lvl, m in rec.events if lvl == "info" and m.startswith("CAN ACK error")]
    warns = [m for _, lvl, m in rec.events if lvl == "warning" and m.startswith("CAN error passive")]
    assert len(infos) == 1 and len(warns) == 1  # rate-limited: one a second
    loop.step(11e-3)
    assert loop.fault.reason == "bus_error" and loop.fault.detail == "CAN bus off"


def test_stale_counting_restarts_at_enable(profile):
    q = K.inverse(K.NOMINAL, np.asarray(P0))
    states = at_pose(4) + [reading(q, (4 + k) * 1e-3, fresh=(True, k % 3 != 2, True)) for k in range(20)]
    states += [reading(q, 30e-3 + k * 1e-3, fresh=(True, False, True)) for k in range(3)]
    loop, rec, k = enabled(states, profile)
    assert loop._stale == [0, 0, 0]
    for j in range(k, 24):
        loop.step(j * 1e-3)  # one stale cycle in three: never three in a row
    assert loop.mode is Mode.HOLD
    for j in range(24, 27):
        loop.step(j * 1e-3)
    assert loop.fault.reason == "stale_tpdo" and loop.fault.detail == "drive 2: no TPDO for 3 cycles"


# ------------------------------------------------------------------ the mailbox and requests
def test_submit_starts_a_plan_at_the_next_cycle_and_a_job_ends_in_hold(profile):
    loop, rec, k = enabled(at_pose(200), profile)
    here = tuple(loop.hold)
    ticket = loop.submit(hold_plan(here))
    with pytest.raises(SafetyFault, match="busy: a plan is already waiting to start"):
        loop.submit(hold_plan(here))
    assert loop.mode is Mode.HOLD  # nothing happens until the loop's next cycle
    loop.step(k * 1e-3)
    assert loop.mode is Mode.TRACK and loop.snapshot()["plan_seq"] == ticket
    assert loop.submission_result == (ticket, True, "tracking hold-here: 0.050 s, 1 phases")
    with pytest.raises(SafetyFault, match="not_holding: a plan starts only in HOLD; the loop is in TRACK"):
        loop.submit(hold_plan(here))
    for j in range(k + 1, k + 120):
        loop.step(j * 1e-3)
    snap = loop.snapshot()
    assert loop.mode is Mode.HOLD and snap["plan_done_seq"] == ticket and snap["mode"] == "HOLD"
    assert snap["cycle"] == loop.cycle and loop.hw.state is Lifecycle.ACTIVE  # still cycling, still enabled
    json.dumps(snap)  # plain data for the daemon's status


def test_a_submission_that_arrives_when_the_loop_left_hold_is_rejected(profile):
    loop, rec, k = enabled(at_pose(50), profile)
    ticket = loop.submit(hold_plan(tuple(loop.hold)))
    loop.external_fault(k * 1e-3, "estop", "emergency stop")
    loop.step(k * 1e-3)
    assert loop.plan_seq == 0 and loop.snapshot()["submission"] is None  # the fault emptied the mailbox
    loop.request_reset()
    for j in range(k + 1, k + 6):
        loop.step(j * 1e-3)
    assert loop.mode is Mode.IDLE
    with pytest.raises(SafetyFault, match="not_holding"):
        loop.submit(hold_plan(P0))
    assert ticket == 1


def test_request_stop_from_another_thread_takes_effect_within_a_cycle(profile):
    loop, rec, k = enabled(at_pose(400), profile)
    loop.submit(hold_plan(tuple(loop.hold), duration=0.3))
    loop.step(k * 1e-3)
    th = threading.Thread(target=loop.request_stop, args=("client",))
    th.start()
    th.join()
    loop.step((k + 1) * 1e-3)
    assert loop.mode in (Mode.STOPPING, Mode.HOLD) and loop.stop_reason == "client"
    assert any(m == "ramped stop: client" for _, _, m in rec.events)
    loop.step((k + 2) * 1e-3)
    assert loop.mode is Mode.HOLD and loop.plan_done is False and loop.snapshot()["stop"] == "client"


def test_request_disable_ramps_then_disables(profile):
    loop, rec, k = enabled(at_pose(400), profile)
    loop.request_disable()
    for j in range(k, k + 5):
        loop.step(j * 1e-3)
    assert loop.mode is Mode.IDLE and loop.hw.state is Lifecycle.INACTIVE
    msgs = [m for _, _, m in rec.events]
    assert msgs[-3:] == ["stopped at (290.00, 250.00) mm", "disabling the drives", "drives disabled"]
    assert all(c.torque == (0.0, 0.0, 0.0) for c in loop.hw.commands[-1:])


# ------------------------------------------------------------------ closure on the simulator
def wrong_joint2(profile, key, value):
    drives = list(profile.drives)
    drives[1] = drives[1].model_copy(update={key: value})
    return profile.model_copy(update={"drives": tuple(drives)})


def test_a_wrong_gear_is_refused_at_configure_naming_the_joint(profile, build):
    """drives.yaml says 51:1 for joint 2, the drive's 0x6091 says 50:1: the HAL refuses first."""
    from rpmctl_hal.errors import HalInitError
    from rpmctl.rig import build_rig

    rig = build_rig(wrong_joint2(profile, "gear_ratio", 51), build)
    try:
        with pytest.raises(HalInitError, match=r"node 2: .*joint2.*gear_ratio = 51"):
            rig.hardware.configure()
        assert rig.sim.states() == (cia402.State.SWITCH_ON_DISABLED,) * 3
    finally:
        rig.close()


@pytest.mark.parametrize("key,value", [("zero_offset_counts", 131072), ("direction", -1)])
def test_a_wrong_drives_yaml_is_refused_before_any_drive_is_enabled(profile, build, key, value):
    """Joint 2 described wrongly (a zero offset one motor turn off: a lost turn; the
    direction flipped); the simulated Table I build keeps its own drive parameters.  Nothing
    the drives report gives it away: only the redundant encoder does."""
    from rpmctl.rig import build_rig

    wrong = wrong_joint2(profile, key, value)
    rig = build_rig(wrong, build)
    try:
        rig.hardware.configure()
        loop = ControlLoop(rig.hardware, wrong)
        runner = Runner(loop, lockstep=True)
        runner.run(lambda: loop.cycle >= 5)
        with pytest.raises(SafetyFault) as e:
            loop.request_enable(runner.now)
        assert e.value.reason == "not_ready"
        assert e.value.detail.startswith("closure check failed: the three encoders disagree on the end-effector "
                                         "point by ")
        assert "chain 2 misses the point of chains 1 and 3 by" in e.value.detail
        assert loop.snapshot()["closure_mm"] > profile.limits.closure_tolerance_mm
        runner.run(lambda: loop.cycle >= 10)
        assert loop.mode is Mode.IDLE and rig.hardware.state is Lifecycle.INACTIVE
        assert rig.sim.states() == (cia402.State.SWITCH_ON_DISABLED,) * 3  # nothing was enabled
    finally:
        rig.close()


def test_a_flipped_joint1_hides_at_the_start_pose_and_is_caught_once_moving(profile, build):
    """Chain 1's base is on y = 250 mm: at the start pose (290, 250) its mirror image is a
    consistent reading (closure 2.3 mm, let through).  With the direction flipped the torque is
    flipped too, so holding is stable; the continuous closure check stops the first motion."""
    from rpmctl.rig import build_rig
    from rpmctl.trajectory import plan_trajectory

    wrong = profile.model_copy(update={"drives": (
        profile.drives[0].model_copy(update={"direction": -1}),) + tuple(profile.drives[1:])})
    rig = build_rig(wrong, build)
    try:
        rig.hardware.configure()
        loop = ControlLoop(rig.hardware, wrong)
        runner = Runner(loop, lockstep=True)
        runner.run(lambda: loop.cycle >= 5)
        assert 2.0 < loop.snapshot()["closure_mm"] < 2.5 and loop.not_ready is None
        loop.enable(runner.now)
        runner.run(lambda: False, max_s=0.2)
        assert loop.mode is Mode.HOLD and loop.peak_torque < 0.01  # holds still
        loop.submit(plan_trajectory(C.load_trajectory("line"), (loop.last.x, loop.last.y)))
        runner.run(lambda: loop.mode is Mode.FAULT or loop.plan_done, max_s=3.0)
        assert loop.fault is not None and loop.fault.reason == "closure", loop.fault
        assert "chain 1 misses the point of chains 2 and 3 by" in loop.fault.detail
        x, y = rig.sim.truth[1:3]
        assert math.hypot(x - 0.29, y - 0.25) < 0.06  # stopped early in the approach (49 mm at the 10 mm tolerance)
    finally:
        rig.close()


def test_garbage_is_collected_only_while_every_drive_is_disabled(profile, monkeypatch):
    collected = []
    monkeypatch.setattr(RealtimeSession, "collect", lambda self: collected.append(loop.mode))
    t, clock, sleep = fake_clock()
    loop, rec = make(at_pose(400), profile)
    session = RealtimeSession(enabled=False).open()
    r = Runner(loop, lockstep=False, realtime=session, clock_ns=clock, sleep=sleep, gc_interval_s=0.05)
    r.run(lambda: loop.cycle >= 120)  # IDLE (the recorded drives show OPERATION ENABLED: torque possible)
    assert collected == []
    idle, _ = make(at_pose(400, sw=SOD), profile)
    loop = idle
    r2 = Runner(idle, lockstep=False, realtime=session, clock_ns=clock, sleep=sleep, gc_interval_s=0.05)
    r2.run(lambda: idle.cycle >= 120)
    assert collected == [Mode.IDLE, Mode.IDLE] and r2.stats_gc == 2


def test_reset_stats_starts_a_job_afresh(profile):
    loop, rec, k = enabled(at_pose(30), profile)
    loop.peak_torque, loop.saturated_cycles, loop.max_gap_s = 3.0, 7, 0.02
    loop.tracking.add(0.001, 0.002)
    loop.reset_stats()
    assert (loop.peak_torque, loop.saturated_cycles, loop.max_gap_s, loop.tracking.n) == (0.0, 0, 0.0, 0)
    assert loop.enable_pending is False


# ------------------------------------------------------------------ requests from jobs / the lead (issue 15 session)
def test_the_encoder_jump_bound_covers_at_least_one_period(profile):
    """Two SYNCs 0.39 ms apart, positions sampled a period apart: no encoder_jump; a real jump still is one."""
    q = K.inverse(K.NOMINAL, np.asarray(P0))
    w = 0.5 * profile.limits.encoder_jump_factor * profile.limits.max_joint_velocity_rad_s  # rad/s, allowed
    st = [reading(q, k * 1e-3) for k in range(6)]
    st.append(reading(q + np.array([0.0, w * 1e-3, 0.0]), 6e-3, sample_time=5.39e-3))  # a period's motion in 0.39 ms
    st.append(reading(q + np.array([0.0, w * 1e-3 + 0.2, 0.0]), 7e-3))  # a real jump
    loop, rec, k = enabled(st, profile)
    loop._closure_tol = 1e9  # the jump alone is under test
    for j in range(k, 7):
        loop.step(j * 1e-3)
    assert loop.fault is None, loop.fault
    loop.step(7e-3)
    assert loop.fault.reason == "encoder_jump"


def test_the_closure_is_judged_only_on_fresh_readings_of_all_three(profile):
    q = K.inverse(K.NOMINAL, np.asarray(P0))
    off = q + np.array([0.0, 0.0, 0.01])  # the chains disagree (judged against a tight tolerance)
    st = [reading(q, k * 1e-3) for k in range(6)] + [reading(off, 6e-3, fresh=(True, True, False)),
                                                     reading(off, 7e-3)]
    loop, rec, k = enabled(st, profile)
    loop._jump = 1e9
    loop._closure_tol = 1e-4
    for j in range(k, 7):
        loop.step(j * 1e-3)
    assert loop.fault is None, loop.fault
    loop.step(7e-3)
    assert loop.fault.reason == "closure"


def test_the_closure_message_says_when_two_circles_do_not_meet(profile):
    loop, _ = make(at_pose(3), profile)
    loop.step(0.0)
    text = loop._closure_text(loop.last, (math.inf, 0.02, 0.03))
    assert "inf" not in text and "chain 1: the circles of chains 2 and 3 do not meet" in text
    assert "chain 2 misses the point of chains 1 and 3 by 20.00 mm" in text
