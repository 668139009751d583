"""A calibration station whose sampling window no cycle of the loop ran in (a host stall
longer than the window, in real time) is left out with a warning, and the calibration goes
on from the rest while they still identify the parameters; when they no longer do, it fails
naming the stations.  The stall is the runner's own injected loop_stall, in lockstep: the
loop's clock jumps over the window, as a real-time loop skips the cycles it missed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rpmctl import config as C
from rpmctl import jobs
from rpmctl.calibration.collect import write_csv
from rpmctl.calibration.run import read_readings
from rpmctl.errors import RpmctlError
from rpmctl.logs import open_log

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def setup():
    prof = C.load_profile(DATA / "profile-250hz.yaml")
    # the stall must not be the loop's own stall fault: here it is the host's, longer than a window
    prof = prof.model_copy(update={"limits": prof.limits.model_copy(update={"max_stall_s": 0.5})})
    return prof, C.load_trajectory(DATA / "calibration_mini.yaml"), C.load_trajectory(DATA / "validation_mini.yaml")


def _collect(prof, traj, val, log, faults=()):
    """The two paths' readings, the plans' start on the loop's clock, the log's events."""
    s = jobs.open_standalone("calibrate", prof, None, output=log, faults=faults)
    starts: dict = {}
    s.engine.loop.listeners.append(lambda loop, now, js, est: loop.plan is not None and loop.plan_t0 is not None
                                   and starts.setdefault(loop.plan.name, (loop.plan_t0, loop.plan)))
    try:
        col = jobs.calibrate_collect_job(s.engine, traj, val, s.recorder)
    finally:
        s.close()
    with open_log(log) as lg:
        events = [m["message"] for m in lg.messages("/events")]
    return col, starts, events


def _stations(traj, n):
    return traj.model_copy(update={"path": traj.path.model_copy(update={"count": n}),
                                   "samples": traj.samples.model_copy(update={"count": n})})


def test_a_station_the_loop_missed_is_left_out_with_a_warning(setup, tmp_path):
    prof, traj, val = setup
    traj = _stations(traj, 16)
    full, starts, _ = _collect(prof, traj, val, tmp_path / "full.mcap")
    assert full.outcome.kind == "completed" and full.warnings == [] and len(full.cal[0]) == 16
    t0, plan = starts[traj.name]
    w = plan.windows[5]
    # a stall from just before station 5's window to past its end (the window is 40 ms)
    spec = f"loop_stall@{t0 + w.t0 - 0.006:.6f}s:value={w.t1 - w.t0 + 0.012:.6f}"
    col, _, events = _collect(prof, traj, val, tmp_path / "stalled.mcap", faults=(spec,))
    assert col.outcome.kind == "completed", col.outcome
    q, sd, n, targets, index = col.cal
    assert list(index) == [k for k in range(16) if k != 5] and len(q) == 15 and np.all(n > 0), (index, n)
    assert np.all(np.isfinite(q)) and np.allclose(targets, [x.target for k, x in enumerate(plan.windows) if k != 5])
    # the other stations' readings are the undisturbed run's (lockstep: the same cycles) up to the stall
    assert np.array_equal(q[:5], full.cal[0][:5])
    (msg,) = col.warnings
    assert msg.startswith(f"calibration path {traj.name}: 1 of 16 stations not sampled (the loop missed 13 cycles "
                          "across their 0.040 s windows: a stall of the host)") and "station 5 (" in msg, msg
    assert "identified from the 15 sampled (condition number" in msg, msg
    assert msg in events  # the log says it, as the journal does
    assert len(col.val[0]) == len(full.val[0])  # the validation path is whole
    # the readings file keeps each station's number; identify reads it back without the missed one
    csv = tmp_path / "r.csv"
    write_csv(csv, [(0, *col.cal), (1, *col.val)])
    rows = csv.read_text().splitlines()
    assert [r.split(",")[1] for r in rows[1:16]] == [str(k) for k in index]
    sets = read_readings(csv)
    assert sets[0].shape == q.shape and np.allclose(sets[0], q, rtol=1e-11, atol=0)  # (12 significant digits)


def test_too_few_stations_left_fail_the_calibration_naming_them(setup, tmp_path):
    """Twelve stations, one missed: eleven cannot identify twelve parameters (the mini path
    has no station to spare)."""
    prof, traj, val = setup
    small = traj
    col, starts, _ = _collect(prof, small, val, tmp_path / "a.mcap")
    t0, plan = starts[small.name]
    if len(plan.windows) != 12:
        pytest.skip(f"the mini grid has {len(plan.windows)} stations")
    w = plan.windows[0]
    spec = f"loop_stall@{t0 + w.t0 - 0.006:.6f}s:value={w.t1 - w.t0 + 0.012:.6f}"
    with pytest.raises(RpmctlError) as e:
        _collect(prof, small, val, tmp_path / "b.mcap", faults=(spec,))
    msg = str(e.value)
    assert "1 of 12 stations not sampled" in msg and "station 0 (" in msg, msg
    assert "the 11 sampled cannot identify the 12 parameters" in msg and "at least 12 stations" in msg, msg


def test_the_report_names_the_stations_left_out(setup, tmp_path):
    """identify_and_write: the report's warnings carry what the collection left out."""
    from rpmctl.calibration.identify import DESettings

    prof, traj, val = setup
    traj = _stations(traj, 16)
    full, starts, _ = _collect(prof, traj, val, tmp_path / "full.mcap")
    t0, plan = starts[traj.name]
    w = plan.windows[9]
    col, _, _ = _collect(prof, traj, val, tmp_path / "stalled.mcap",
                         faults=(f"loop_stall@{t0 + w.t0 - 0.006:.6f}s:value={w.t1 - w.t0 + 0.012:.6f}",))
    report = jobs.identify_and_write(col, prof, None, "mean_length", DESettings(maxiter=5), tmp_path / "cal.yaml", None)
    assert report["samples"] == 15 and col.warnings[0] in report["warnings"], report["warnings"]
    assert "station 9 (" in col.warnings[0]


def test_a_sampling_window_shorter_than_a_cycle_is_refused_before_motion(setup, tmp_path):
    """average_s below the loop's period could hold no reading by itself (no stall): refused
    before any drive is enabled, naming the field and the allowed range."""
    from rpmctl.errors import PlanningError

    prof, traj, val = setup
    short = traj.model_copy(update={"samples": traj.samples.model_copy(update={"average_s": 0.0035})})
    s = jobs.open_standalone("calibrate", prof, None, output=tmp_path / "c.mcap")
    try:
        with pytest.raises(PlanningError) as e:
            jobs.calibrate_collect_job(s.engine, short, val, s.recorder)
        assert s.engine.loop.cycle == 0 or s.engine.loop.mode.name in ("IDLE",), s.engine.loop.mode
    finally:
        s.close()
    assert e.value.field == "samples.average_s" and "0.0035 s is shorter than the loop's period (0.004 s)" in str(e.value)
    assert "allowed 0.004 to 10 s" in str(e.value), str(e.value)
