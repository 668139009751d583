"""The one job runner: outcomes, exit codes, drives_after and null figures (issues 13 and
17), the same for the standalone commands and the daemon; lockstep, deterministic."""

import json
from pathlib import Path

import pytest

from rpmctl import config as C
from rpmctl import jobs
from rpmctl.cli import main

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"


@pytest.fixture(scope="module")
def p250():
    return C.load_profile(DATA / "profile-250hz.yaml")


def test_a_sampled_trajectory_reports_its_tracking_errors(p250, tmp_path):
    res = jobs.track(p250, None, C.load_trajectory(DATA / "validation_mini.yaml"), output=tmp_path / "v.mcap")
    s = res.summary
    assert s["outcome"] == "completed" and jobs.exit_code(s) == 0
    assert s["path_cycles"] > 100
    assert 0.0 < max(s["max_error_mm"]) < 20 and 0.0 < max(s["true_max_error_mm"]) < 20


def test_a_fault_is_the_outcome_with_the_drives_after(p250, tmp_path):
    res = jobs.track(p250, None, C.load_trajectory("line"), output=tmp_path / "f.mcap",
                     faults=("drive_fault@120:node=2,code=0x2310",))
    s = res.summary
    assert s["outcome"] == "faulted (drive_fault)" and jobs.exit_code(s) == 1
    by_node = {d["node_id"]: d for d in s["drives_after"]}
    assert "0x2310" in by_node[2]["emcy"] and by_node[1]["emcy"] == []
    assert all(isinstance(c, str) and c.startswith("0x") for d in s["drives_after"] for c in d["emcy"])


def test_a_stop_during_the_approach_has_no_figures(p250, tmp_path):
    stop = jobs.StopFlag()
    res = jobs.track(p250, None, C.load_trajectory("line"), output=tmp_path / "s.mcap",
                     progress=lambda now: stop.set("signal"), stop=stop)
    s = res.summary
    assert s["outcome"] == "stopped (signal)" and jobs.exit_code(s) == 130
    assert s["path_cycles"] == 0 and s["max_error_mm"] is None and s["rms_error_mm"] is None
    assert s["true_max_error_mm"] is None and s["fault"] is None


def test_track_json_carries_outcome_and_drives_after(capsys, tmp_path):
    rc = main(["track", "line", "--profile", str(DATA / "profile-250hz.yaml"), "--standalone", "--json",
               "--no-progress", "--output", str(tmp_path / "t.mcap")])
    s = json.loads(capsys.readouterr().out)
    assert rc == 0 and s["outcome"] == "completed"
    assert [d["state"] for d in s["drives_after"]] == ["SWITCH ON DISABLED"] * 3
    rc = main(["track", "line", "--profile", str(DATA / "profile-250hz.yaml"), "--standalone", "--json",
               "--no-progress", "--output", str(tmp_path / "f.mcap"), "--fault", "drive_fault@60:node=3,code=0x2310"])
    s = json.loads(capsys.readouterr().out)
    assert rc == 1 and s["outcome"] == "faulted (drive_fault)", s["outcome"]
    assert s["path_cycles"] == 0 and s["max_error_mm"] is None  # faulted in the approach: no path figures


def test_the_enable_test_runs_through_the_loop(capsys):
    rc = main(["drives", "--enable-test", "--json", "--profile", str(DATA / "profile-250hz.yaml")])
    r = json.loads(capsys.readouterr().out)
    t = r["enable_test"]
    assert rc == 0 and t["ok"] and t["outcome"] == "completed", t
    assert t["steps"][0]["states"] == ["OPERATION ENABLED"] * 3
    assert t["steps"][1]["cycles"] >= 240 and t["steps"][1]["stale_tpdos"] == 0


def test_the_log_records_the_plan(p250, tmp_path):
    from rpmctl.logs import LogFile

    res = jobs.track(p250, None, C.load_trajectory("line"), output=tmp_path / "p.mcap")
    md = LogFile(res.log).metadata["plan"]
    phases = md["phases"].split(",")
    assert phases[0] == "approach" and phases[-1] == "final"
    assert [phases[int(i)] for i in md["path_phases"].split(",")] == [p for p in phases if p.startswith("path")]
    assert float(md["duration_s"]) == pytest.approx(res.summary["duration_s"], abs=1e-3)


def test_a_fault_scheduled_after_the_run_is_refused_before_motion(capsys, tmp_path):
    """``--fault drive_fault@99999`` would never fire on a 3 s line: exit 2 naming --fault,
    and no drive was enabled (nothing moved)."""
    rc = main(["track", "line", "--profile", str(DATA / "profile-250hz.yaml"), "--standalone", "--json",
               "--no-progress", "--output", str(tmp_path / "late.mcap"), "--fault", "drive_fault@99999:node=2"])
    err = json.loads(capsys.readouterr().out)
    assert rc == 2 and err["field"] == "--fault", err
    assert "cycle 99999 is after the run's planned end" in err["error"] and "would never fire" in err["error"]
    from rpmctl.logs import open_log

    with open_log(tmp_path / "late.mcap") as lf:
        events = [m["message"] for m in lf.messages("/events")]
    assert events and not any("enabl" in e.lower() for e in events), events


def test_an_injected_fault_that_trips_nothing_is_reported(p250, tmp_path):
    res = jobs.track(p250, None, C.load_trajectory("line"), output=tmp_path / "cap.mcap",
                     faults=("torque_limit@1.0s:value=2500",))
    s = res.summary
    assert s["outcome"] == "completed" and jobs.exit_code(s) == 0
    (inj,) = s["injected_faults"]
    assert inj["spec"] == "torque_limit@1.0s:value=2500" and inj["side"] == "simulator"
    assert inj["fired_cycle"] == pytest.approx(250, abs=2)  # 1.0 s at 250 Hz
    assert any("fired at cycle" in w and "tripped nothing" in w for w in s["warnings"]), s["warnings"]


def test_host_side_faults_report_their_cycle_and_the_missed_warning_counts_the_printed_cycles(p250, tmp_path):
    """A loop_stall (the runner's) reports the cycle it delayed, as the simulator's faults do, and
    one that tripped nothing is a warning; the missed-cycle warning is over the whole run's cycles,
    the ones printed beside it (it was over the job's window, and stayed silent at 1.2 %)."""
    res = jobs.track(p250, None, C.load_trajectory("line"), output=tmp_path / "st.mcap",
                     faults=("loop_stall@2:value=0.04", "send_error@1500"))
    s = res.summary
    assert s["outcome"] == "completed", s
    stall, never = s["injected_faults"]
    assert stall == {"spec": "loop_stall@2:value=0.04", "side": "host", "fired_cycle": 3}, stall
    assert never == {"spec": "send_error@1500", "side": "host", "fired_cycle": None}, never
    assert any(w.startswith("injected fault loop_stall@2:value=0.04 fired at cycle 3 and tripped nothing")
               for w in s["warnings"]), s["warnings"]
    assert any("send_error@1500 never fired" in w for w in s["warnings"]), s["warnings"]
    pct = 100.0 * s["missed_cycles"] / (s["cycles"] + s["missed_cycles"])
    assert s["missed_cycles"] == 10 and pct > jobs.MISSED_TARGET_PCT, s  # 40 ms at 250 Hz
    assert f"the loop: 10 missed cycles ({pct:.2f} %) is above the 0.5 % target" in s["warnings"], s["warnings"]


def test_real_time_stamps_and_fault_times_share_the_logs_clock(p250, tmp_path):
    """In real time the loop's clock starts when the log opens; the start-up before the first
    cycle (commissioning, 0.2-0.6 s, more on a busy host) is stamped when it happened, a drive
    fault "@2.5s" fires at the cycle the log stamps 2.5 s (the simulated time starts at the first
    SYNC: it fired 0.55 s late on the log's axis), and the speed counts only the cycles' own time
    (1.05 with the start-up in it)."""
    from rpmctl.logs import open_log

    res = jobs.track(p250, None, C.load_trajectory("line"), output=tmp_path / "rt.mcap", lockstep=False,
                     faults=("drive_fault@2.5s:node=2",))
    s = res.summary
    (inj,) = s["injected_faults"]
    assert inj["fired_cycle"] is not None, s
    with open_log(tmp_path / "rt.mcap") as lf:
        start = lf.start_ns
        ev = [((m["timestamp"]["sec"] * 1_000_000_000 + m["timestamp"]["nsec"] - start) * 1e-9, m["message"])
              for m in lf.messages("/events")]
        at = {d["cycle"]: d["t"] for d in lf.decoded("/loop")}
    configured = next(t for t, m in ev if m.startswith("hardware configured"))
    assert configured > 0.0, ev  # (it was stamped 0.000 whatever commissioning took)
    # the cycle whose SYNC found the fault due: its slot within its lateness before 2.5 s, or a period after
    assert 2.5 - 0.05 <= at[inj["fired_cycle"]] <= 2.5 + 0.004 + 1e-9, (inj, at.get(inj["fired_cycle"]), ev)
    if s["outcome"] == "faulted (drive_fault)":  # (the drive was enabled by then: the loop saw it fault)
        fault = next(t for t, m in ev if m.startswith("FAULT drive_fault"))
        assert 2.5 - 0.05 <= fault <= 2.5 + 0.2, ev
    assert 0.9 <= s["loop"]["speed_x_realtime"] <= 1.02, s["loop"]
    # /joint_state records the SYNC's sample time the estimator differences: a real-time log
    # replays to the bit (it differed by up to 0.97 N*m)
    from rpmctl.replay import replay

    r = replay(tmp_path / "rt.mcap").summary
    assert r["identical"] and r["commands_compared"] > 10 and not r["began_holding"], r


def test_the_terminal_bar_spans_each_plan_it_follows(p250, tmp_path):
    """The track bar was made with a total of 1 s (100 % after the first second); it now takes
    each plan's length and start from jobs.follow and ends near its end."""
    import io

    from tqdm import tqdm

    from rpmctl.commands import _PlanProgress

    bar = tqdm(total=1.0, file=io.StringIO())
    seen = []
    prog = _PlanProgress(bar, "track")
    begin = prog.begin_plan
    prog.begin_plan = lambda name, d, t0: (seen.append((name, d, t0)), begin(name, d, t0))
    res = jobs.track(p250, None, C.load_trajectory("line"), output=tmp_path / "bar.mcap", progress=prog)
    assert res.summary["outcome"] == "completed"
    ((name, duration, t0),) = seen
    assert name == "paper-line" and duration == pytest.approx(res.summary["duration_s"], abs=1e-3) and t0 > 0
    assert bar.total == pytest.approx(duration, abs=0.01) and bar.n > 0.8 * duration, (bar.n, bar.total)


def _readings(n):
    from rpmctl import kinematics as K
    from rpmctl.calibration.paths import grid_points

    return (K.inverse(K.TABLE_I, grid_points(K.NOMINAL, (0.04, 0.5), (0.02, 0.48), n, 0.3)),
            K.inverse(K.TABLE_I, K.circle_points([0.2165, 0.25], 0.07, 20)))


def test_the_identification_worker_ignores_ctrl_c_and_an_interrupted_job_kills_it(profile):
    """A Ctrl-C at the terminal reaches the worker's process group too: the parent turns it into
    a ramped stop, so the worker ignores it (it used to die with a traceback in the middle of the
    stop); an interrupted job terminates it instead of waiting for the optimiser."""
    import os
    import signal
    import threading
    import time

    from rpmctl.calibration.identify import DESettings

    q_cal, q_val = _readings(40)
    w = jobs.IdentifyWorker().start()  # the process exists and has imported everything
    (pid,) = list(w._ex._processes)
    try:
        os.kill(pid, signal.SIGINT)
        time.sleep(0.5)
        os.kill(pid, 0)  # still there
        ident, report = jobs.identify_in_worker(q_cal, q_val, profile, "mean_length", DESettings(maxiter=30), worker=w,
                                                build=None, data_sha="", data_source="")
        assert report["samples"] == len(q_cal) and ident.de.iterations == 30
        # a long identification (the paper's settings), then the job is interrupted
        box = []
        t = threading.Thread(target=lambda: box.append(_run_catching(w, q_cal, q_val, profile)), daemon=True)
        t.start()
        time.sleep(1.0)
        t0 = time.monotonic()
        w.close(kill=True)
        closed_in = time.monotonic() - t0
        t.join(10)
    finally:
        w.close(kill=True)
    assert closed_in < 5.0, f"close(kill=True) took {closed_in:.1f} s"
    assert box and isinstance(box[0], Exception), box  # the run did not finish: the pool was broken
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        raise AssertionError(f"worker {pid} still alive after close(kill=True)")


def _run_catching(w, q_cal, q_val, profile):
    from rpmctl.calibration.identify import DESettings

    try:
        return w.identify(q_cal, profile, "mean_length", DESettings.paper(maxiter=100000)).result()
    except Exception as err:  # noqa: BLE001 - BrokenProcessPool: what the test expects
        return err


def test_an_abandoned_identification_frees_the_worker_for_the_next_job(profile):
    """The daemon's worker outlives its jobs (it is spawned before torque is on): a calibrate
    whose validation path fails abandons the identification it started from the calibration
    readings, and the worker stops at its next generation instead of finishing the paper's
    settings (minutes) in front of the next job's identification."""
    import time

    from rpmctl.calibration.identify import DESettings

    q_cal, q_val = _readings(40)
    w = jobs.IdentifyWorker().start()
    try:
        pending = w.identify(q_cal, profile, "mean_length", DESettings.paper(maxiter=100000))
        deadline = time.monotonic() + 30
        while w.latest() is None and time.monotonic() < deadline:  # it runs: its progress comes back
            time.sleep(0.05)
        assert w.latest() is not None, "no DE progress from the worker in 30 s"
        t0 = time.monotonic()
        pending.cancel()
        cancelled_in = time.monotonic() - t0
        assert pending._fut.done() and isinstance(pending._fut.exception(), jobs.IdentificationCancelled)
        ident, report = jobs.identify_in_worker(q_cal, q_val, profile, "mean_length", DESettings(maxiter=30),
                                                worker=w, build=None, data_sha="", data_source="")
    finally:
        w.close(kill=True)
    assert cancelled_in < 5.0, f"cancel() took {cancelled_in:.1f} s"
    assert ident.de.iterations == 30 and report["samples"] == len(q_cal)
    assert report["validation_samples"] == len(q_val)



def test_a_new_identification_supersedes_one_not_yet_stopped_and_a_stop_abandons_it(profile):
    """The cancel is per identification: one abandoned without waiting is not revived by the
    next one (which used to clear a worker-wide flag), it stops at its next generation and the
    next one runs; a job's stop flag set while it waits for the result abandons it."""
    import threading
    import time

    from rpmctl.calibration.identify import DESettings

    q_cal, q_val = _readings(40)
    w = jobs.IdentifyWorker().start()
    try:
        a = w.identify(q_cal, profile, "mean_length", DESettings.paper(maxiter=100000))
        deadline = time.monotonic() + 30
        while w.latest(a.job) is None and time.monotonic() < deadline:
            time.sleep(0.05)
        a.cancel(wait_s=0.0)  # flagged, not waited for
        b = w.identify(q_cal, profile, "mean_length", DESettings(maxiter=30))
        ident, seconds = b.result()
        assert ident.de.iterations == 30 and b.started is not None
        assert isinstance(a._fut.exception(timeout=10), jobs.IdentificationCancelled)
        c = w.identify(q_cal, profile, "mean_length", DESettings.paper(maxiter=100000))
        stop = jobs.StopFlag()
        threading.Timer(0.5, stop.set, ("client",)).start()
        t0 = time.monotonic()
        with pytest.raises(jobs.IdentificationCancelled, match="stopped"):
            c.result(stop=stop)
        assert time.monotonic() - t0 < 5.0
        assert isinstance(c._fut.exception(timeout=10), jobs.IdentificationCancelled)
    finally:
        w.close(kill=True)


def test_a_stopped_job_ends_cancelled_when_the_service_kills_the_worker_and_the_report_obeys_the_stop(profile, tmp_path):
    """At shutdown the service stops the job, then terminates the worker (close(kill=True)):
    a job that sees the kill before its stop ends as IdentificationCancelled (outcome stopped),
    not as BrokenProcessPool; a stop while the report after the identification waits abandons
    the report too (no calibrated profile from a stopped job), and so does a worker shut down
    with the report still queued (not a CancelledError out of the job)."""
    import threading
    import time

    from rpmctl.calibration.identify import DESettings

    q_cal, q_val = _readings(40)
    w = jobs.IdentifyWorker().start()
    box = []
    try:
        ident, seconds = w.identify(q_cal, profile, "mean_length", DESettings(maxiter=30)).result()
        release = tmp_path / "release"
        busy = w.call(_wait_for_file, "done", str(release))  # the worker busy: the report waits behind it
        stop = jobs.StopFlag()
        threading.Timer(0.3, stop.set, ("client",)).start()
        t0 = time.monotonic()
        with pytest.raises(jobs.IdentificationCancelled, match="report abandoned"):
            w.report(ident, profile, q_val, None, "", "", seconds, stop=stop)
        assert time.monotonic() - t0 < 5.0
        release.touch()
        assert busy.result(30) == "done"

        # a report still queued when the worker shuts down (three jobs ahead of it: the pool hands
        # at most two to its process's call queue, the rest stay cancellable): cancelled, and that
        # is an abandoned report too, not a CancelledError out of the job
        for f in list(w._futures):  # the report abandoned above runs to its end first
            try:
                f.result(30)
            except Exception:  # noqa: BLE001 - whatever it ended with
                pass
        hold = tmp_path / "hold"
        ahead = [w.call(_wait_for_file, k, str(hold)) for k in ("a", "b", "c")]
        got = []

        def queued_report():
            try:
                got.append(w.report(ident, profile, q_val, None, "", "", seconds))
            except Exception as err:  # noqa: BLE001 - what the test looks at
                got.append(err)

        r = threading.Thread(target=queued_report, daemon=True)
        r.start()
        deadline = time.monotonic() + 10
        while len(w._futures) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(w._futures) == 4 and not w._futures[-1].running(), w._futures  # the report: queued
        closer = threading.Thread(target=w.close, daemon=True)
        closer.start()
        r.join(10)
        hold.touch()
        closer.join(30)
        for f, k in zip(ahead, "abc"):  # each ran, or was cancelled with the shutdown while still queued
            assert f.cancelled() or f.result(0) == k, (k, f)
        assert got and isinstance(got[0], jobs.IdentificationCancelled), got
        w = jobs.IdentifyWorker().start()

        p = w.identify(q_cal, profile, "mean_length", DESettings.paper(maxiter=100000))
        deadline = time.monotonic() + 30
        while w.latest(p.job) is None and time.monotonic() < deadline:
            time.sleep(0.05)

        class SeenAfterTheKill:  # the job's stop flag, set, but noticed only once the worker is gone
            def is_set(self):
                return p._fut.done()

        def wait():
            try:
                box.append(p.result(stop=SeenAfterTheKill()))
            except Exception as err:  # noqa: BLE001 - what the test looks at
                box.append(err)

        t = threading.Thread(target=wait, daemon=True)
        t.start()
        w.close(kill=True)
        t.join(10)
    finally:
        w.close(kill=True)
    assert box and isinstance(box[0], jobs.IdentificationCancelled), box


def _wait_for_file(value, path):  # module level: the worker imports it by name
    import os
    import time

    deadline = time.monotonic() + 60
    while not os.path.exists(path) and time.monotonic() < deadline:
        time.sleep(0.01)
    return value


def test_close_ends_an_idle_worker_at_once_but_waits_for_work_in_progress(tmp_path):
    """close() without kill: a worker with nothing left to do is terminated (its orderly exit
    only tears an interpreter down), while one still running a job is waited for and the job's
    result is delivered; nothing can be given to a closed worker."""
    import signal
    import threading
    import time

    w = jobs.IdentifyWorker().start()
    (proc,) = list(w._ex._processes.values())
    w.close()
    proc.join(10)
    assert proc.exitcode == -signal.SIGTERM, f"an idle worker exited with {proc.exitcode}, not by SIGTERM"
    with pytest.raises(RuntimeError, match="closed"):
        w.call(_wait_for_file, "late", str(tmp_path / "never"))

    w = jobs.IdentifyWorker().start()
    (proc,) = list(w._ex._processes.values())
    release = tmp_path / "release"
    fut = w.call(_wait_for_file, "done", str(release))  # runs until the test releases it
    deadline = time.monotonic() + 10
    while not fut.running() and time.monotonic() < deadline:  # in the call queue: close() no longer cancels it
        time.sleep(0.01)
    closer = threading.Thread(target=w.close)
    closer.start()
    while not w._closed and closer.is_alive():  # close() has decided (under its lock) with the job running
        time.sleep(0.01)
    with w._lock:
        pass
    release.touch()
    closer.join(30)
    assert not closer.is_alive()
    assert fut.result(0) == "done"
    proc.join(10)
    assert proc.exitcode == 0, f"a worker closed with work in progress exited with {proc.exitcode}"
