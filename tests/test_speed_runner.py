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
