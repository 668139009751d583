"""The runner's GIL courtesy window for helper threads (rpmctl.runner.loop_is_quiet)."""

import time

from rpmctl import runner as R
from rpmctl.runner import Runner, loop_is_quiet


class _Loop:
    period = 2e-3

    def __init__(self):
        self.seen = []

    def step(self, now, lateness=0.0, missed=0):
        self.seen.append(R._QUIET_UNTIL_NS[0])


def test_quiet_while_sleeping_busy_while_stepping_free_after_the_run():
    loop = _Loop()
    slept = []

    def sleep(s):
        # (the runner sleeps only while its next deadline is ahead; a loaded machine may pause
        # this thread between that test and here, so "now" here can be past it)
        slept.append((R._QUIET_UNTIL_NS[0], r._next_ns, s))
        time.sleep(s)

    assert loop_is_quiet()  # no run: helpers are free
    r = Runner(loop, lockstep=False, realtime_setup=False, sleep=sleep)  # the real monotonic clock
    r.run(lambda: len(loop.seen) >= 5)
    assert loop.seen == [0] * 5  # stepping: keep off the GIL
    assert slept and all(until == deadline and s > 0 for until, deadline, s in slept), slept  # sleeping: quiet until the next deadline
    assert R._QUIET_UNTIL_NS[0] is None and loop_is_quiet()
    r.finish()


def test_lockstep_and_fake_clocks_publish_nothing():
    loop = _Loop()
    Runner(loop, lockstep=True).run(lambda: len(loop.seen) >= 3)
    t = [0]

    def clock():
        return t[0]

    def sleep(s):
        t[0] += int(s * 1e9)

    Runner(loop, lockstep=False, realtime_setup=False, clock_ns=clock, sleep=sleep).run(lambda: len(loop.seen) >= 6)
    assert loop.seen == [None] * 6 and loop_is_quiet()


def test_pollers_wake_in_the_middle_of_a_cycle_period(monkeypatch):
    """off_cycle_delay: the first middle of a period at least the asked delay ahead, on the grid
    the running loop publishes (its next step and the period of its steps at the full rate);
    the asked delay itself when nothing cycles in real time or the step period published is 0
    (what the runner publishes at its idle rate: no torque, and a long period a poll would wait
    out).  The loop's compute follows each step's start, so a poll there keeps off its GIL."""
    now = [10_000_000_000]
    monkeypatch.setattr(R.time, "monotonic_ns", lambda: now[0])
    monkeypatch.setattr(R, "_QUIET_UNTIL_NS", [None])
    monkeypatch.setattr(R, "_STEP_NS", [0])
    assert R.off_cycle_delay(0.005) == 0.005  # no real-time loop
    R._QUIET_UNTIL_NS[0], R._STEP_NS[0] = now[0] + 300_000, 1_000_000  # 1 kHz, next step in 0.3 ms
    for asked, expect in ((0.005, 0.0058), (0.0, 0.0008), (0.0008, 0.0008), (0.00081, 0.0018), (0.2, 0.2008)):
        got = R.off_cycle_delay(asked)
        assert abs(got - expect) < 1e-9 and got >= asked, (asked, got, expect)
    R._QUIET_UNTIL_NS[0], R._STEP_NS[0] = now[0] + 3_000_000, 4_000_000  # 250 Hz, next step in 3 ms
    assert abs(R.off_cycle_delay(0.0) - 0.001) < 1e-9 and abs(R.off_cycle_delay(0.002) - 0.005) < 1e-9
    R._STEP_NS[0] = 0  # the idle rate: the asked delay
    assert R.off_cycle_delay(0.005) == 0.005
    R._STEP_NS[0] = 4_000_000
    R._QUIET_UNTIL_NS[0] = 0  # stepping now: the next step about a period away
    assert abs(R.off_cycle_delay(0.005) - 0.006) < 1e-9
    for asked in (0.0, 0.001, 0.0123, 0.25):  # always a middle: half a period off the grid
        R._QUIET_UNTIL_NS[0] = now[0] + 700_000
        at = now[0] + R.off_cycle_delay(asked) * 1e9
        assert abs(((at - R._QUIET_UNTIL_NS[0]) / 4_000_000) % 1.0 - 0.5) < 1e-6, (asked, at)


def test_the_simulated_drives_supervision_wakes_in_the_middle_of_a_sync_period():
    """The real-time simulator's supervision thread polls about every watchdog period, moved
    to the middle of the SYNC grid while SYNCs come (the master computes after each SYNC: in
    one process with it, that thread's GIL turn would land in the master's compute)."""
    from rpmctl_hal.sim.drives import watch_wait

    assert watch_wait(100.0, None, 0.001, 0.005) == 0.005  # no SYNC yet: the poll
    for now, last in ((100.0, 99.9996), (100.0, 99.99), (100.0, 99.0)):
        w = watch_wait(now, last, 0.001, 0.005)
        assert 0.005 <= w <= 0.006 + 1e-9, (now, last, w)
        assert abs(((now + w - last) / 0.001) % 1.0 - 0.5) < 1e-6, (now, last, w)
