"""The idle rate (issue 17): a loop that is IDLE with every drive disabled cycles slowly; the
drives' SYNC supervision (0x1006) is off meanwhile and back before any enable; the heartbeat
stays within the drives' consumer time.  Real time on the in-process loopback with the
simulator on the wall clock (its SYNC watch and heartbeat consumer run on their own thread),
the path a real robot takes; the figures asserted leave room for a loaded machine."""

import time

import can
import pytest

from rpmctl.errors import ConfigError
from rpmctl.loop import ControlLoop, Mode
from rpmctl.rig import build_rig
from rpmctl.runner import Runner
from rpmctl_hal import cia402
from rpmctl_hal.canopen import pdo
from rpmctl_hal.errors import LifecycleError
from rpmctl_hal.types import ZERO_COMMAND

S = cia402.State


class Spy(can.Listener):
    """Every frame on the wire with its arrival time."""

    def __init__(self):
        self.frames = []

    def on_message_received(self, msg):
        self.frames.append((time.monotonic(), msg.arbitration_id))

    def gaps(self, cob_id, t0=None, t1=None):
        ts = [t for t, c in self.frames if c == cob_id and (t0 is None or t >= t0) and (t1 is None or t <= t1)]
        return [b - a for a, b in zip(ts, ts[1:])]


@pytest.fixture
def machine(profile, build):
    rig = build_rig(profile, build, lockstep=False)  # loopback, the simulator on the wall clock
    spy = Spy()
    spy_bus = rig.sim.network.bus._hub.bus(channel="spy")
    spy_bus.attach([spy])
    loop = ControlLoop(rig.hardware, profile)
    runner = Runner(loop, lockstep=False, realtime_setup=False, idle_rate_hz=50, idle_after_s=0.2)
    rig.hardware.configure()
    yield rig, loop, runner, spy
    rig.close()
    spy_bus.shutdown()


def no_drive_faulted(rig):
    for d in rig.sim.drives:
        assert not d.sync_lost and not d.hb_lost, (d.spec.node_id, d.fault_causes)
        assert not {0x8700, 0x8130} & set(d.emcy_sent), (d.spec.node_id, d.emcy_sent)
    assert rig.sim.states() == (S.SWITCH_ON_DISABLED,) * 3


def test_a_long_idle_at_the_low_rate_keeps_the_drives_healthy(machine, profile):
    rig, loop, runner, spy = machine
    seen = {"idle_1006": set(), "t_idle": None}

    def until():
        if runner.idle:
            seen["t_idle"] = seen["t_idle"] or time.monotonic()
            seen.setdefault("missed_at_entry", runner.stats.missed)
            seen["missed_idle"] = runner.stats.missed - seen["missed_at_entry"]
            seen["idle_1006"].add(tuple(d.sync_period_us for d in rig.sim.drives))
        return seen["t_idle"] is not None and time.monotonic() - seen["t_idle"] > 1.5

    runner.run(until, max_s=10.0)
    t_idle, t_end = seen["t_idle"], time.monotonic()
    assert runner.stats.idle_entries == 1 and loop.mode is Mode.IDLE and loop.fault is None
    assert seen["idle_1006"] == {(0, 0, 0)}  # no drive watched SYNC while it came at 50 Hz
    assert 30 <= runner.stats.idle_cycles <= 80  # 1.5 s at 50 Hz
    assert seen["missed_idle"] == 0  # a 20 ms cycle is not 19 missed ones (a late wake at idle neither)
    sync = spy.gaps(pdo.SYNC_COB_ID, t_idle + 0.1, t_end - 0.05)
    assert sorted(sync)[len(sync) // 2] > 0.015  # SYNC really came at 50 Hz: a 1 ms watch would have fired
    hb = spy.gaps(pdo.HEARTBEAT_BASE + profile.bus.master_node_id)
    consumer = profile.bus.master_heartbeat_ms * profile.bus.heartbeat_timeout_factor / 1000
    assert max(hb) < consumer, (max(hb), consumer)  # the master heartbeat within the drives' consumer time
    no_drive_faulted(rig)
    # the run ended at the full rate again: SYNC supervision restored on every drive that had it
    assert not runner.idle and not rig.hardware.at_idle_rate
    assert [d.sync_period_us for d in rig.sim.drives] == [int(round(profile.period_s * 1e6))] * 3


def test_an_enable_from_idle_restores_sync_supervision_first(machine, profile):
    rig, loop, runner, spy = machine
    period_us = int(round(profile.period_s * 1e6))
    st = {"t_idle": None, "t_req": None, "t_hold": None, "enabled_1006": set()}

    def until():
        now = time.monotonic()
        if any(s is not S.SWITCH_ON_DISABLED for s in rig.sim.states()):
            st["enabled_1006"].add(tuple(d.sync_period_us for d in rig.sim.drives))
        if st["t_req"] is None:
            if runner.idle:
                st["t_idle"] = st["t_idle"] or now
                if now - st["t_idle"] > 0.5:  # a request arrives while idle (as a job's would)
                    loop.request_enable(runner.now)
                    st["t_req"] = now
            return False
        if loop.mode is Mode.HOLD and st["t_hold"] is None:
            st["t_hold"] = now
        return st["t_hold"] is not None or loop.mode is Mode.FAULT

    runner.run(until, max_s=10.0)
    assert loop.mode is Mode.HOLD, loop.fault
    assert st["t_hold"] - st["t_req"] < 0.5  # one idle period, the SDO writes and the enable walk
    assert st["enabled_1006"] == {(period_us,) * 3}  # no drive left SWITCH ON DISABLED without its SYNC watch
    assert not runner.idle and runner.stats.idle_entries == 1
    # holding: the runner stays at the full rate; disabled again, it goes back to idle
    t_dis = [None]

    def until2():
        if t_dis[0] is None and loop.mode is Mode.HOLD and time.monotonic() - st["t_hold"] > 0.3:
            loop.request_disable(runner.now)
            t_dis[0] = time.monotonic()
        return runner.stats.idle_entries == 2 or loop.mode is Mode.FAULT

    runner.run(until2, max_s=10.0)
    assert loop.mode is Mode.IDLE and loop.fault is None and runner.stats.idle_entries == 2
    for d in rig.sim.drives:
        assert not d.sync_lost and not d.hb_lost


def test_the_hal_refuses_an_enable_while_sync_supervision_is_off(machine):
    rig, loop, runner, spy = machine
    hw = rig.hardware
    for _ in range(3):
        hw.read(time.monotonic())
        hw.write(ZERO_COMMAND)
        time.sleep(0.001)
    assert hw.enter_idle_rate() and hw.at_idle_rate
    with pytest.raises(LifecycleError, match="idle rate"):
        hw.begin_enable()
    hw.leave_idle_rate()
    assert not hw.at_idle_rate
    assert [d.sync_period_us for d in rig.sim.drives] == [1000] * 3


def test_the_idle_rate_is_validated_against_the_heartbeat_and_the_stall_limit(profile, build):
    rig = build_rig(profile, build, lockstep=False)
    try:
        loop = ControlLoop(rig.hardware, profile)
        b = profile.bus  # the heartbeat may leave one idle period late: half the consumer's slack at most
        hb_ms = (b.heartbeat_timeout_factor - 1) * b.master_heartbeat_ms / 2
        assert rig.hardware.max_idle_period_s() == pytest.approx(hb_ms / 1000)
        with pytest.raises(ConfigError, match=rf"idle_rate_hz = 5: the idle period 200 ms exceeds what the drives' "
                                              rf"heartbeat consumer time leaves .* \({hb_ms:g} ms\): allowed >= "):
            Runner(loop, lockstep=False, idle_rate_hz=5)
        with pytest.raises(ConfigError, match=r"idle_rate_hz = 30: .*max_stall_s \(25 ms\): allowed >= 40 Hz"):
            Runner(loop, lockstep=False, idle_rate_hz=30)
        with pytest.raises(ConfigError, match=r"below the loop's rate \(1000 Hz\)"):
            Runner(loop, lockstep=False, idle_rate_hz=1000)
        assert Runner(loop, lockstep=False, idle_rate_hz=50).idle_rate_hz == 50
        assert Runner(loop, lockstep=False).idle_rate_hz == 0  # off unless asked
    finally:
        rig.close()


def test_lockstep_cycles_at_the_full_rate_whatever_the_idle_setting(profile, build):
    """The simulated clock advances only with the cycles: the idle rate does not apply."""
    rig = build_rig(profile, build, lockstep=True)
    try:
        loop = ControlLoop(rig.hardware, profile)
        runner = Runner(loop, lockstep=True, idle_rate_hz=50, idle_after_s=0.1)
        rig.hardware.configure()
        runner.run(lambda: loop.cycle >= 1000)
        assert not runner.idle and runner.stats.idle_cycles == 0 and not rig.hardware.at_idle_rate
        assert runner.now == pytest.approx(1.0)
    finally:
        rig.close()


def test_the_idle_rate_sdo_takes_turns_with_another_threads_transfer(machine):
    """A report's SDO from another thread holds the channel: the loop thread's idle-rate writes
    wait for it a cycle at a time (SYNC keeps going), never at the same time."""
    import threading

    rig, loop, runner, spy = machine
    hw = rig.hardware
    for _ in range(3):
        hw.read(time.monotonic())
        hw.write(ZERO_COMMAND)
        time.sleep(0.001)
    held = threading.Event()

    def report():
        with hw._sdo_lock:  # as drives_report() does around each transfer
            held.set()
            time.sleep(0.05)

    th = threading.Thread(target=report)
    th.start()
    held.wait(1.0)
    t0 = time.monotonic()
    assert hw.enter_idle_rate()
    th.join()
    assert time.monotonic() - t0 >= 0.045  # it waited for the other transfer
    sync = spy.gaps(pdo.SYNC_COB_ID, t0)
    assert sorted(sync)[len(sync) // 2] < 0.003  # meanwhile SYNC went on at the full rate
    assert [d.sync_period_us for d in rig.sim.drives] == [0, 0, 0]
    hw.leave_idle_rate()
    assert [d.sync_period_us for d in rig.sim.drives] == [1000] * 3
