"""SYNC on the wire never pauses with torque on (issue 14): the daemon against the simulator
in its own process at 250 Hz; enable, two tracks, a calibrate, disable; a sniffer on the
same socketcand hub measures the gaps between SYNC frames while any drive is OPERATION
ENABLED.  The published figure (target <= 5 periods) comes from
``python -m benchmarks.sync_gaps``; this test bounds it with the slack a machine with both
cores busy needs, far below the 15-61 periods of the old pauses.

What the VM's host does is taken out: it sometimes does not run a vCPU for tens of ms (a
kernel trace of a late SYNC: the SCHED_FIFO 80 loop thread woken on an idle vCPU ran 16 ms
later, nothing else running there).  A SCHED_FIFO 99 canary per CPU (benchmarks.sync_gaps.
CANARY) records such stalls, only those the guest's scheduler did not cause (RT throttling,
a kernel path, a higher priority: rpmctl's doing, they count), and a gap is judged less the
one stall that explains it (began by the SYNC's due time, ended just before it came): two
sessions of 34 had a ~100 ms host stall (26.7 and 26.4 periods raw, 1.8 and 2.4 left).  The
bound stays 12 periods, far below the old pauses: gaps of 44-49 ms that no canary explains
came in 2 of those 34 sessions (not understood yet: the daemon's, the simulator process's or
the guest's).  Without SCHED_FIFO for the canaries every gap counts."""

from benchmarks.sync_gaps import measure

BOUND_PERIODS = 12  # the benchmark's target is 5; unexplained gaps of 11-12.3 periods came in 2 of 34 sessions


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
