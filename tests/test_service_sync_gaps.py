"""SYNC on the wire never pauses with torque on (issue 14): the daemon against the simulator
in its own process at 250 Hz; enable, two tracks, a calibrate, disable; a sniffer on the
same socketcand hub measures the gaps between SYNC frames while any drive is OPERATION
ENABLED.  The published figure (target <= 5 periods) comes from
``python -m benchmarks.sync_gaps``; this test bounds it with the slack a machine with both
cores busy needs, far below the 15-61 periods of the old pauses.

What the machine itself does is taken out: this VM's host sometimes does not run a vCPU
for tens of ms (kernel trace: a SCHED_FIFO 80 thread woken on an idle vCPU ran 16 ms later,
with nothing else running there; gaps of 16-28 periods came and went with the code of the
last round as with this one).  A SCHED_FIFO 99 canary per CPU (benchmarks.sync_gaps.CANARY)
records those stalls, and each gap is judged less the longest stall of one CPU inside it;
rpmctl's own pauses no canary sees.  Without SCHED_FIFO for the canaries every gap counts."""

from benchmarks.sync_gaps import measure

BOUND_PERIODS = 12  # the benchmark's target is 5; VM scheduling alone gives 4-6 here


def test_sync_never_pauses_with_torque_on_across_a_daemon_session(tmp_path):
    r = measure(tmp_path, slow_client=True, max_stall_s=0.2)
    assert r["jobs"]["enable"]["ok"] and r["jobs"]["enable"]["hold_mm"] == r["jobs"]["enable"]["position_mm"], r
    assert (r["jobs"]["track1"], r["jobs"]["track2"], r["jobs"]["calibrate"]) == ("completed",) * 3, r["jobs"]
    assert r["jobs"]["disable"]["state"] == "inactive" and r["daemon_fault"] is None, r
    assert r["sync_gaps_with_torque"] > 1000, r
    why = (f"largest gap {r['max_gap_periods']} periods, {r['max_unexplained_gap_periods']} less the machine's own "
           f"stalls {r['machine_stalls']} (worst unexplained at {r['unexplained_worst']}); {r}")
    assert r["max_unexplained_gap_periods"] <= BOUND_PERIODS, why
    assert r["p999_unexplained_periods"] <= 5, why
