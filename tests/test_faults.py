"""Faults, limits and bad input: each path on the simulator with fault injection.  One
fault stops all three drives within two cycles; the reason is logged and printed; the
command exits 1; nothing is lost."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from rpmctl_hal import cia402
from rpmctl_hal.replay import ReplayHardware
from rpmctl_hal.sim.faults import FaultEvent, FaultScript
from rpmctl_hal.types import JointState
from rpmctl import config as C
from rpmctl import jobs
from rpmctl import kinematics as K
from rpmctl.cli import main
from rpmctl.errors import SafetyFault
from rpmctl.logs import LogFile
from rpmctl.loop import ControlLoop, Mode
from rpmctl.rig import build_rig
from rpmctl.runner import Runner

ROOT = Path(__file__).resolve().parent.parent
RPMCTL = [sys.executable, "-m", "rpmctl.cli"]
STOPPED = (cia402.State.QUICK_STOP_ACTIVE, cia402.State.FAULT_REACTION_ACTIVE, cia402.State.SWITCH_ON_DISABLED,
           cia402.State.FAULT)  # a drive that faulted itself stops by its own fault reaction (0x605E)


def long_line(tmp_path, repeats=4):
    d = yaml.safe_load(open("profiles/trajectories/line.yaml"))
    d["repeats"] = repeats
    p = tmp_path / "line-long.yaml"
    p.write_text(yaml.safe_dump(d))
    return C.load_trajectory(p)


def run(profile, build, traj, tmp_path, faults):
    return jobs.track(profile, build, traj, output=tmp_path / "f.mcap", faults=faults)


def assert_group_stop(res, profile):
    """All three drives left OPERATION ENABLED within 2 cycles of the detection."""
    assert res.fault is not None
    cycle = res.summary["fault"]["cycle"]
    t_fault = cycle * profile.period_s
    for hist in res.sim_history:
        enabled = max(i for i, (t, s) in enumerate(hist) if s is cia402.State.OPERATION_ENABLED)
        first_stop = next(t for t, s in hist[enabled + 1:] if s in STOPPED)
        assert first_stop <= t_fault + 2 * profile.period_s + 1e-9, hist[-3:]
        assert hist[-1][1] in (cia402.State.SWITCH_ON_DISABLED, cia402.State.FAULT)


def assert_logged(path, reason):
    with open(path, "rb") as f:
        r = make_reader(f)
        assert r.get_summary() is not None  # finished and indexed
        events = [json.loads(m.data) for _, _, m in r.iter_messages(topics=["/events"])]
    errs = [e for e in events if e["level"] == 4]
    assert errs and f"FAULT {reason}" in errs[0]["message"]


@pytest.mark.parametrize("spec,reason,needle", [
    ("drive_fault@400:node=2,code=0x2310", "drive_fault", "node 2: 0x2310 continuous over-current"),
    ("drop_tpdo@400:node=3,count=5", "stale_tpdo", "drive 3: no TPDO for 3 cycles"),
    ("bus_error@400:code=0x40", "bus_error", "bus off"),
    ("encoder_glitch@400:node=1,value=0.05", "encoder_jump", "joint 1 moved"),
    ("torque_limit@2300:value=3", "following_error", "allowed"),  # every drive capped: nobody can push
])
def test_injected_fault_stops_all_three_drives(profile, build, tmp_path, spec, reason, needle):
    res = run(profile, build, long_line(tmp_path), tmp_path, (spec,))
    assert res.fault.reason == reason, res.summary["fault"]
    assert needle in res.fault.detail
    assert_group_stop(res, profile)
    assert_logged(res.log, reason)


def test_lost_drive_heartbeat(profile, build, tmp_path):
    res = run(profile, build, long_line(tmp_path, 12), tmp_path, ("heartbeat_loss@300:node=2",))
    assert res.fault.reason == "heartbeat_lost" and "node 2" in res.fault.detail
    assert_group_stop(res, profile)


def test_torque_saturated_too_long(profile, build, tmp_path):
    d = C.profile_to_dict(profile)
    d["control"]["torque_limit_nm"] = [2.5, 2.5, 2.5]
    d["limits"]["task_mass_estimate_kg"] = 1.0  # let the (estimated) check before motion pass
    d["limits"]["saturation_time_s"] = 0.005
    d["limits"]["following_error_mm"] = 50.0
    p = tmp_path / "weak.yaml"
    p.write_text(yaml.safe_dump(d))
    weak = C.load_profile(p)
    res = run(weak, build, C.load_trajectory("line"), tmp_path, ())
    assert res.fault.reason == "torque_saturation"
    assert_group_stop(res, weak)


def test_cli_prints_the_reason_and_exits_1(tmp_path, capsys):
    rc = main(["track", "line", "--output", str(tmp_path / "x.mcap"), "--fault", "drive_fault@2000:node=1,code=0x4310",
               "--standalone"])
    assert rc == 1
    out = capsys.readouterr().out
    assert "FAULT           drive_fault: node 1: 0x4310 excess temperature, drive" in out


# ------------------------------------------------------------------ loop checks, deterministic
def states_along(points, g=K.NOMINAL, t0=0.0, dt=1e-3, jump=None):
    q = K.inverse(g, np.asarray(points), check=False)
    out = []
    for k, qq in enumerate(q):
        if jump is not None and k >= jump[0]:
            qq = qq + np.array([jump[1], 0, 0])
        out.append(JointState(t0 + k * dt, tuple(float(v) for v in qq), (math.nan,) * 3, (math.nan,) * 3,
                              (0, 0, 0), (0x0237,) * 3, (True, True, True)))
    return out


def loop_on(states, profile):
    """A loop over recorded states, enabled the way every caller enables: a request, then
    cycles until the HAL confirms.  Returns the loop and the next cycle's index."""
    hw = ReplayHardware(states)
    hw.configure()
    loop = ControlLoop(hw, profile)
    from test_supervision import cycle_until_holding

    return loop, cycle_until_holding(loop)


def test_leaving_the_workspace_faults(profile):
    pts = [(0.29 + 0.0002 * k, 0.25) for k in range(1500)]  # creeps to x = 0.59 m, past the box
    loop, k0 = loop_on(states_along(pts), profile)
    for k in range(k0, 1400):
        loop.step(k * 1e-3)
        if loop.mode is Mode.FAULT:
            break
    assert loop.fault.reason in ("workspace", "following_error", "singularity")
    assert loop.hw.state.value == "fault"


def test_nearing_a_singularity_faults(profile):
    d = C.profile_to_dict(profile)
    d["limits"]["workspace_x_mm"] = [0, 600]
    d["limits"]["following_error_mm"] = 100
    d["limits"]["following_error_per_m_s_mm"] = 0
    d["limits"]["saturation_time_s"] = 10
    prof = C._validate(C.RobotProfile, d, "test")
    pts = [(0.44 + 0.00005 * k, 0.25) for k in range(1300)]  # toward chain 1 stretched out (x = 0.488)
    loop, k0 = loop_on(states_along(pts), prof)
    for k in range(k0, 1300):
        loop.step(k * 1e-3)
        if loop.mode is Mode.FAULT:
            break
    assert loop.fault.reason == "singularity"


def test_streak_of_missed_cycles_faults(profile):
    loop, k0 = loop_on(states_along([(0.29, 0.25)] * 100), profile)
    for k in range(k0, k0 + 30):
        loop.step(k * 1e-3, lateness=0.0, missed=1 if k >= k0 + 4 else 0)
        if loop.mode is Mode.FAULT:
            break
    assert loop.fault.reason == "missed_cycles"
    assert loop.fault.detail == f"{profile.limits.missed_cycle_streak} late cycles in a row"
    assert k == k0 + 3 + profile.limits.missed_cycle_streak


def test_isolated_missed_cycles_are_only_counted(profile):
    loop, k0 = loop_on(states_along([(0.29, 0.25)] * 100), profile)
    for k in range(k0, k0 + 59):
        loop.step(k * 1e-3, missed=1 if k % 5 == 0 else 0)
    assert loop.mode is Mode.HOLD and loop.missed == 12


# ------------------------------------------------------------------ checks before motion
def test_unreachable_trajectory_is_refused_before_motion(tmp_path, capsys):
    d = yaml.safe_load(open("profiles/trajectories/line.yaml"))
    d["path"]["end_m"] = [0.49, 0.25]
    p = tmp_path / "far.yaml"
    p.write_text(yaml.safe_dump(d))
    log = tmp_path / "far.mcap"
    assert main(["track", str(p), "--output", str(log), "--standalone"]) == 2
    err = capsys.readouterr().err
    assert "trajectory rejected before any motion" in err and "mm" in err
    lg = LogFile(log)
    assert lg.count("/command") == 0  # nothing moved


def test_too_fast_trajectory_names_the_limit(tmp_path, capsys):
    d = yaml.safe_load(open("profiles/trajectories/line.yaml"))
    d["motion"]["max_velocity_m_s"] = 0.9
    d["motion"]["max_acceleration_m_s2"] = 30
    p = tmp_path / "fast.yaml"
    p.write_text(yaml.safe_dump(d))
    assert main(["track", str(p), "--output", str(tmp_path / "x.mcap"), "--standalone"]) == 2
    err = capsys.readouterr().err
    assert "speed 0.900 m/s exceeds limits.max_velocity_m_s = 0.5" in err and "O = (" in err
    # --json names the limit as its field, as a configuration error names its key
    assert main(["track", str(p), "--output", str(tmp_path / "y.mcap"), "--standalone", "--json"]) == 2
    out = json.loads(capsys.readouterr().out)
    assert out["kind"] == "planning" and out["field"] == "limits.max_velocity_m_s", out
    assert not (tmp_path / "y.mcap").exists() or LogFile(tmp_path / "y.mcap").count("/command") == 0


def test_every_planning_error_names_its_field(tmp_path, capsys):
    """Outside the workspace, unreachable, too fast for a joint, a polyline that turns back,
    zero length: check --json gives each file's field (the key that bounds it)."""
    base = yaml.safe_load(open("profiles/trajectories/line.yaml"))
    cases = {
        "limits.workspace_x_mm": lambda d: d["path"].update(end_m=[0.70, 0.25]),
        "limits.workspace_y_mm": lambda d: d["path"].update(end_m=[0.29, 0.01]),
        "limits.max_acceleration_m_s2": lambda d: d["motion"].update(max_acceleration_m_s2=150.0),
        "path.points_m[1]": lambda d: d.update(path={"kind": "polyline", "points_m": [[0.25, 0.25], [0.30, 0.25],
                                                                                     [0.26, 0.25]]},
                                               motion=dict(d["motion"], stop_at_corners=False)),
        # repeated points: the index is the file's, not the de-duplicated list's
        "path.points_m[2]": lambda d: d.update(path={"kind": "polyline", "points_m": [
            [0.20, 0.22], [0.20, 0.22], [0.24, 0.22], [0.24, 0.22], [0.20, 0.22], [0.20, 0.26]]},
            motion=dict(d["motion"], stop_at_corners=False)),
    }
    files = []
    for k, (fld, edit) in enumerate(cases.items()):
        d = yaml.safe_load(yaml.safe_dump(base))
        edit(d)
        f = tmp_path / f"t{k}.yaml"
        f.write_text(yaml.safe_dump(d))
        files.append((str(f), fld))
    assert main(["check", *[f for f, _ in files], "--json"]) == 2
    got = {r["file"]: r for r in json.loads(capsys.readouterr().out)["files"]}
    for f, fld in files:
        assert got[f]["kind"] == "planning" and got[f]["field"] == fld, (fld, got[f])


# ------------------------------------------------------------------ recovery
def test_fault_reset_and_re_enable_start_at_the_measured_pose(profile, build):
    rig = build_rig(profile, build, faults=FaultScript([FaultEvent.parse("drive_fault@100:node=3,code=0x2310")]))
    try:
        rig.hardware.configure()
        loop = ControlLoop(rig.hardware, profile)
        runner = Runner(loop, lockstep=True)
        runner.run(lambda: loop.cycle >= 5)
        loop.enable(runner.now)
        runner.run(lambda: loop.mode is Mode.FAULT, max_s=1.0)
        assert loop.fault.reason == "drive_fault"
        runner.run(lambda: False, max_s=0.2)  # the quick stop runs out
        with pytest.raises(SafetyFault, match="fault_active: reset the fault before enabling"):
            loop.enable(runner.now)  # a fault needs an explicit reset
        loop.reset_fault(runner.now)
        assert loop.mode is Mode.IDLE and loop.fault is None
        assert rig.sim.states() == (cia402.State.SWITCH_ON_DISABLED,) * 3  # bit 7 rising edge cleared it
        runner.run(lambda: False, max_s=0.01)
        loop.enable(runner.now)
        assert loop.mode is Mode.HOLD
        assert loop.hold == pytest.approx((loop.last.x, loop.last.y), abs=1e-5)
        taus = []
        loop.listeners.append(lambda lp, now, js, est: taus.append(max(map(abs, lp.pd.compute(
            est, lp.hold[0], lp.hold[1], 0.0, 0.0).tau))))
        runner.run(lambda: len(taus) >= 3, max_s=0.1)
        assert max(taus) < 0.5  # no jump
        assert loop.mode is Mode.HOLD
    finally:
        rig.close()


# ------------------------------------------------------------------ signals and kills
def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT)
    return env


def test_sigterm_mid_motion_finishes_the_log(tmp_path):
    traj = tmp_path / "long.yaml"
    d = yaml.safe_load(open("profiles/trajectories/line.yaml"))
    d["repeats"] = 60
    traj.write_text(yaml.safe_dump(d))
    log = tmp_path / "term.mcap"
    errf = open(tmp_path / "stderr.txt", "w+")
    p = subprocess.Popen(RPMCTL + ["track", str(traj), "--output", str(log), "--standalone", "--json"],
                         cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=errf, text=True)
    # mid-motion, however long the start took on a loaded machine: the log has a few hundred
    # cycles in it (the tracking starts ~50 cycles into the log; the run lasts ~90 000)
    deadline = time.time() + 60
    while time.time() < deadline and (not log.exists() or log.stat().st_size < 300_000) and p.poll() is None:
        time.sleep(0.05)
    assert p.poll() is None and log.exists() and log.stat().st_size >= 300_000, \
        "not in motion: " + open(tmp_path / "stderr.txt").read()[-2000:]
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=60)
    err = open(tmp_path / "stderr.txt").read()[-2000:]
    s = json.loads(out)
    assert s["fault"] is None and s["outcome"] == "stopped (signal)", (s, err)
    assert p.returncode == 130, err  # stopped by a signal: 128 + SIGINT's number, as shells report it
    with open(log, "rb") as f:
        r = make_reader(f)
        assert r.get_summary() is not None
        msgs = [json.loads(m.data)["message"] for _, _, m in r.iter_messages(topics=["/events"])]
    assert any("ramped stop: signal" in m for m in msgs) and any("drives disabled" in m for m in msgs)


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    log = tmp_path / "kill.mcap"
    traj = tmp_path / "long.yaml"
    d = yaml.safe_load(open("profiles/trajectories/line.yaml"))
    d["repeats"] = 20
    traj.write_text(yaml.safe_dump(d))
    errf = open(tmp_path / "stderr.txt", "w+")
    p = subprocess.Popen(RPMCTL + ["track", str(traj), "--output", str(log), "--standalone", "--realtime"],
                         cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=errf)
    deadline = time.time() + 30
    while time.time() < deadline and (not log.exists() or log.stat().st_size < 100_000) and p.poll() is None:
        time.sleep(0.05)
    time.sleep(1.5)
    assert p.poll() is None, "the run ended before the kill: " + open(tmp_path / "stderr.txt").read()[-2000:]
    kill_ns = time.time_ns()
    p.kill()
    p.wait(10)
    from mcap.reader import make_reader

    deadline = time.time() + 10
    while True:  # the recorder's writer process finishes the file itself after its parent died
        try:
            with open(log, "rb") as f:
                if make_reader(f).get_summary() is not None:
                    break
        except Exception:
            pass
        assert time.time() < deadline, "the writer process did not finish the log"
        time.sleep(0.05)
    lg = LogFile(log)
    assert lg.truncated is None
    last = max(t for t, _ in lg.by_topic["/joint_state"])
    assert kill_ns - last < 1.0e9, (kill_ns - last) / 1e9  # only what was not yet sent is lost: under a second


def test_host_death_the_drives_stop_by_themselves(tmp_path):
    """Daemon and simulator in separate processes; SIGKILL the controlling process."""
    prof = yaml.safe_load(open("profiles/robot.yaml"))
    prof["drives"] = str(ROOT / "profiles" / "drives.yaml")
    prof["bus"]["eds"] = str(ROOT / "profiles" / "drive.eds")  # the profile is written elsewhere
    # 250 Hz: the drives apply the RPDO at the next SYNC (4 ms later), and the paper's gains
    # (tuned at 1 kHz) are unstable with that delay; these hold and track the line
    prof["control"].update(rate_hz=250, velocity_filter_hz=60, kp_n_per_m=[10000, 10000], kv_n_s_per_m=[120, 120])
    sim = subprocess.Popen(RPMCTL + ["sim", "--listen", "127.0.0.1:0"], cwd=ROOT, env=_env(),  # 0: a free port
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    import queue
    import threading

    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in sim.stdout], daemon=True).start()

    def next_line(timeout):
        try:
            return lines.get(timeout=timeout)
        except queue.Empty:
            return None

    try:
        ready = next_line(60)
        assert ready is not None and "ready" in ready, ready
        port = int(ready.split(" on socketcand ")[1].split()[0].rpartition(":")[2])  # the one it took
        prof["bus"].update(interface="socketcand", channel="can0", options={"host": "127.0.0.1", "port": port,
                                                                             "tcp_tune": True}, simulate=False,
                           tpdo_wait_fraction=0.8, stale_cycles_fault=10)  # frames cross processes over TCP
        pfile = tmp_path / "sock.yaml"
        pfile.write_text(yaml.safe_dump(prof))
        traj = tmp_path / "long.yaml"
        d = yaml.safe_load(open("profiles/trajectories/line.yaml"))
        d["repeats"] = 30
        traj.write_text(yaml.safe_dump(d))
        ctl_err = open(tmp_path / "ctl-stderr.txt", "w+")
        ctl = subprocess.Popen(RPMCTL + ["track", str(traj), "--profile", str(pfile), "--output",
                                         str(tmp_path / "h.mcap"), "--standalone"], cwd=ROOT, env=_env(),
                               stdout=subprocess.DEVNULL, stderr=ctl_err)
        enabled = 0
        seen = []
        while enabled < 3:
            line = next_line(60)
            assert line is not None, (seen[-5:], open(tmp_path / "ctl-stderr.txt").read()[-2000:])
            seen.append(line)
            enabled += "OPERATION ENABLED" in line
        time.sleep(1.0)
        ctl.kill()
        t_kill = time.monotonic()
        ctl.wait(5)
        faults = {}
        after = []
        while len(faults) < 3 and time.monotonic() - t_kill < 10.0:  # (early exit; the times are the simulator's)
            line = next_line(0.5)
            if line:
                after.append(line)
            # "<sim time> node <n>: FAULT REACTION ACTIVE error 0x8700": the drive's own state report.
            # Whichever supervision fires first (SYNC loss 0x8700 after a few periods with 0x1006
            # set, or the heartbeat consumer 0x8130): the drive stops by itself.
            words = line.split() if line else []
            if (len(words) > 3 and words[0].replace(".", "", 1).isdigit() and "FAULT" in line
                    and ("0x8130" in line or "0x8700" in line)):
                faults.setdefault(words[2], float(words[0]))
        assert len(faults) == 3, (seen[-5:], after, open(tmp_path / "ctl-stderr.txt").read()[-1500:])
        consumer = prof["bus"]["master_heartbeat_ms"] * prof["bus"]["heartbeat_timeout_factor"] / 1000
        for t in faults.values():  # a safety bound: the drives stop by themselves within their consumer time
            assert t - t_kill < consumer + 0.15, ({n: round(t - t_kill, 3) for n, t in faults.items()}, consumer)
    finally:
        sim.terminate()
        sim.wait(10)
