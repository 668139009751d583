"""SYNC on the wire never pauses with torque on (issue 14): the daemon against the simulator
in its own process at 250 Hz; enable, two tracks, a calibrate, disable; a sniffer on the
same socketcand hub measures the gaps between SYNC frames while any drive is OPERATION
ENABLED.  The published figure (target <= 5 periods) comes from
``python -m benchmarks.sync_gaps``; this test bounds it with the slack a machine with both
cores busy needs, far below the 15-61 periods of the old pauses.

What the VM's host does is taken out: it sometimes does not run a vCPU for tens of ms (kernel
traces of late SYNCs: the SCHED_FIFO 80 loop thread woken on an idle vCPU ran 16 ms later,
nothing else running there; vCPUs with a task "running" 20-33 ms and no event of any kind on
them, the armed timers included).  A SCHED_FIFO 99 canary per CPU (benchmarks.sync_gaps.
CANARY) records such stalls, only those the guest's scheduler did not cause (RT throttling,
a kernel path, a higher priority: rpmctl's doing, they count), and a gap is judged less the
time one CPU's stalls cover inside it, when one of them ended just before the SYNC came.
Over 40 sessions: 1.34-2.55 periods left in 35, 4.8-9.2 in 4, and 16.1 in one (a 64 ms gap
with the host's stalls recorded only in its last 20 ms: not explained).  The bound stays 12
periods, far below the old pauses.  Without SCHED_FIFO for the canaries every
gap counts."""

from benchmarks.sync_gaps import measure

BOUND_PERIODS = 12  # the benchmark's target is 5; 4.8-16.1 periods were left in 5 of 40 sessions


def test_sync_never_pauses_with_torque_on_across_a_daemon_session(tmp_path):
    r = measure(tmp_path, slow_client=True, max_stall_s=0.2)
    assert r["jobs"]["enable"]["ok"] and r["jobs"]["enable"]["hold_mm"] == r["jobs"]["enable"]["position_mm"], r
    assert (r["jobs"]["track1"], r["jobs"]["track2"], r["jobs"]["calibrate"]) == ("completed",) * 3, r["jobs"]
    assert r["jobs"]["disable"]["state"] == "inactive" and r["daemon_fault"] is None, r
    assert r["sync_gaps_with_torque"] > 1000, r
    why = (f"largest gap unexplained by the host's vCPU stalls {r['max_unexplained_gap_periods']} periods "
           f"({r['unexplained_worst']}); the largest raw gap {r['max_gap_periods']} periods, "
           f"{r['largest_gap_left_periods']} of it left; stalls {r['machine_stalls']}; {r}")
    assert r["max_unexplained_gap_periods"] <= BOUND_PERIODS, why
    assert r["p999_unexplained_periods"] <= 5, why


def test_a_gap_is_excused_only_by_the_host_stalls_that_held_the_sync_back():
    """benchmarks.sync_gaps.analyse on made-up frames at 250 Hz with a drive enabled: the part
    of a gap a CPU's stalls cover is taken out when one of them ended just before the SYNC came
    (wherever the first began: a loop late when the host took its vCPU keeps that lateness);
    a stall that ended long before the SYNC explains nothing; a gap without a stall counts whole."""
    from benchmarks.sync_gaps import Canaries, analyse

    p = 0.004
    enabled = (0x0027).to_bytes(2, "little") + bytes(6)  # statusword OPERATION ENABLED
    t, frames = 100.0, []

    def sync_at(when):
        frames.append((when, 0x181, enabled))
        frames.append((when + 1e-5, 0x080, b""))

    for k in range(100):
        sync_at(t + k * p)
    t = 100.0 + 99 * p
    gaps = {}
    for name, length in (("stalled", 0.045), ("fragments", 0.030), ("early", 0.040), ("none", 0.032)):
        t += length
        sync_at(t)
        gaps[name] = t + 1e-5
        for k in range(1, 50):
            sync_at(t + k * p)
        t += 49 * p
    c = Canaries.__new__(Canaries)
    c.rt, c.procs = True, []
    c.stalls = {
        0: [(gaps["stalled"] - 0.036, gaps["stalled"] - 0.0035)],  # began 9 ms into the gap, ended 3.5 ms before
        1: [(gaps["fragments"] - 0.026, gaps["fragments"] - 0.016), (gaps["fragments"] - 0.015, gaps["fragments"] - 0.002),
            (gaps["early"] - 0.038, gaps["early"] - 0.020)],  # ended 20 ms (5 periods) before its SYNC
    }
    length = {"stalled": 0.045, "fragments": 0.030, "early": 0.040, "none": 0.032}
    rest = {name: (length[name] - c.excused(end - length[name], end, p)) / p for name, end in gaps.items()}
    assert abs(rest["stalled"] - (0.045 - 0.0325) / p) < 0.01, rest  # 9 ms before + 3.5 ms after it
    assert abs(rest["fragments"] - (0.030 - 0.023) / p) < 0.01, rest  # both fragments of CPU 1 taken out
    assert abs(rest["early"] - 0.040 / p) < 0.01, rest
    assert abs(rest["none"] - 0.032 / p) < 0.01, rest
    r = analyse(frames, p, canaries=c)
    assert r["max_unexplained_gap_periods"] == round(0.040 / p, 2), r  # the early stall's gap, whole
    assert r["unexplained_worst"]["raw_periods"] == 10.0 and r["max_gap_periods"] == round(0.045 / p, 2), r
