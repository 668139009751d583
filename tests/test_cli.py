"""The command line's own contract: exit codes, JSON errors, arguments checked at the door."""

import json

import pytest

from rpmctl import config as C
from rpmctl.cli import main
from rpmctl.logs import LogFile


def _json_out(capsys):
    out = capsys.readouterr().out
    return json.loads(out)


def test_bad_fault_spec_is_a_usage_error_naming_the_option(capsys):
    assert main(["track", "line", "--standalone", "--fault", "drive_fault@abc:node=2"]) == 2
    err = capsys.readouterr().err
    assert "--fault" in err


def test_json_errors_are_json_on_stdout_with_the_same_exit_code(capsys):
    assert main(["track", "line", "--standalone", "--json", "--fault", "drive_fault@abc"]) == 2
    r = _json_out(capsys)
    assert r["ok"] is False and r["kind"] == "usage" and r["field"] == "--fault" and r["command"] == "track"


def test_json_configuration_error(capsys, tmp_path):
    bad = tmp_path / "t.yaml"
    bad.write_text("name: x\npath: {kind: line, start_m: [0.22, 0.19], end_m: [0.35, 0.29]}\n"
                   "motion: {max_velocity_m_s: 99, max_acceleration_m_s2: 5}\n")
    assert main(["check", str(bad), "--json"]) == 2
    r = _json_out(capsys)
    f = r["files"][0]
    assert r["ok"] is False and f["kind"] == "configuration" and "max_velocity_m_s" in f["error"]
    assert main(["check", "--profile", str(bad), "--json"]) == 2  # an error before any file: the error object
    r = _json_out(capsys)
    assert r["ok"] is False and r["kind"] == "configuration" and r["command"] == "check"


@pytest.mark.parametrize("argv, needle", [
    (["calibrate", "--standalone", "--seed", "-1"], "0..4294967295"),
    (["calibrate", "--standalone", "--maxiter", "0"], "1..100000"),
    (["identify", "x.csv", "--maxiter", "lots"], "not an integer"),
])
def test_numeric_options_name_their_range(capsys, argv, needle):
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


def test_an_unusable_input_file_is_exit_2(capsys, tmp_path):
    csv = tmp_path / "readings.csv"
    csv.write_text("set,q1,q2,q3\n")
    assert main(["replay", str(csv)]) == 2
    assert "replay" in capsys.readouterr().err


def test_library_chatter_stays_at_warning_unless_asked():
    import logging

    from rpmctl.cli import _setup_logging

    _setup_logging(1)
    assert logging.getLogger("canopen").getEffectiveLevel() == logging.WARNING
    assert logging.getLogger("canopen.sdo.client").getEffectiveLevel() == logging.WARNING
    _setup_logging(2)
    assert logging.getLogger("canopen").getEffectiveLevel() == logging.DEBUG
    _setup_logging(0)


def test_the_socketcand_clients_partial_read_is_no_warning(caplog):
    """python-can's socketcand client warns at every TCP read that ends inside a frame (normal
    segmentation, completed by the next read): that one message is DEBUG, others stay."""
    import logging

    import can.interfaces.socketcand.socketcand as sc

    from rpmctl.cli import _setup_logging

    _setup_logging(0)
    caplog.set_level(logging.WARNING)
    sc.log.warning("Got incomplete message => waiting for more data")
    sc.log.warning("Bad data: No opening < found => discarding entire buffer 'x'")
    assert [r.getMessage() for r in caplog.records] == ["Bad data: No opening < found => discarding entire buffer 'x'"]
    _setup_logging(2)
    caplog.clear()
    caplog.set_level(logging.DEBUG)
    sc.log.warning("Got incomplete message => waiting for more data")
    assert [(r.levelname, r.getMessage()) for r in caplog.records] == [
        ("DEBUG", "Got incomplete message => waiting for more data")]
    _setup_logging(0)


def test_check_sees_a_ramp_shorter_than_its_grid_and_names_the_grids_approach(tmp_path, capsys):
    """An acceleration of 150 m/s^2 to 0.2 m/s is a 1.3 ms ramp: between the plan check's 2 ms
    samples it passed as "0.0 m/s^2" and track ran it (14 N*m peaks); the check samples each
    move where its speed and acceleration peak.  A calibration grid starts with an approach
    from the workspace centre, which the check names (it said "no approach")."""
    import yaml

    d = yaml.safe_load(open(C.resolve_named("line", "trajectories")))
    d["motion"]["max_acceleration_m_s2"] = 150.0
    fast = tmp_path / "fast.yaml"
    fast.write_text(yaml.safe_dump(d))
    assert main(["check", str(fast)]) == 2
    out = capsys.readouterr().out
    assert "acceleration 150.00 m/s^2 exceeds limits.max_acceleration_m_s2 = 20.0" in out, out
    assert main(["check", "calibration_grid", "--json"]) == 0
    (f,) = json.loads(capsys.readouterr().out)["files"]
    assert f["approach_s"] > 1.0 and f["from_mm"] == [290.0, 250.0], f
    assert main(["check", "calibration_grid"]) == 0
    out = capsys.readouterr().out
    assert (f"planned {f['duration_s']} s from (290, 250) mm ({f['approach_s']} s approach + "
            f"{round(f['path_start_s'] - f['approach_s'], 3)} s settle + {f['path_s']} s path") in out, out


def test_a_cycle_that_does_not_fit_on_the_bus_is_refused_before_anything_moves(tmp_path, capsys):
    """550 % of a 125 kbit/s bus at 1 kHz: check fails the profile (it only warned) and track
    refuses before any drive is touched (it enabled them and completed without a word)."""
    import yaml

    from rpmctl_profiles import PROFILES_DIR

    d = yaml.safe_load((PROFILES_DIR / "robot.yaml").read_text())
    d["drives"] = str(PROFILES_DIR / "drives.yaml")
    d["bus"]["eds"] = str(PROFILES_DIR / "drive.eds")
    d["bus"]["bitrate"] = 125000
    prof = tmp_path / "slow-bus.yaml"
    prof.write_text(yaml.safe_dump(d))
    assert main(["check", "--profile", str(prof), "--json"]) == 2
    (f,) = json.loads(capsys.readouterr().out)["files"]
    assert f["field"] == "bus.bitrate" and "allowed: control.rate_hz <= 179 Hz" in f["error"], f
    assert main(["track", "line", "--profile", str(prof), "--json", "--output", str(tmp_path / "x.mcap")]) == 2
    err = json.loads(capsys.readouterr().out)
    assert err["field"] == "bus.bitrate" and "550 % of the bus" in err["error"], err
    assert not (tmp_path / "x.mcap").exists()  # refused before the machine (and its log) was built


def test_check_reports_every_file_and_fails_if_any_does(tmp_path, capsys):
    bad = tmp_path / "mm.yaml"
    bad.write_text("path: {kind: line, start_m: [220, 190], end_m: [0.35, 0.29]}\n"
                   "motion: {max_velocity_m_s: 0.2, max_acceleration_m_s2: 5}\n")
    assert main(["check", "line", str(bad), "square-blended", "lien"]) == 2
    out = capsys.readouterr().out
    assert "trajectory line (paper-line) OK: planned 1.36 s from the path's start (no approach: 0.2 s settle" in out
    assert "0.2 s settle + 0.86 s path + 0.3 s settle" in out
    assert "trajectory square-blended" in out
    assert f"FAILED     {bad}" in out and "looks like millimetres" in out
    assert "did you mean 'line'" in out and "2 of 4 files failed" in out
    assert main(["check", "line", "lien", "--json"]) == 2
    r = json.loads(capsys.readouterr().out)
    assert r["ok"] is False and [f["ok"] for f in r["files"]] == [True, False]


@pytest.mark.parametrize("build", ["table1", "table1-b"])
def test_drives_json_reports_the_commissioning_and_check_counts_the_same_frames(capsys, build):
    assert main(["drives", "--sim-build", build, "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["bus"]["counted_from"] == "the drives' commissioning report"
    for d in r["commissioning"]:
        assert d["written"] and all(w["ok"] and w["written"] == w["read_back"] for w in d["written"]), d["node_id"]
        assert len(d["tpdos_per_sync"]) == 1 and d["pdos_disabled"]
    assert r["bus"]["frames_per_sync"]["tpdo"] == 3
    assert main(["check", "--json"]) == 0
    chk = json.loads(capsys.readouterr().out)
    assert chk["bus"]["load"] == pytest.approx(r["bus"]["load"])


def test_a_path_without_a_known_kind_names_the_key_and_the_kinds(tmp_path, capsys):
    bad = tmp_path / "nokind.yaml"
    bad.write_text("path: {type: line, start_m: [0.22, 0.19], end_m: [0.35, 0.29]}\n"
                   "motion: {max_velocity_m_s: 0.2, max_acceleration_m_s2: 5}\n")
    assert main(["check", str(bad), "--json"]) == 2
    f = json.loads(capsys.readouterr().out)["files"][0]
    assert f["field"] == "path.kind"
    assert "path.kind: required key is missing: one of 'line', 'polyline', 'circle', 'arc', 'grid'" in f["error"]
    assert "discriminator" not in f["error"]
    bad.write_text(bad.read_text().replace("type: line", "kind: lyne"))
    assert main(["check", str(bad)]) == 2
    out = capsys.readouterr().out
    assert f"FAILED     {bad}: path.kind = 'lyne': unknown kind: allowed 'line'" in out
    assert f"{bad}: {bad}" not in out  # the file is named once


def test_check_and_track_place_a_violation_on_one_time_base(tmp_path):
    """check (no approach) and track (approach first) name the same point by its path time."""
    from rpmctl import config as C
    from rpmctl.errors import PlanningError
    from rpmctl.trajectory import check_plan, plan_trajectory

    prof = C.load_profile(C.default_profile_path())
    g = prof.geometry.to_geometry()
    traj = C.load_trajectory("line")
    lim = prof.limits.model_copy(update={"workspace_x_mm": (100.0, 300.0)})  # the line ends at x = 350 mm
    texts = []
    for start in ((0.22, 0.19), (0.29, 0.25)):  # the path's start (as check) and the centre (as track)
        plan = plan_trajectory(traj, start, g, lim)
        with pytest.raises(PlanningError) as err:
            check_plan(plan, g, lim, prof.control.torque_limit_nm, prof.limits.task_mass_estimate_kg)
        texts.append(str(err.value))
    path_t = [t.split("path time ")[1].split(" s")[0] for t in texts]
    assert path_t[0] == path_t[1], texts
    assert "plan time" in texts[1] and "outside the workspace" in texts[1]


def test_a_calibrated_profile_marked_not_trusted_moves_nothing(tmp_path, capsys):
    """calibrate writes its result even when badly conditioned (marked provenance.trusted: false,
    to be looked at); check names it, and track, calibrate and the service refuse it before any
    drive is touched, saying why and how to accept it."""
    import yaml

    from rpmctl_profiles import PROFILES_DIR

    d = yaml.safe_load((PROFILES_DIR / "robot.yaml").read_text())
    d["drives"] = str(PROFILES_DIR / "drives.yaml")
    d["bus"]["eds"] = str(PROFILES_DIR / "drive.eds")
    d["provenance"] = {"trusted": False, "condition_number": 7.8e5, "calibrated_from": "/etc/rpmctl/robot.yaml"}
    prof = tmp_path / "cal.yaml"
    prof.write_text(yaml.safe_dump(d))
    assert main(["check", "--profile", str(prof), "--json"]) == 0
    assert any("NOT TRUSTED" in w and "refuse it" in w for w in json.loads(capsys.readouterr().out)["warnings"])
    for argv in (["track", "line", "--standalone", "--output", str(tmp_path / "x.mcap")],
                 ["calibrate", "--standalone", "--output", str(tmp_path / "again.yaml"), "--log", str(tmp_path / "c.mcap")],
                 ["drives", "--enable-test"]):
        assert main(argv + ["--profile", str(prof), "--json"]) == 2, argv
        err = json.loads(capsys.readouterr().out)
        assert err["field"] == "provenance.trusted" and "badly conditioned: condition number 7.8e+05" in err["error"], err
        assert "calibrate again from /etc/rpmctl/robot.yaml" in err["error"], err
        assert "set provenance.trusted: true once you have checked it by hand" in err["error"], err
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "c.mcap").exists()
    # what the gate reads must be a boolean: a quoted 'false', 0 or null is refused at load, naming it
    for bad in ("false", 0, None):
        d["provenance"]["trusted"] = bad
        prof.write_text(yaml.safe_dump(d))
        assert main(["drives", "--enable-test", "--profile", str(prof), "--json"]) == 2, bad
        err = json.loads(capsys.readouterr().out)
        assert err["field"].startswith("provenance") and "allowed true or false" in err["error"], err
    del d["provenance"]["trusted"]
    prof.write_text(yaml.safe_dump(d))
    assert main(["check", "--profile", str(prof), "--json"]) == 2
    assert "trusted: required in a calibrated profile's provenance" in capsys.readouterr().out
    d["provenance"]["trusted"] = True  # checked by hand: accepted
    prof.write_text(yaml.safe_dump(d))
    assert main(["track", "line", "--standalone", "--profile", str(prof), "--output", str(tmp_path / "x.mcap")]) == 0
    capsys.readouterr()


def test_check_validates_the_shipped_simulated_builds_and_names_a_bad_key_in_one(tmp_path, capsys):
    """A build has a drives: section of its own (the drives as built): check takes it as a build,
    not as a profile with unknown keys."""
    import yaml

    from rpmctl_profiles import PROFILES_DIR

    builds = sorted((PROFILES_DIR / "sim").glob("*.yaml"))
    assert main(["check", *map(str, builds), "--json"]) == 0
    files = json.loads(capsys.readouterr().out)["files"]
    assert [f["kind"] for f in files] == ["sim-build"] * len(builds), files
    d = yaml.safe_load((PROFILES_DIR / "sim" / "table1.yaml").read_text())
    for k in range(3):
        d["drives"][k]["eds"] = str(PROFILES_DIR / "sim" / d["drives"][k].get("eds", "drive-a.eds"))
    d["drives"][1]["torque_offset_permille"] = 40000
    bad = tmp_path / "b.yaml"
    bad.write_text(yaml.safe_dump(d))
    assert main(["check", str(bad), "--json"]) == 2
    (f,) = json.loads(capsys.readouterr().out)["files"]
    assert f["field"] == "drives[1].torque_offset_permille" and "32767" in f["error"], f


def test_a_drive_that_contradicts_the_profile_or_holds_what_rpmctl_cannot_run_with_is_exit_2_naming_it(tmp_path, capsys):
    """Not fixed by a restart (the unit's RestartPreventExitStatus=2): a rated torque the profile
    does not say (field: the profile setting), a torque offset the drive will not clear, an EMCY
    identifier rpmctl's own frames use.  Nothing is enabled; the log the job opened records why."""
    import dataclasses

    import yaml

    from rpmctl_hal.sim import edsgen
    from rpmctl_profiles import PROFILES_DIR

    ro = edsgen.write_eds(dataclasses.replace(edsgen.MODEL_A, torque_offset_rw=False), tmp_path / "drive-ro.eds")

    def build(edit, eds="drive-a.eds"):
        d = yaml.safe_load((PROFILES_DIR / "sim" / "table1.yaml").read_text())
        for k in range(3):
            d["drives"][k]["eds"] = str(PROFILES_DIR / "sim" / eds)
        edit(d["drives"])
        p = tmp_path / f"b{len(list(tmp_path.glob('b*.yaml')))}.yaml"
        p.write_text(yaml.safe_dump(d))
        return str(p)

    cases = [(build(lambda d: d[2].update(motor_rated_torque_mnm=645)), "drives[2].motor_rated_torque_mnm", "645 mN*m"),
             (build(lambda d: d[1].update(torque_offset_permille=150), str(ro)), None, "refuses to clear it"),
             (build(lambda d: d[1].update(emcy_cob_id=0x83), "drive-b.eds"), None, "EMCY of node 3")]
    for b, field, text in cases:
        out = tmp_path / "x.mcap"
        assert main(["track", "line", "--standalone", "--sim-build", b, "--json", "--output", str(out)]) == 2, b
        err = json.loads(capsys.readouterr().out)
        assert err["kind"] == "configuration" and err["field"] == field and text in err["error"], err
        # the log the job opened records why nothing moved, and the error names it
        assert err["log"] == str(out) and out.exists(), err
        events = [e for e in LogFile(out).messages("/events") if e["level"] == 4]  # foxglove.Log ERROR
        assert any("commissioning failed, no drive was switched on" in e["message"] and text in e["message"]
                   for e in events), events
        out.unlink()
    # a stored value the drive model has no object for is refused when the build loads
    assert main(["check", build(lambda d: d[0].update(torque_offset_permille=10), "drive-b.eds"), "--json"]) == 2
    (f,) = json.loads(capsys.readouterr().out)["files"]
    assert f["field"] == "drives[0].torque_offset_permille" and "has no 0x60B2" in f["error"], f


def test_what_commissioning_found_is_in_the_jobs_warnings_and_its_log(tmp_path, capsys):
    """A stored torque offset the master cleared is no stderr line only: track's JSON warnings
    and the log's /events carry it."""
    import yaml

    from rpmctl_profiles import PROFILES_DIR

    d = yaml.safe_load((PROFILES_DIR / "sim" / "table1.yaml").read_text())
    for k in range(3):
        d["drives"][k]["eds"] = str(PROFILES_DIR / "sim" / "drive-a.eds")
    d["drives"][1]["torque_offset_permille"] = 200
    b = tmp_path / "b.yaml"
    b.write_text(yaml.safe_dump(d))
    out = tmp_path / "x.mcap"
    assert main(["track", "line", "--standalone", "--sim-build", str(b), "--json", "--output", str(out)]) == 0
    r = json.loads(capsys.readouterr().out)
    want = "commissioning: node 2 (joint2): 0x60B2 torque offset was 200 per mille"
    assert any(w.startswith(want) for w in r["warnings"]), r["warnings"]
    assert any(e["level"] == 3 and e["message"].startswith(want) for e in LogFile(out).messages("/events"))


def test_check_takes_a_minimal_build_for_a_build(tmp_path, capsys):
    """A build with only name, geometry and drives (the rest at defaults): its drive entries have
    no name, which a profile's always have."""
    import yaml

    from rpmctl_profiles import PROFILES_DIR

    d = yaml.safe_load((PROFILES_DIR / "sim" / "table1.yaml").read_text())
    minimal = {"name": "m", "geometry": d["geometry"],
               "drives": [{"node_id": k + 1, "eds": str(PROFILES_DIR / "sim" / "drive-a.eds")} for k in range(3)]}
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(minimal))
    assert main(["check", str(tmp_path / "m.yaml"), "--json"]) == 0
    (f,) = json.loads(capsys.readouterr().out)["files"]
    assert f["kind"] == "sim-build" and f["name"] == "m", f


def test_the_journal_names_a_job_by_its_name_never_by_its_text():
    from types import SimpleNamespace as N

    from rpmctl.daemon import _job_label

    assert _job_label(N(cmd="track", name="line: v2", path=None)) == "line: v2"
    assert _job_label(N(cmd="calibrate", path="grid")) == "grid"
    assert _job_label(N(cmd="calibrate", path="name: g\npath: {kind: grid}\n")) == "g (path sent by the client)"
    assert _job_label(N(cmd="calibrate", path="{name: flow, path: {kind: grid}}")) == "flow (path sent by the client)"
    assert _job_label(N(cmd="calibrate", path="{path: {kind: grid, count: 9}}")) == "a path sent by the client"
