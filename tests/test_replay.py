"""Replay regression tests on the golden logs in tests/data (regenerate them with
`python tests/data/regenerate.py` when a change of behaviour is intended)."""

import json
from pathlib import Path

import pytest
from mcap.writer import Writer

from rpmctl import config as C
from rpmctl.cli import main
from rpmctl.errors import LogError
from rpmctl.logs import LogFile
from rpmctl.replay import replay

DATA = Path(__file__).parent / "data"
GOLDEN = ["line.mcap", "fault.mcap", "calibration.mcap"]


@pytest.mark.parametrize("name", GOLDEN)
def test_golden_logs_are_small(name):
    # the 3D scene (/scene at 30 Hz) is about a sixth of a log; the calibration run is the longest
    assert (DATA / name).stat().st_size < 1_500_000


@pytest.mark.parametrize("name", GOLDEN)
def test_replay_reproduces_the_recorded_commands_exactly(name):
    r = replay(DATA / name)
    s = r.summary
    assert s["commands_compared"] > 100
    assert s["identical"], s["max_abs_diff_nm"]
    assert s["max_abs_diff_nm"] == [0.0, 0.0, 0.0]
    assert s["truncated"] is None


def test_replay_of_the_fault_log_shows_the_fault():
    s = replay(DATA / "fault.mcap").summary
    assert any("FAULT drive_fault" in f and "0x2310" in f for f in s["faults"])


def test_replay_with_other_gains_shows_what_that_controller_would_do(tmp_path):
    d = C.profile_to_dict(C.load_profile(DATA / "profile-250hz.yaml"))
    d["control"]["kp_n_per_m"] = [20000, 20000]
    p = tmp_path / "soft.yaml"
    import yaml

    p.write_text(yaml.safe_dump(d))
    s = replay(DATA / "line.mcap", C.load_profile(p)).summary
    assert not s["identical"] and max(s["max_abs_diff_nm"]) > 0.01
    assert s["max_error_mm"][0] is not None


def test_identify_on_the_golden_calibration_log_gives_the_recorded_parameters(capsys):
    lg = LogFile(DATA / "calibration.mcap")
    recorded = lg.metadata["calibration_result"]
    assert main(["identify", str(DATA / "calibration.mcap"), "--profile", str(DATA / "profile-250hz.yaml"),
                 "--json", "--no-progress"]) == 0
    r = json.loads(capsys.readouterr().out)
    # to the optimiser's own precision, not to the bit: OpenBLAS chooses its kernels by CPU
    # (DYNAMIC_ARCH), and the least-squares refinement's last digits follow (8e-9 apart on an
    # AMD EPYC host against the machine that recorded it; the identification itself is good to ~1e-3 mm)
    for k, v in r["parameters"].items():
        assert float(recorded[k]) == pytest.approx(v, abs=1e-7), k


def test_cli_replay_json(capsys, tmp_path):
    assert main(["replay", str(DATA / "line.mcap"), "--json", "--plot", str(tmp_path / "r.png")]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["identical"] and s["speed_x_realtime"] > 1
    assert (tmp_path / "r.png").stat().st_size > 10_000


# ------------------------------------------------------------------ logs from elsewhere
def _write_log(path, *, profile="rpmctl", version="1", topics=("/joint_state",)):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile=profile, library="test")
        w.add_metadata("rpmctl", {"schema_version": version})
        for t in topics:
            sid = w.register_schema("x", "jsonschema", b"{}")
            cid = w.register_channel(t, "json", sid)
            w.add_message(cid, log_time=1, publish_time=1, data=b'{"t": 0.0}')
        w.finish()


def test_newer_schema_is_refused(tmp_path):
    _write_log(tmp_path / "new.mcap", version="99")
    with pytest.raises(LogError, match="schema version 99 is newer than this rpmctl reads"):
        LogFile(tmp_path / "new.mcap")


def test_a_log_of_another_program_is_refused(tmp_path):
    _write_log(tmp_path / "ros.mcap", profile="ros2")
    with pytest.raises(LogError, match="not an rpmctl log"):
        LogFile(tmp_path / "ros.mcap")


def test_missing_topic_is_named(tmp_path, capsys):
    _write_log(tmp_path / "few.mcap")
    assert main(["replay", str(tmp_path / "few.mcap")]) == 2  # an unusable input log: a usage error
    err = capsys.readouterr().err
    assert "/reference" in err and "/command" in err and "missing" in err


def test_damaged_file(tmp_path, capsys):
    p = tmp_path / "junk.mcap"
    p.write_bytes(b"\x89MCAP0\r\n" + b"\xff" * 100)
    assert main(["replay", str(p)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


def test_truncated_file_is_read_up_to_the_break(tmp_path, capsys):
    src = (DATA / "line.mcap").read_bytes()
    p = tmp_path / "cut.mcap"
    p.write_bytes(src[: len(src) // 2])
    r = replay(p)
    assert r.summary["truncated"] and "truncated" in r.summary["truncated"]
    assert r.summary["identical"] and r.summary["cycles"] > 50
    assert main(["replay", str(p)]) == 0
    assert "WARNING" in capsys.readouterr().out


def test_replay_runs_the_real_loop_with_its_modes_and_checks(tmp_path):
    """The fault log: the loop's own check sees the drive leave OPERATION ENABLED in the
    recorded statusword; with a tighter following-error limit the loop faults where that
    controller would have faulted."""
    s = replay(DATA / "fault.mcap").summary
    assert s["final_mode"] == "FAULT" and s["diverged"] == []
    assert any(f.startswith("FAULT drive_disabled: drive 2") for f in s["replayed_faults"]), s["replayed_faults"]
    s = replay(DATA / "line.mcap").summary
    assert s["final_mode"] == "IDLE" and s["tracking_cycles"] > 100 and s["diverged"] == []
    d = C.profile_to_dict(C.load_profile(DATA / "profile-250hz.yaml"))
    d["limits"]["following_error_mm"] = 0.5
    d["limits"]["following_error_per_m_s_mm"] = 0.0
    d["bus"]["eds"] = str((DATA / "../../profiles/drive.eds").resolve())
    p = tmp_path / "tight.yaml"
    import yaml

    p.write_text(yaml.safe_dump(d))
    s = replay(DATA / "line.mcap", C.load_profile(p)).summary
    assert any("following_error" in f for f in s["replayed_faults"]), s["replayed_faults"]
    assert s["final_mode"] == "FAULT"


def test_replay_of_a_faulted_run_counts_the_path_cycles_track_counted(tmp_path):
    """The recorded plan of a run a fault cut off does not end at its last recorded cycle: that
    cycle is a path cycle in both (it was not counted in replay: 375 against 376)."""
    from rpmctl import jobs

    prof = C.load_profile()
    res = jobs.track(prof, C.load_sim_build(None, prof), C.load_trajectory("line"), output=tmp_path / "f.mcap",
                     faults=("drive_fault@2.5s:node=2",))
    assert res.outcome.kind == "faulted", res.outcome
    s = replay(tmp_path / "f.mcap").summary
    assert s["identical"], s["max_abs_diff_nm"]
    assert s["tracking_cycles"] == res.summary["path_cycles"] > 300, (s["tracking_cycles"], res.summary["path_cycles"])
    assert [round(v, 6) for v in s["rms_error_mm"]] == res.summary["rms_error_mm"], (s["rms_error_mm"], res.summary)


def test_replay_of_a_run_its_control_check_faulted_ends_in_that_fault(tmp_path):
    """A following-error fault: the live loop recorded no reference at the fault's cycle, so the
    check cannot be recomputed there; replay takes the recorded fault at that cycle (it made up
    an internal_error: no recorded reference), and counts the path cycles track counted."""
    from rpmctl import jobs

    prof = C.load_profile()
    res = jobs.track(prof, C.load_sim_build(None, prof), C.load_trajectory("line"), output=tmp_path / "fe.mcap",
                     faults=("torque_limit@2.3s:node=1,value=0", "torque_limit@2.3s:node=2,value=0"))
    assert res.outcome.kind == "faulted" and res.fault.reason == "following_error", res.outcome
    s = replay(tmp_path / "fe.mcap").summary
    assert s["identical"] and not s["diverged"], s
    assert [f.split(":")[0] for f in s["replayed_faults"]] == ["FAULT following_error"], s["replayed_faults"]
    assert s["tracking_cycles"] == res.summary["path_cycles"] > 200, (s["tracking_cycles"], res.summary["path_cycles"])


def _without_cycles(src: Path, dst: Path, windows, *, by_recorder: bool = True) -> None:
    """``src`` as a recorder that dropped whole cycles would have left it: every message of the
    cycles in ``windows`` ((from, to) s after the log's start_ns) gone but the events, and the
    drop count of the later /loop rows raised by the records dropped (``by_recorder``; False:
    the count stays, as when the loop itself recorded nothing in those cycles)."""
    from mcap.reader import make_reader

    start = LogFile(src).start_ns
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        h = r.get_header()
        w = Writer(g)
        w.start(profile=h.profile, library=h.library)
        summ = r.get_summary()
        sch = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summ.schemas.items()}
        chan = {cid: w.register_channel(c.topic, c.message_encoding, sch.get(c.schema_id, 0), c.metadata)
                for cid, c in summ.channels.items()}
        for m in r.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        for a in r.iter_attachments():
            w.add_attachment(a.log_time, a.create_time, a.name, a.media_type, a.data)
        dropped = 0
        for _, ch, msg in r.iter_messages(log_time_order=True):
            rel = (msg.log_time - start) / 1e9
            if ch.topic != "/events" and any(a <= rel < b for a, b in windows):
                dropped += 1
                continue
            data = msg.data
            if ch.topic == "/loop" and by_recorder and dropped:
                d = json.loads(data)
                d["dropped"] += dropped
                data = json.dumps(d).encode()
            w.add_message(chan[ch.id], msg.log_time, data, msg.publish_time, msg.sequence)
        w.finish()


def _line_times():
    lg = LogFile(DATA / "line.mcap")
    ev = {m["message"].split(" ")[0]: (m["timestamp"]["sec"] * 10**9 + m["timestamp"]["nsec"] - lg.start_ns) / 1e9
          for m in lg.messages("/events")}
    period = 1.0 / C.load_profile(DATA / "profile-250hz.yaml").control.rate_hz
    return ev, period, replay(DATA / "line.mcap").summary


def test_replay_steps_over_cycles_the_recorder_dropped_and_stays_identical(tmp_path, capsys):
    """A log the recorder dropped whole cycles from (its queue overflowed): the cycle with the
    plan's start, cycles on the path, and a gap longer than limits.max_stall_s.  Replay names
    each gap, makes the live run's requests of a lost cycle at the next one, takes the
    estimator up after a gap from its recorded joint rates and finds no stall in it (the live
    loop cycled through): every command it can compare is the recorded one.  (Before: it
    filtered across the gap, made the track request nowhere and faulted on a following error.)"""
    ev, period, full = _line_times()
    t_track = ev["tracking"]
    path_t = t_track + 0.4 * full["duration_s"]
    assert ev["enabled,"] < t_track - 0.5 * period  # the gap holds the request, not the enable's end
    windows = [(t_track - 0.5 * period, t_track + 3.5 * period), (path_t, path_t + 10 * period),
               (path_t + 0.2, path_t + 0.2 + 30 * period)]  # 120 ms > limits.max_stall_s (50 ms)
    _without_cycles(DATA / "line.mcap", tmp_path / "gaps.mcap", windows)
    s = replay(tmp_path / "gaps.mcap").summary
    assert [(g["cycles_lost"], g["by"]) for g in s["gaps"]] == [(4, "recorder"), (10, "recorder"), (30, "recorder")]
    assert s["cycles_lost"] == 44 and abs(s["gaps"][0]["t"] - (t_track + 3.5 * period)) < period, s["gaps"]
    assert s["identical"] and s["max_abs_diff_nm"] == [0.0, 0.0, 0.0] and not s["diverged"], s
    assert not s["replayed_faults"] and s["final_mode"] == full["final_mode"]
    assert s["cycles"] == full["cycles"] - 44 and s["commands_compared"] < full["commands_compared"]
    assert full["tracking_cycles"] - 40 <= s["tracking_cycles"] < full["tracking_cycles"], (s, full)
    assert main(["replay", str(tmp_path / "gaps.mcap")]) == 0
    out = capsys.readouterr().out
    assert "(identical)" in out and "the log lacks 44 cycles in 3 gaps" in out, out


def test_replay_names_a_gap_at_the_start_or_end_and_cycles_the_loop_did_not_record(tmp_path):
    """The first cycles dropped: the estimator takes up at the first recorded one (identical);
    with the enable request among them, the loop had no reading yet to enable on: a divergence
    that says why.  The last cycles dropped: the events after them say so (not silence).  A
    jump of the cycle count without recorder drops is the loop's own (a failed read records
    nothing): named as such, and replay filters on across it as the live estimator did."""
    ev, period, full = _line_times()
    _without_cycles(DATA / "line.mcap", tmp_path / "head.mcap", [(0.0, ev["enabling"] - 2.5 * period)])
    s = replay(tmp_path / "head.mcap").summary
    assert [(g["cycles_lost"], g["by"]) for g in s["gaps"]] == [(3, "recorder")], s["gaps"]
    assert s["identical"] and not s["diverged"] and s["commands_compared"] == full["commands_compared"], s
    _without_cycles(DATA / "line.mcap", tmp_path / "head2.mcap", [(0.0, ev["enabling"] + 2.5 * period)])
    s = replay(tmp_path / "head2.mcap").summary
    assert not s["identical"] and any("enable refused" in d for d in s["diverged"]), s["diverged"]
    assert "a lifecycle step the live loop completed inside one" in s["diverged"][-1], s["diverged"]
    end = ev["disabling"] - 3 * period
    _without_cycles(DATA / "line.mcap", tmp_path / "tail.mcap", [(end, 1e9)])
    s = replay(tmp_path / "tail.mcap").summary
    assert any("the log's last cycles are missing" in d and "plan paper-line finished" in d for d in s["diverged"]), s["diverged"]
    t = ev["tracking"] + 0.3 * full["duration_s"]
    _without_cycles(DATA / "line.mcap", tmp_path / "own.mcap", [(t, t + 5 * period)], by_recorder=False)
    s = replay(tmp_path / "own.mcap").summary
    assert [(g["cycles_lost"], g["by"]) for g in s["gaps"]] == [(5, "loop")], s["gaps"]
