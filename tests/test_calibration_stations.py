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
    assert msg.startswith(f"calibration path {traj.name}: 1 of 16 stations not sampled (the loop did not run across "
                          "their 0.040 s windows: 13 cycles missed, a stall of the host or of this process)"), msg
    assert "station 5 (" in msg and "identified from the 15 sampled (condition number 1.19e+04)" in msg, msg
    assert "the result will be marked not trusted" in msg, msg  # above the trusted 1e4 without station 5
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
    assert e.value.field == "samples.average_s", e.value.field
    assert "samples.average_s = 0.0035 s is shorter than the loop's period (0.004 s at control.rate_hz 250): " \
           "allowed 0.004 to 10 s" in str(e.value), str(e.value)


def test_rpmctl_check_refuses_the_same_sampling_window(setup, tmp_path, capsys):
    import json

    import yaml

    from rpmctl.cli import main

    f = tmp_path / "short.yaml"
    d = yaml.safe_load((DATA / "calibration_mini.yaml").read_text())
    d["samples"]["average_s"] = 0.002  # (the file format allows >= 0.001 s; the loop here runs at 250 Hz)
    f.write_text(yaml.safe_dump(d))
    rc = main(["check", "--profile", str(DATA / "profile-250hz.yaml"), str(f), "--json"])
    r = json.loads(capsys.readouterr().out)
    (entry,) = r["files"]
    assert rc == 2 and not entry["ok"] and entry["field"] == "samples.average_s" and entry["kind"] == "planning", r
    assert "allowed 0.004 to 10 s" in entry["error"], entry


class _Win:
    def __init__(self, t0, t1, target=(0.29, 0.25)):
        self.t0, self.t1, self.target = t0, t1, target


class _Plan:
    def __init__(self, windows):
        self.windows = windows
        self.name = "fake"


def _cycle(col, plan, times, missed_at=()):
    """The listener at loop times ``times`` (plan_t0 = 0); ``missed_at``: (time, cycles) the
    loop's missed count rises by, at that cycle."""
    from types import SimpleNamespace

    loop = SimpleNamespace(plan=plan, plan_t0=0.0, missed=0)
    rises = dict(missed_at)
    for t in times:
        loop.missed += rises.get(t, 0)
        col(loop, t, SimpleNamespace(position=(0.1, 0.2, 0.3)), None)
    col.finish_all(times[-1])


def test_a_station_without_a_reading_and_without_a_missed_cycle_fails_the_calibration(setup):
    """No cycle in a window and none missed (nothing the host did): the calibration fails, as
    before this round, naming the station."""
    from types import SimpleNamespace

    from rpmctl.calibration.collect import Collector

    prof, _, _ = setup
    plan = _Plan([_Win(0.010, 0.020), _Win(0.0305, 0.0308), _Win(0.040, 0.050)])
    col = Collector(plan, 1)
    _cycle(col, plan, [k * 0.004 for k in range(16)])  # every cycle ran: 0.0305-0.0308 holds none
    assert col.unsampled == [1] and col.stalled_over == []
    with pytest.raises(RpmctlError, match=r"station 1 \(.*had no cycle in its window"):
        jobs._unsampled_stations(SimpleNamespace(profile=prof, now=0.0), None, plan, col, 1)


def test_one_stall_over_several_stations_and_the_validation_half_rule(setup):
    from types import SimpleNamespace

    from rpmctl.calibration.collect import Collector

    prof, _, _ = setup
    eng = SimpleNamespace(profile=prof, now=0.0)
    wins = [_Win(0.010 + 0.02 * k, 0.018 + 0.02 * k) for k in range(6)]
    times = [k * 0.004 for k in range(36)]
    # one stall from 0.028 to 0.072 s (11 cycles): stations 1 and 2 jumped over
    stalled = [t for t in times if not 0.028 < t < 0.072]
    plan = _Plan(wins)
    col = Collector(plan, 1)
    _cycle(col, plan, stalled, missed_at=[(stalled[stalled.index(0.028) + 1], 10)])
    assert col.stalled_over == [1, 2] and list(col.skipped[[1, 2]]) == [10, 10], col.skipped
    msg = jobs._unsampled_stations(eng, None, plan, col, 1)
    assert msg.startswith("validation path fake: 2 of 6 stations not sampled (the loop did not run across "
                          "their 0.008 s windows: 10 cycles missed,"), msg
    assert "validated on the 4 sampled" in msg
    # a longer stall takes four of six: less than half left to validate with
    stalled = [t for t in times if not 0.028 < t < 0.112]
    col = Collector(plan, 1)
    _cycle(col, plan, stalled, missed_at=[(stalled[stalled.index(0.028) + 1], 20)])
    assert col.stalled_over == [1, 2, 3, 4]
    with pytest.raises(RpmctlError, match="2 left to validate with"):
        jobs._unsampled_stations(eng, None, plan, col, 1)
