"""The idle rate (issue 17): a loop that is IDLE with every drive disabled cycles slowly; the
drives' SYNC supervision (0x1006) is off meanwhile and back before any enable; the heartbeat
stays within the drives' consumer time.  Real time on the in-process loopback with the
simulator on the wall clock (its SYNC watch and heartbeat consumer run on their own thread),
the path a real robot takes; the figures asserted leave room for a loaded machine."""

import math
import os
import time

import can
import pytest

from rpmctl.errors import ConfigError
from rpmctl import runner as R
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


_HOST: dict = {}  # the current test's canaries (benchmarks.sync_gaps.Canaries)


def host_explains(rig, d, lost: str, profile=None) -> bool:
    """Whether the host's own stalls of the vCPUs (the canaries, SCHED_FIFO 99 per CPU) explain
    drive ``d``'s lost watch: a stall at least as long as its SYNC window ("sync") or the
    heartbeat consumer time ("heartbeat").  The simulated drives run in this process on the
    wall clock: a stopped VM stops the master and them alike, and on resuming a drive finds the
    SYNC or heartbeat late as a real one under a frozen master would (its watch is the drives'
    own, as it must be).  Without canaries (SCHED_FIFO refused) nothing is explained."""
    c = _HOST.get("canaries")
    if c is None or not c.rt:
        return False
    if c.procs:
        c.close()  # (the stalls are reported when the canaries stop)
    longest = max((ms for ms, _ in c.stalls_between()), default=0.0)
    period = rig.hardware.config.period_s
    window = d.spec.sync_loss_periods * period if lost == "sync" else (
        profile.bus.master_heartbeat_ms * profile.bus.heartbeat_timeout_factor / 1000 if profile else math.inf)
    return longest >= window - period


def watch_kept(rig, d, profile=None) -> bool:
    """No lost SYNC or heartbeat (nor their EMCY), or one the host's stalls explain."""
    sync = d.sync_lost or 0x8700 in d.emcy_sent
    hb = d.hb_lost or 0x8130 in d.emcy_sent
    return (not sync or host_explains(rig, d, "sync", profile)) and (not hb or host_explains(rig, d, "heartbeat", profile))


@pytest.fixture
def machine(profile, build, no_gc_pauses):
    from benchmarks.sync_gaps import Canaries

    _HOST["canaries"] = canaries = Canaries()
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
    canaries.close()
    _HOST.clear()


def warm_up(hw, n: int = 3) -> None:
    """A few real-time cycles at zero torque (readings of all three drives in) before the test acts."""
    for _ in range(n):
        hw.read(time.monotonic())
        hw.write(ZERO_COMMAND)
        time.sleep(0.001)


def no_drive_faulted(rig, profile=None):
    for d in rig.sim.drives:
        assert watch_kept(rig, d, profile), (d.spec.node_id, d.fault_causes, d.emcy_sent, _stalls())
    if all(not (d.sync_lost or d.hb_lost) for d in rig.sim.drives):
        assert rig.sim.states() == (S.SWITCH_ON_DISABLED,) * 3


def _stalls():
    c = _HOST.get("canaries")
    return None if c is None else {cpu: [round((b - a) * 1e3, 1) for a, b in iv if b - a > 0.01] for cpu, iv in c.stalls.items()}


def test_a_long_idle_at_the_low_rate_keeps_the_drives_healthy(machine, profile):
    rig, loop, runner, spy = machine
    seen = {"idle_1006": set(), "t_idle": None}

    def until():
        if runner.idle:
            seen["t_idle"] = seen["t_idle"] or time.monotonic()
            seen.setdefault("missed_at_entry", runner.stats.missed)
            seen["missed_idle"] = runner.stats.missed - seen["missed_at_entry"]
            seen["idle_1006"].add(tuple(d.sync_period_us for d in rig.sim.drives))
            seen["idle_s_meanwhile"] = runner.idle_seconds()  # (the status's idle_s: the stretch going on counts)
        return seen["t_idle"] is not None and time.monotonic() - seen["t_idle"] > 1.5

    runner.run(until, max_s=10.0)
    t_idle, t_end = seen["t_idle"], time.monotonic()
    assert runner.stats.idle_entries == 1 and loop.mode is Mode.IDLE and loop.fault is None
    assert seen["idle_1006"] == {(0, 0, 0)}  # no drive watched SYNC while it came at 50 Hz
    assert 30 <= runner.stats.idle_cycles <= 80  # 1.5 s at 50 Hz
    assert seen["idle_s_meanwhile"] > 1.0 and runner.idle_seconds() == runner.stats.idle_s > 1.0, seen
    assert seen["missed_idle"] == 0  # a 20 ms cycle is not 19 missed ones (a late wake at idle neither)
    sync = spy.gaps(pdo.SYNC_COB_ID, t_idle + 0.1, t_end - 0.05)
    assert sorted(sync)[len(sync) // 2] > 0.015  # SYNC really came at 50 Hz: a 1 ms watch would have fired
    hb = spy.gaps(pdo.HEARTBEAT_BASE + profile.bus.master_node_id)
    consumer = profile.bus.master_heartbeat_ms * profile.bus.heartbeat_timeout_factor / 1000
    assert max(hb) < consumer, (max(hb), consumer)  # the master heartbeat within the drives' consumer time
    no_drive_faulted(rig, profile)
    # the run ended at the full rate again: SYNC supervision restored on every drive that had it
    assert not runner.idle and not rig.hardware.at_idle_rate
    assert [d.sync_period_us for d in rig.sim.drives] == [int(round(profile.period_s * 1e6))] * 3


def test_an_enable_from_idle_restores_sync_supervision_first(machine, profile):
    rig, loop, runner, spy = machine
    period_us = int(round(profile.period_s * 1e6))
    st = {"t_idle": None, "t_req": None, "t_hold": None, "enabled_1006": set()}
    # what the runner publishes for the process's pollers (runner.off_cycle_delay), as each cycle
    # ran: the step period at the full rate, 0 at the idle rate (a poll is not stretched to it)
    published = set()

    def until():
        published.add((runner.idle, R._STEP_NS[0]))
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
        published.add((runner.idle, R._STEP_NS[0]))
        if t_dis[0] is None and loop.mode is Mode.HOLD and time.monotonic() - st["t_hold"] > 0.3:
            loop.request_disable(runner.now)
            t_dis[0] = time.monotonic()
        return runner.stats.idle_entries == 2 or loop.mode is Mode.FAULT

    runner.run(until2, max_s=10.0)
    assert loop.mode is Mode.IDLE and loop.fault is None and runner.stats.idle_entries == 2
    assert published == {(False, int(round(profile.period_s * 1e9))), (True, 0)}, published
    for d in rig.sim.drives:
        assert not d.sync_lost and not d.hb_lost


def test_the_hal_refuses_an_enable_while_sync_supervision_is_off(machine):
    rig, loop, runner, spy = machine
    hw = rig.hardware
    warm_up(hw)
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
    warm_up(hw)
    held = threading.Event()
    released = []

    def report():
        with hw._sdo_lock:  # as drives_report() does around each transfer
            held.set()
            time.sleep(0.05)
            released.append(time.monotonic())  # (the lock goes right after)

    sdo_at = []  # when each idle-rate SDO began

    def timed(fn):
        def call(idx, sub, *a, **k):
            if idx == 0x1006:
                sdo_at.append(time.monotonic())
            return fn(idx, sub, *a, **k)
        return call

    for node in hw.nodes:
        node.sdo.download = timed(node.sdo.download)
    th = threading.Thread(target=report)
    th.start()
    assert held.wait(10.0), "the other thread never took the SDO channel"
    t0 = time.monotonic()
    assert hw.enter_idle_rate()
    th.join()
    # it waited for the other transfer: no idle-rate SDO began before that one had ended
    assert len(sdo_at) == 3 and min(sdo_at) >= released[0], ([t - released[0] for t in sdo_at], released)
    sync = spy.gaps(pdo.SYNC_COB_ID, t0)
    assert sorted(sync)[len(sync) // 2] < 0.003  # meanwhile SYNC went on at the full rate
    assert [d.sync_period_us for d in rig.sim.drives] == [0, 0, 0]
    hw.leave_idle_rate()
    assert [d.sync_period_us for d in rig.sim.drives] == [1000] * 3


# ------------------------------------------------------------------ review D1-D3 (requests from other threads, failed and slow SDOs)
def flaky_restore(hw, index, failures, delay_s=0.0):
    """The SDO client of drive ``index`` fails its next ``failures`` writes of a non-zero 0x1006
    (a restore), each after ``delay_s`` (a timeout: canopen waits, then gives up)."""
    from canopen.sdo import SdoCommunicationError

    node = hw.nodes[index]
    real = node.sdo.download
    left = [failures]

    def download(idx, sub, data, *a, **k):
        if idx == 0x1006 and data != b"\0\0\0\0" and left[0]:
            left[0] -= 1
            time.sleep(delay_s)
            raise SdoCommunicationError("No SDO response received")
        return real(idx, sub, data, *a, **k)

    node.sdo.download = download
    return left


def after_idle(runner, seconds, act, then):
    """An until() for ``runner.run``: once the runner has cycled at the idle rate for ``seconds``,
    ``act()`` once (a request, a frame: what arrives while idle); from then on ``then(now)``
    decides the end.  ``until.st["t_act"]``: when ``act`` ran (time.monotonic())."""
    st = {"t_idle": None, "t_act": None}

    def until():
        now = time.monotonic()
        if st["t_act"] is None:
            if runner.idle:
                st["t_idle"] = st["t_idle"] or now
                if now - st["t_idle"] > seconds:
                    st["t_act"] = now
                    act()
            return False
        return then(now)

    until.st = st
    return until


def assert_drives_kept_their_watch(rig, profile=None):
    """No drive lost SYNC or the master's heartbeat, nor sent the EMCY of either, unless a stall
    of the host as long as the drive's window explains it (host_explains)."""
    for d in rig.sim.drives:
        assert watch_kept(rig, d, profile), (d.spec.node_id, d.emcy_sent, _stalls())


def later(fn, s=0.005):
    """``fn`` from another thread ``s`` from now (as the daemon's socket thread would call)."""
    import threading

    t = threading.Timer(s, fn)
    t.start()
    return t


def test_an_enable_from_another_thread_during_the_idle_sleep_leaves_the_idle_rate_first(machine, profile):
    """The daemon's request lands while the runner sleeps through an idle period: the sleep ends,
    the runner restores 0x1006 before a cycle takes the request, and the drives enable (review D1:
    the next cycle took it at the idle rate and the HAL refused: a group fault)."""
    rig, loop, runner, spy = machine
    period_us = int(round(profile.period_s * 1e6))
    st = {"t_idle": None, "t_req": None, "idle_cycles": None, "t_hold": None}

    def request():
        st["idle_cycles"] = runner.stats.idle_cycles
        st["t_req"] = time.monotonic()
        loop.request_enable(runner.now)

    def until():
        now = time.monotonic()
        if st["t_idle"] is None and runner.idle:
            st["t_idle"] = now
        if st["t_idle"] is not None and now - st["t_idle"] > 0.3 and st.get("timer") is None:
            st["timer"] = later(request)  # 5 ms into the 20 ms idle sleep that follows this cycle
        if loop.mode is Mode.HOLD and st["t_hold"] is None:
            st["t_hold"] = now
        return st["t_hold"] is not None or loop.mode is Mode.FAULT

    runner.run(until, max_s=10.0)
    st["timer"].join()
    assert loop.mode is Mode.HOLD and loop.fault is None, loop.fault
    assert rig.sim.states() == (S.OPERATION_ENABLED,) * 3
    assert [d.sync_period_us for d in rig.sim.drives] == [period_us] * 3  # read back from the simulated drives
    assert not rig.hardware.at_idle_rate and not runner.idle
    # the sleep ended at the request: no further idle cycle (one if the request came during a step)
    assert runner.stats.idle_cycles - st["idle_cycles"] <= 1
    assert st["t_hold"] - st["t_req"] < 0.5
    for d in rig.sim.drives:
        assert not d.sync_lost and not d.hb_lost and not {0x8700, 0x8130} & set(d.emcy_sent), d.spec.node_id


def test_a_failed_restore_is_tried_again_at_the_next_enable(machine, profile):
    """Review D2: one SDO failure while restoring 0x1006 faults the enable (no drive enabled
    without its SYNC watch); after the reset the next enable restores it and enables.  Also an
    idle stretch between the two: the idle rate is entered again on the drives still watching."""
    rig, loop, runner, spy = machine
    hw = rig.hardware
    period_us = int(round(profile.period_s * 1e6))
    left = flaky_restore(hw, 1, failures=2)  # node 2's next two restores fail
    st = {"phase": "idle", "t": None, "log": []}

    def until():
        now, p = time.monotonic(), st["phase"]
        if p in ("idle", "idle2") and runner.idle:
            if st["t"] is None:
                st["t"] = now
                st["log"].append((p, tuple(d.sync_period_us for d in rig.sim.drives)))
            elif now - st["t"] > 0.3 and "timer" not in st:
                st["timer"] = later(lambda: loop.request_enable(runner.now))
        elif p in ("idle", "idle2") and loop.mode is Mode.FAULT:
            st["timer"].join()
            del st["timer"]
            st["log"].append((p, loop.fault.reason, "node 2: restoring 0x1006" in loop.fault.detail, hw.at_idle_rate, tuple(d.sync_period_us for d in rig.sim.drives)))
            loop.request_reset(runner.now)
            st["phase"], st["t"] = ("reset", None) if p == "idle" else ("reset2", None)
        elif p == "reset" and loop.mode is Mode.IDLE and loop.not_ready is None:
            st["phase"] = "idle2"  # wait for the idle rate again
        elif p == "reset2" and loop.mode is Mode.IDLE and loop.not_ready is None:
            assert not runner.idle and hw.at_idle_rate  # at the full rate, node 2 still without its watch
            loop.request_enable(runner.now)  # at once: the restore is tried before the enable is taken
            st["phase"] = "enable"
        elif p == "enable" and loop.mode in (Mode.HOLD, Mode.FAULT):
            return True
        return False

    runner.run(until, max_s=15.0)
    assert loop.mode is Mode.HOLD and loop.fault is None, (loop.fault, st["log"])
    assert left[0] == 0
    off = (0, 0, 0)
    assert st["log"] == [
        ("idle", off),
        ("idle", "idle_rate", True, True, (period_us, 0, period_us)),
        ("idle2", off),  # the idle rate entered again: nodes 1 and 3 cleared, node 2 still 0
        ("idle2", "idle_rate", True, True, (period_us, 0, period_us)),
    ]
    assert [d.sync_period_us for d in rig.sim.drives] == [period_us] * 3
    assert rig.sim.states() == (S.OPERATION_ENABLED,) * 3 and not hw.at_idle_rate
    for d in rig.sim.drives:
        assert not d.sync_lost and not d.hb_lost and not {0x8700, 0x8130} & set(d.emcy_sent), d.spec.node_id


def test_a_restore_sdo_that_times_out_stops_neither_sync_nor_the_heartbeat(machine, profile):
    """Review D3 (scenario A): node 2 answers its restore write only after canopen's timeout.
    The SDOs run beside the cycle: SYNC and the master heartbeat keep going, node 1 (restored
    just before) sees its SYNC, no drive reports a communication error; the enable faults
    cleanly (idle_rate) and the next one succeeds."""
    rig, loop, runner, spy = machine
    hw = rig.hardware
    period_us = int(round(profile.period_s * 1e6))
    flaky_restore(hw, 1, failures=1, delay_s=0.6)
    st = {"t_fault": None}

    def then(now):
        if st["t_fault"] is None:
            if loop.mode is Mode.FAULT:
                st["t_fault"] = now
                loop.request_reset(runner.now)
            return False
        if loop.mode is Mode.IDLE and loop.not_ready is None and not loop.enable_pending and "again" not in st:
            st["again"] = now
            loop.request_enable(runner.now)
        return loop.mode is Mode.HOLD or (loop.mode is Mode.FAULT and "again" in st)

    until = after_idle(runner, 0.3, lambda: loop.request_enable(runner.now), then)
    runner.run(until, max_s=15.0)
    st["t_req"] = until.st["t_act"]
    assert loop.mode is Mode.HOLD, loop.fault
    assert st["t_fault"] - st["t_req"] > 0.55  # it waited for the slow drive
    sync = spy.gaps(pdo.SYNC_COB_ID, st["t_req"] + 0.01, st["t_fault"] - 0.01)
    assert len(sync) > 200 and sorted(sync)[len(sync) // 2] < 0.003  # SYNC at the full rate meanwhile
    hb = spy.gaps(pdo.HEARTBEAT_BASE + profile.bus.master_node_id, st["t_req"] - 0.2, st["t_fault"] + 0.2)
    consumer = profile.bus.master_heartbeat_ms * profile.bus.heartbeat_timeout_factor / 1000
    assert max(hb) < consumer
    assert_drives_kept_their_watch(rig, profile)
    assert [d.sync_period_us for d in rig.sim.drives] == [period_us] * 3


def test_a_drive_that_reboots_is_a_drive_fault_and_gets_no_restore(machine):
    """Review R5: a boot-up message after commissioning (here an NMT reset from another node, as
    a power glitch would give) is a DRIVE_FAULT in every state, the HAL refuses an enable and
    leave_idle_rate() does not write 0x1006 to the drive at its defaults."""
    rig, loop, runner, spy = machine
    hw = rig.hardware
    other = rig.sim.network.bus._hub.bus(channel="other")
    until = None

    def then(now):
        return loop.mode is Mode.FAULT or now - until.st["t_act"] > 2.0

    until = after_idle(runner, 0.3, lambda: other.send(
        can.Message(arbitration_id=0, data=bytes([0x81, 2]), is_extended_id=False)), then)

    try:
        runner.run(until, max_s=10.0)
        assert loop.mode is Mode.FAULT and loop.fault.reason == "drive_fault", loop.fault
        assert "node 2" in loop.fault.detail and "rebooted" in loop.fault.detail
        assert not runner.idle and hw.at_idle_rate  # nodes 1 and 3 restored, node 2 left as it booted
        assert [d.sync_period_us for d in rig.sim.drives] == [1000, 0, 1000]
        with pytest.raises(LifecycleError, match="rebooted"):
            hw.begin_enable()
        # a fault reset does not hide it: the next cycles report it again
        loop.request_reset(runner.now)
        runner.run(lambda: loop.mode is not Mode.RESETTING and not loop._req_reset and loop.cycle > 0, max_s=3.0)
        runner.run(lambda: loop.mode is Mode.FAULT, max_s=3.0)
        assert loop.mode is Mode.FAULT and "rebooted" in loop.fault.detail
    finally:
        other.shutdown()


def test_the_events_of_the_idle_rate_cycles_reach_the_loop(machine):
    """Review R4: the HAL cycles by itself while the idle-rate SDOs go; an event read then (a
    heartbeat loss, an EMCY warning) is kept for the loop's next read, once."""
    from rpmctl_hal.types import HalEvent, HalEventKind

    rig, loop, runner, spy = machine
    hw = rig.hardware
    warm_up(hw)
    ev = HalEvent(HalEventKind.DRIVE_WARNING, 3, 0x4210, "temperature (test)", "warning")

    def task():  # as an EMCY callback would queue it while the SDOs go
        hw._events.append(ev)
        time.sleep(0.005)  # a few cycles read it meanwhile

    assert hw._cycle_with_tasks([task, lambda: None])
    assert list(hw.read(time.monotonic()).events).count(ev) == 1
    hw.write(ZERO_COMMAND)
    assert ev not in hw.read(time.monotonic() + 0.001).events


def test_drives_that_answer_sdo_slowly_keep_their_sync_watch_through_enter_and_leave(machine, profile):
    """Review D3 (scenario B), scaled to this build's 50 ms SYNC window: every drive answers each
    0x1006 SDO (write and read-back) 80 ms late.  The SDOs go beside the cycle, so a drive that
    watches SYNC (before the clear, right after its restore) never misses its window."""
    rig, loop, runner, spy = machine
    hw = rig.hardware
    period_us = int(round(profile.period_s * 1e6))
    window_s = min(d.spec.sync_loss_periods for d in rig.sim.drives) * profile.period_s
    delay_s = 0.08
    assert delay_s > window_s  # one SDO on the loop thread would have stopped SYNC for longer than the window
    for node in hw.nodes:
        def slow(fn):
            def call(idx, sub, *a, **k):
                if idx == 0x1006:
                    time.sleep(delay_s)
                return fn(idx, sub, *a, **k)
            return call
        node.sdo.download, node.sdo.upload = slow(node.sdo.download), slow(node.sdo.upload)
    until = after_idle(runner, 0.3, lambda: later(lambda: loop.request_enable(runner.now)),
                       lambda now: loop.mode in (Mode.HOLD, Mode.FAULT))
    runner.run(until, max_s=15.0)
    assert loop.mode is Mode.HOLD, loop.fault
    assert runner.stats.idle_entries == 1
    assert [d.sync_period_us for d in rig.sim.drives] == [period_us] * 3
    assert_drives_kept_their_watch(rig, profile)


def test_loop_wake_runs_the_next_idle_cycle_at_once(machine):
    """Work handed to a listener (the daemon's engine posts its calls so) need not wait for the
    rest of the idle period: loop.wake() from another thread ends the idle sleep."""
    rig, loop, runner, spy = machine
    st = {"posted": None, "delays": [], "last_idle_step": None}

    def listener(lp, now, js, est):
        t = time.monotonic()
        if st["posted"] is not None:
            st["delays"].append(t - st["posted"])
            st["posted"] = None
        elif runner.idle and len(st["delays"]) < 7 and "timer" not in st:
            def post():
                st["posted"] = time.monotonic()
                loop.wake()
                st.pop("timer", None)
            st["timer"] = True  # before the timer starts: under load it may fire before later() returns
            later(post, 0.002)  # early in the 20 ms idle sleep that follows

    loop.listeners.append(listener)
    # the loop's thread as in service (SCHED_FIFO when permitted): the wake-up is then the
    # mechanism's, not the scheduler's under the machine's other load
    old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        limit = 0.008
    except (OSError, AttributeError):
        limit = 0.014
    try:
        runner.run(lambda: len(st["delays"]) >= 7 or loop.mode is Mode.FAULT, max_s=10.0)
    finally:
        os.sched_setscheduler(0, *old_policy)
    assert loop.mode is Mode.IDLE and runner.idle is False  # (the run ended: full rate again)
    assert len(st["delays"]) >= 7, st
    assert sorted(st["delays"])[3] < limit, st["delays"]  # not the ~18 ms left of the idle period


def test_a_refused_idle_rate_is_tried_again_less_and_less_often(machine, monkeypatch):
    """A drive that refuses 0x1006 writes (some do, in OPERATIONAL) makes the HAL log a warning at
    each try: 10 s, then twice as long each time (review nit)."""
    rig, loop, runner, spy = machine
    tries = []
    monkeypatch.setattr(rig.hardware, "enter_idle_rate", lambda: tries.append(runner.now) or False)
    monkeypatch.setattr(loop, "quiescent", lambda: True)
    for k in range(20000):  # 200 s of loop time
        runner.now = k * 0.01
        runner._idle_rate_step()
    gaps = [round(b - a) for a, b in zip(tries, tries[1:])]
    assert tries[0] == pytest.approx(0.2) and gaps == [10, 20, 40, 80] and not runner.idle


def test_the_bus_state_is_checked_every_100_ms_at_the_idle_rate_too(machine):
    """Review nit: every 100 cycles was 2 s at 50 Hz; at the idle rate it is every 5 cycles."""
    rig, loop, runner, spy = machine
    hw = rig.hardware
    warm_up(hw)
    assert hw._bus_every == 100
    assert hw.enter_idle_rate() and hw._bus_every == 5
    hw.leave_idle_rate()
    assert hw._bus_every == 100


def test_a_shutdown_with_slow_drives_keeps_the_heartbeat_until_each_consumer_is_off(machine, profile):
    """The goodbye (0x1006, then 0x1016 = 0 on each drive) goes beside the cycles in real time:
    drives answering each of those SDOs 100 ms late (3 x 100 ms > the 250 ms consumer time)
    still hear the master heartbeat until their consumer is off, and none reports 0x8130."""
    rig, loop, runner, spy = machine
    hw = rig.hardware
    for node in hw.nodes:
        def slow(fn):
            def call(idx, sub, *a, **k):
                if idx in (0x1006, 0x1016):
                    time.sleep(0.1)
                return fn(idx, sub, *a, **k)
            return call
        node.sdo.download = slow(node.sdo.download)
    runner.run(lambda: loop.cycle >= 200, max_s=5.0)
    assert loop.mode is Mode.IDLE and loop.not_ready is None
    hw.shutdown()
    time.sleep(0.4)  # the drives' consumers would have fired by now
    for d in rig.sim.drives:
        assert d.consumer_time_s == 0 and d.sync_period_us == 0, d.spec.node_id
        assert watch_kept(rig, d, profile), (d.spec.node_id, d.emcy_sent, _stalls())


def test_a_lost_watch_is_the_hosts_only_with_a_stall_as_long_as_the_window(machine, profile):
    """host_explains: a drive's lost SYNC counts as the host's only after a stall of a vCPU as
    long as its window (less a period), its lost heartbeat only after one as long as the consumer
    time; without canaries, never."""
    from types import SimpleNamespace

    from benchmarks.sync_gaps import Canaries

    rig = machine[0]
    d = rig.sim.drives[0]
    window = d.spec.sync_loss_periods * profile.period_s
    consumer = profile.bus.master_heartbeat_ms * profile.bus.heartbeat_timeout_factor / 1000
    real = _HOST["canaries"]
    try:
        fake = Canaries.__new__(Canaries)
        fake.rt, fake.procs = True, []
        fake.stalls = {0: [(100.0, 100.0 + window)], 1: []}
        _HOST["canaries"] = fake
        assert host_explains(rig, d, "sync", profile) and not host_explains(rig, d, "heartbeat", profile)
        fake.stalls = {1: [(100.0, 100.0 + window - 2 * profile.period_s)]}
        assert not host_explains(rig, d, "sync", profile)
        fake.stalls = {1: [(100.0, 100.0 + consumer)]}
        assert host_explains(rig, d, "heartbeat", profile)
        fake.rt = False
        assert not host_explains(rig, d, "sync", profile)
        ok = SimpleNamespace(sync_lost=False, hb_lost=False, emcy_sent=[], spec=d.spec)
        lost = SimpleNamespace(sync_lost=True, hb_lost=False, emcy_sent=[0x8700], spec=d.spec)
        assert watch_kept(rig, ok, profile) and not watch_kept(rig, lost, profile)
    finally:
        _HOST["canaries"] = real
