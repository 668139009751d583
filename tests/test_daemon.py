"""`rpmctl serve` as a subprocess against the simulator: the notify protocol, the control
socket, jobs, signals, bad requests, and daemon and simulator in separate processes."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from rpmctl.client import DaemonClient
from rpmctl.client import wait_ready as wait_ready_

ROOT = Path(__file__).resolve().parent.parent
RPMCTL = [sys.executable, "-m", "rpmctl.cli"]


class NotifySocket:
    """Stands in for systemd: a Unix datagram socket collecting sd_notify messages."""

    def __init__(self, path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.messages = []
        self._stop = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        while not self._stop.is_set():
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except socket.timeout:
                continue
            except OSError:
                return

    def wait_for(self, needle, timeout=60.0):
        t = time.monotonic()
        while time.monotonic() - t < timeout:
            if any(needle in m for m in self.messages):
                return True
            time.sleep(0.05)
        return False

    def close(self):
        self._stop.set()
        self.sock.close()


class Drain:
    """A child's stderr read as it comes, by a thread: a pipe nobody reads fills up (64 KiB)
    and then blocks the daemon's next log call, its loop thread's included."""

    def __init__(self, stream):
        self.lines = []
        self._t = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._t.start()

    def _run(self, stream):
        for line in stream:
            self.lines.append(line)

    def text(self):
        return "".join(self.lines)

    def wait_for(self, needle, timeout=60.0):
        """True once a line with ``needle`` has been logged (early exit), False after ``timeout``."""
        t = time.monotonic()
        while time.monotonic() - t < timeout:
            if any(needle in ln for ln in list(self.lines)):
                return True
            time.sleep(0.05)
        return False

    def finish(self, timeout=20.0):
        """Everything the process wrote, once it has exited (its end of the pipe closed)."""
        self._t.join(timeout)
        return self.text()


def stopped(p, timeout=30.0):
    """Wait for the daemon to exit; its whole stderr."""
    p.wait(timeout)
    return p.err.finish()


@pytest.fixture
def daemon(tmp_path):
    procs = []

    def start(config="250hz", extra_env=None, service=None, wait_ready=True):
        """config: a service config file, "250hz" (the test profile: more slack for a loaded
        machine) or None (the built-in default: nominal profile at 1 kHz)."""
        sock = tmp_path / "control.sock"
        if config == "250hz":
            config = tmp_path / "svc.yaml"
            config.write_text(yaml.safe_dump({"profile": str(ROOT / "tests/data/profile-service.yaml"),
                                              "socket": str(sock), "log_dir": str(tmp_path),
                                              "max_request_bytes": 65536, **(service or {})}))
        notify = NotifySocket(tmp_path / f"notify{len(procs)}.sock")
        env = dict(os.environ, PYTHONPATH=str(ROOT), NOTIFY_SOCKET=notify.path, WATCHDOG_USEC="400000")
        env.update(extra_env or {})
        args = RPMCTL + ["serve", "--socket", str(sock)] + (["--config", str(config)] if config else [])
        p = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        p.err = Drain(p.stderr)
        procs.append((p, notify))
        assert notify.wait_for("READY=1"), p.err.finish() if p.poll() is not None else "no READY=1: " + p.err.text()[-2000:]
        if wait_ready:
            wait_ready_(str(sock), 60.0)
        return p, notify, str(sock)

    yield start
    for p, notify in procs:
        if p.poll() is None:
            p.kill()
            p.wait(10)
        notify.close()


def ask(sock, req):
    c = DaemonClient(sock, timeout=30)
    try:
        return c.request(req)
    finally:
        c.close()


def ok(reply, **expect):
    """The reply says ok (else fail with its error, not a KeyError), with these values."""
    assert reply.get("ok") is True, f"refused or failed: {reply.get('error') or reply}"
    for k, v in expect.items():
        assert reply.get(k) == v, f"{k} = {reply.get(k)!r}, expected {v!r}; reply {reply}"
    return reply


def track_req(path, **kw):
    """A track request as the CLI sends it: the trajectory's content."""
    path = Path(path)
    return {"cmd": "track", "name": path.name, "trajectory": path.read_text(), **kw}


def job_replies(c, req):
    """Send a job; its replies up to the final one (done, rejected or a refusal)."""
    c.send(req)
    got = []
    for r in c.replies():
        got.append(r)
        if r.get("event") in ("done", "rejected") or (r.get("ok") is False and "event" not in r):
            break
    return got


def started(got):
    assert got and got[0].get("event") == "started", f"the job did not start: {got[-1] if got else 'no reply'}"
    return got[0]


def long_line(tmp_path, repeats):
    d = yaml.safe_load(open(ROOT / "profiles/trajectories/line.yaml"))
    d["repeats"] = repeats
    p = tmp_path / f"line{repeats}.yaml"
    p.write_text(yaml.safe_dump(d))
    return str(p)


def test_ready_watchdog_status_and_inactive_start(daemon):
    p, notify, sock = daemon(config=None)
    assert notify.wait_for("WATCHDOG=1")
    assert notify.wait_for("STATUS=")
    st = ask(sock, {"cmd": "status"})
    assert st["ok"] and st["state"] == "inactive" and st["simulator"] is True
    assert oct(os.stat(sock).st_mode & 0o777) == "0o660"


def test_status_carries_what_commissioning_found_at_the_start(daemon, tmp_path):
    """A service user sees a stored torque offset the master cleared in status, not only in the journal."""
    from rpmctl_profiles import PROFILES_DIR

    d = yaml.safe_load((PROFILES_DIR / "sim" / "table1.yaml").read_text())
    for k in range(3):
        d["drives"][k]["eds"] = str(PROFILES_DIR / "sim" / "drive-a.eds")
    d["drives"][1]["torque_offset_permille"] = 200
    (tmp_path / "b.yaml").write_text(yaml.safe_dump(d))
    p, notify, sock = daemon(service={"sim_build": str(tmp_path / "b.yaml")})
    st = ask(sock, {"cmd": "status"})
    assert any(w.startswith("node 2 (joint2): 0x60B2 torque offset was 200 per mille")
               for w in st["commissioning_warnings"]), st
    from rpmctl.commands import status_lines

    assert any("WARNING   commissioning: node 2 (joint2): 0x60B2" in ln for ln in status_lines(st))


def test_jobs_over_the_control_socket(daemon, tmp_path):
    p, notify, sock = daemon()
    c = DaemonClient(sock, timeout=60)
    ok(c.request({"cmd": "enable"}), state="holding")
    got = job_replies(c, track_req(ROOT / "profiles/trajectories/line.yaml", output=str(tmp_path / "j.mcap")))
    started(got)
    done = ok(got[-1], event="done", outcome="completed", fault=None)
    assert any(r.get("event") == "progress" for r in got), got
    assert max(done["max_error_mm"]) < 3.0 and done["path_cycles"] > 100
    lp = done["loop"]  # this job's cycles, as a standalone track reports its run's
    assert lp["cycles"] >= done["cycles"] > 0 and lp["lateness_us"]["p99"] is not None, lp
    assert lp["missed_cycles"] == done["missed_cycles"] and lp["compute_us"]["p50"] > 0, (lp, done)
    assert [d["state"] for d in done["drives_after"]] == ["OPERATION ENABLED"] * 3
    with open(tmp_path / "j.mcap", "rb") as f:
        assert make_reader(f).get_summary() is not None
    # the job's log begins with the loop holding (enabled before it opened): replay holds there
    # first, then recomputes every command; what differs is the joint-rate filter's state from
    # before the log, decayed to nothing (it refused the plan: "a plan starts only in HOLD")
    from rpmctl.replay import replay

    s = replay(tmp_path / "j.mcap").summary
    assert s["began_holding"] and s["diverged"] == [] and s["faults"] == [], s
    assert s["commands_compared"] == s["cycles"] and max(s["max_abs_diff_nm"]) < 1e-9, s
    ok(ask(sock, {"cmd": "status"}), state="holding")  # enabled and idle: holds position
    ok(c.request({"cmd": "disable"}), state="inactive")
    c.close()


def test_bad_requests_never_harm_the_daemon(daemon):
    p, notify, sock = daemon()
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    raw.connect(sock)
    f = raw.makefile("rwb")
    for line, needle in ((b"this is not json\n", b"malformed request"), (b"[1, 2]\n", b"expected an object"),
                         (b'{"cmd": 7}\n', b"expected an object"), (b'{"cmd": "fly"}\n', b"unknown cmd"),
                         (b'{"cmd": "track"}\n', b"key 'name' is required"),
                         (b'{"cmd": "track", "file": "/nonexistent.yaml"}\n', b"unknown key 'file'"),
                         (b'{"cmd": "enable", "speed": "max", "__class__": 1}\n', b"unknown key 'speed'"),
                         (b'{"cmd": "calibrate", "path": "grid", "seed": "x"}\n', b"key 'seed'"),
                         (b'{"cmd": "track", "name": "x", "trajectory": "path: [1"}\n', b"not valid YAML")):
        f.write(line)
        f.flush()
        assert needle in f.readline(), line
    f.write(b'{"cmd": "status", "pad": "' + b"x" * 70000 + b'"}\n')
    f.flush()
    assert b"exceeds the limit" in f.readline()
    raw.close()
    assert ask(sock, {"cmd": "status"})["ok"]
    assert p.poll() is None


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payload=st.one_of(st.binary(max_size=300).map(lambda b: b.replace(b"\n", b" ")),
                         st.dictionaries(st.sampled_from(["cmd", "file", "data", "output", "seed", "x"]),
                                         st.one_of(st.none(), st.integers(), st.text(max_size=20),
                                                   st.sampled_from(["status", "stop", "fly", "identify"])),
                                         max_size=4).map(lambda d: json.dumps(d).encode())))
def test_fuzzed_requests_get_a_reply(fuzz_daemon, payload):
    p, sock = fuzz_daemon
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    raw.settimeout(10)
    raw.connect(sock)
    f = raw.makefile("rwb")
    f.write(payload + b"\n")
    f.flush()
    reply = json.loads(f.readline())
    raw.close()
    assert isinstance(reply, dict) and "ok" in reply or "state" in reply
    assert p.poll() is None


@pytest.fixture
def fuzz_daemon(tmp_path):
    """One daemon for the fuzz test only (a daemon left running would load the later tests)."""
    sock = str(tmp_path / "c.sock")
    cfg = tmp_path / "fuzz.yaml"
    cfg.write_text(yaml.safe_dump({"profile": str(ROOT / "tests/data/profile-service.yaml"), "socket": sock,
                                   "log_dir": str(tmp_path)}))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen(RPMCTL + ["serve", "--config", str(cfg)], cwd=ROOT, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_ready_(sock, 60.0)  # answering status (a socket file alone may not accept yet)
    yield p, sock
    p.kill()
    p.wait(10)


def test_one_client_holds_motion(daemon, tmp_path):
    p, notify, sock = daemon()
    a = DaemonClient(sock, timeout=60)
    a.send(track_req(long_line(tmp_path, 20), output=str(tmp_path / "a.mcap")))  # (the estop ends it)
    started([next(a.replies())])
    r = ask(sock, {"cmd": "enable"})
    assert not r["ok"] and "held by another client" in r["error"], r
    st = ask(sock, {"cmd": "status"})
    assert st["state"] in ("inactive", "enabling", "holding", "moving") and st["job"]["kind"] == "track", st
    ok(ask(sock, {"cmd": "estop"}))  # anyone may stop the robot
    for r in a.replies():
        if r.get("event") == "done":
            break
    a.close()
    assert r["fault"]["reason"] == "estop" and r["outcome"] == "stopped (estop)", r
    assert ask(sock, {"cmd": "status"})["state"] == "fault"
    assert ask(sock, {"cmd": "enable"})["ok"] is False  # a fault needs an explicit reset
    assert ask(sock, {"cmd": "reset"})["state"] == "inactive"


def test_sigterm_during_motion(daemon, tmp_path):
    p, notify, sock = daemon()
    log = tmp_path / "t.mcap"
    a = DaemonClient(sock, timeout=60)
    a.send(track_req(long_line(tmp_path, 20), output=str(log)))
    first = next(a.replies())
    assert first.get("event") == "started", (first, ask(sock, {"cmd": "status"}).get("fault"))
    wait_state(sock, "moving")  # during motion, however long the start took
    p.send_signal(signal.SIGTERM)
    assert p.wait(30) == 0, p.err.finish()[-2000:]
    assert notify.wait_for("STOPPING=1", 20)
    with open(log, "rb") as f:
        r = make_reader(f)
        assert r.get_summary() is not None
        msgs = [json.loads(m.data)["message"] for _, _, m in r.iter_messages(topics=["/events"])]
    assert any("ramped stop: SIGTERM" in m for m in msgs), msgs
    a.close()


def test_sighup_reloads_when_idle_and_refuses_in_motion(daemon, tmp_path):
    p, notify, sock = daemon()
    p.send_signal(signal.SIGHUP)  # the reload runs on a thread: tear down, bring up again
    assert p.err.wait_for("configuration reloaded"), p.err.text()[-2000:]
    wait_ready_(sock, 60.0)
    r = ask(sock, {"cmd": "enable"})
    assert r["ok"], r
    p.send_signal(signal.SIGHUP)
    assert p.err.wait_for("reload refused"), p.err.text()[-2000:]
    p.send_signal(signal.SIGTERM)
    err = stopped(p)
    assert "configuration reloaded" in err and "reload refused" in err
    # the journal says why it stopped and how it left the drives
    assert "SIGTERM: stopping" in err, err[-2000:]
    assert "stopped: drives 1: SWITCH ON DISABLED, 2: SWITCH ON DISABLED, 3: SWITCH ON DISABLED" in err, err[-2000:]


@pytest.mark.parametrize("transport", ["socketcand", "rpmctl-sim"])
def test_daemon_and_simulator_in_separate_processes(daemon, tmp_path, transport):
    """``rpmctl sim`` in its own process, reached by python-can's socketcand interface (text
    over TCP) or by rpmctl's own interface rpmctl-sim (binary frames over a Unix socket)."""
    wire = str(tmp_path / "sim.sock")
    sim = subprocess.Popen(RPMCTL + ["sim", "--listen", "127.0.0.1:0", "--wire", wire], cwd=ROOT,  # 0: a free port
                           env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE, text=True)
    try:
        port = sim_port(sim)
        prof = yaml.safe_load(open(ROOT / "profiles/robot.yaml"))
        prof["drives"] = str(ROOT / "profiles/drives.yaml")
        prof["bus"]["eds"] = str((ROOT / "profiles" / prof["bus"].get("eds", "drive.eds")).resolve())
        prof["control"].update(rate_hz=250, velocity_filter_hz=60, kp_n_per_m=[10000, 10000], kv_n_s_per_m=[150, 150])
        if transport == "socketcand":
            prof["bus"].update(interface="socketcand", channel="can0", options={"host": "127.0.0.1", "port": port,
                                                                                 "tcp_tune": True})
        else:
            prof["bus"].update(interface="rpmctl-sim", channel=wire, options={})
        # frames cross processes on a host whose stalls reach both processes and the loop (tens of
        # ms here: 88 ms once in a CI run beside two busy loops, the stall fault; 60 ms once on an
        # idle machine, then a following error of 13 mm): what this test checks is the path, so a
        # host stall of up to 0.5 s is allowed before a fault (200 ms of stale TPDOs, 30 mm of error;
        # those faults and the stall fault have their own tests on the lockstep and real-time paths)
        prof["bus"].update(simulate=False, tpdo_wait_fraction=0.8, stale_cycles_fault=50)
        prof["limits"].update(max_stall_s=0.5, following_error_mm=30.0, missed_cycle_streak=200)
        pf = tmp_path / "robot.yaml"
        pf.write_text(yaml.safe_dump(prof))
        cfg = tmp_path / "rpmctl.yaml"
        cfg.write_text(yaml.safe_dump({"profile": str(pf), "socket": str(tmp_path / "x.sock"),
                                       "log_dir": str(tmp_path)}))
        p, notify, sock = daemon(config=cfg)
        st = ask(sock, {"cmd": "status"})
        assert st["simulator"] is False and st["state"] == "inactive"
        c = DaemonClient(sock, timeout=60)
        ok(c.request({"cmd": "enable"}), state="holding")
        got = job_replies(c, track_req(ROOT / "profiles/trajectories/line.yaml"))
        c.close()
        started(got)
        ok(got[-1], outcome="completed")
    finally:
        sim.terminate()
        sim.wait(10)


def sim_port(sim) -> int:
    """The port ``rpmctl sim --listen 127.0.0.1:0`` took, from its ready line; its further
    output (a line per drive state change) is read on by a thread, so that it never blocks."""
    line = sim.stdout.readline()
    assert "ready" in line, line
    threading.Thread(target=lambda: [None for _ in sim.stdout], daemon=True).start()
    return int(line.split(" on socketcand ")[1].split()[0].rpartition(":")[2])


def wait_state(sock, state, timeout=60.0):
    """The daemon's status once it says ``state`` (early exit); failing after ``timeout``."""
    t_end = time.monotonic() + timeout
    while True:
        st = ask(sock, {"cmd": "status"})
        if st["state"] == state:
            return st
        assert time.monotonic() < t_end, f"not {state} within {timeout} s: {st}"
        time.sleep(0.05)


def _mini_path() -> str:
    """The mini calibration path with 16 stations instead of 12: the daemon runs in real time on a
    shared host, and a station whose window a host stall swallows is left out (12 leave none to spare)."""
    return (ROOT / "tests/data/calibration_mini.yaml").read_text().replace("count: 12", "count: 16")


def test_calibrate_through_the_daemon(daemon, tmp_path):
    p, notify, sock = daemon()
    c = DaemonClient(sock, timeout=120)
    got = job_replies(c, {"cmd": "calibrate", "path": _mini_path(),
                          "validation": (ROOT / "tests/data/validation_mini.yaml").read_text(),
                          "output": str(tmp_path / "cal.yaml")})
    c.close()
    started(got)
    done = got[-1]
    assert done["event"] == "done" and done["outcome"] == "completed", done
    assert "error" not in done, done
    assert set(done["parameters"]) >= {"l_a1_mm", "dq_a3_rad"} and (tmp_path / "cal.yaml").exists()
    assert done["aj_rmse_rad"]["identified"] < done["aj_rmse_rad"]["nominal"]
    assert ask(sock, {"cmd": "status"})["state"] == "inactive"  # no torque after a calibration
    # the journal names the job by the path's name:, not by its whole YAML text
    assert p.err.wait_for("job 1 (calibrate) started: calibration-mini (path sent by the client)"), p.err.text()[-2000:]
    assert "kind: grid" not in p.err.text(), p.err.text()[-2000:]


def test_a_stop_during_the_identification_ends_the_job_stopped_and_frees_the_worker(daemon, tmp_path):
    """The paths driven and the drives off again, the identification runs in the daemon's worker
    (the paper's settings: about 6 s more here).  A stop on the control socket then ends the
    job "stopped (client)" with no profile written (fails if the stop is not watched during
    the identification: the job completes), and the next calibration completes."""
    p, notify, sock = daemon()
    mini = {"path": _mini_path(),
            "validation": (ROOT / "tests/data/validation_mini.yaml").read_text()}
    c = DaemonClient(sock, timeout=120)
    c.send({"cmd": "calibrate", **mini, "paper_settings": True, "maxiter": 100000, "output": str(tmp_path / "slow.yaml")})
    wait_state(sock, "moving")
    t_end = time.monotonic() + 120
    while True:  # the collection done: inactive again with the job still running
        st = ask(sock, {"cmd": "status"})
        if st["state"] == "inactive" and st["job"] is not None:
            break
        assert st["job"] is not None, f"the job ended before its identification could be stopped: {st['last_result']}"
        assert time.monotonic() < t_end, f"the paths did not end within 120 s: {st}"
        time.sleep(0.02)
    ok(ask(sock, {"cmd": "stop"}))
    got = []
    for r in c.replies():
        got.append(r)
        if r.get("event") in ("done", "rejected"):
            break
    c.close()
    done = got[-1]
    assert done["event"] == "done" and done["outcome"] == "stopped (client)", done
    assert "stopped during the identification" in done.get("error", ""), done
    assert not (tmp_path / "slow.yaml").exists()
    # the daemon and its worker take the next calibration
    c = DaemonClient(sock, timeout=120)
    got = job_replies(c, {"cmd": "calibrate", **mini, "output": str(tmp_path / "cal.yaml")})
    c.close()
    assert got[-1]["event"] == "done" and got[-1]["outcome"] == "completed", got[-1]
    assert (tmp_path / "cal.yaml").exists()


# ------------------------------------------------------------------ issue 19: readiness, protocol, clients
def test_enable_at_the_first_instant_holds_the_measured_pose_or_is_refused(tmp_path):
    """10 of 10: `enable` sent the moment the socket accepts never faults and never holds
    anything but the measured pose (or is refused: not ready)."""
    cfg = tmp_path / "svc.yaml"
    sock = str(tmp_path / "first.sock")
    cfg.write_text(yaml.safe_dump({"profile": str(ROOT / "tests/data/profile-service.yaml"), "socket": sock,
                                   "log_dir": str(tmp_path)}))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    outcomes = []
    for attempt in range(10):
        errf = open(tmp_path / f"stderr{attempt}.txt", "w+")
        p = subprocess.Popen(RPMCTL + ["serve", "--config", str(cfg)], cwd=ROOT, env=env,
                             stdout=subprocess.DEVNULL, stderr=errf, text=True)
        p.stderr_text = lambda errf=errf: open(errf.name).read()[-2000:]
        try:
            t0 = time.monotonic()
            while True:  # the first instant the socket accepts
                try:
                    c = DaemonClient(sock, timeout=30)
                    break
                except Exception:
                    assert p.poll() is None and time.monotonic() - t0 < 60, p.stderr_text() if p.poll() else "no socket"
                    time.sleep(0.001)
            r = c.request({"cmd": "enable"})
            first = r
            while not r["ok"]:  # refused: not ready; then again, as fast as possible, until accepted
                assert "not ready" in r["error"] and r["ready"] is False and r["not_ready"], r
                st = ask(sock, {"cmd": "status"})
                assert st["state"] in ("starting", "inactive") and st.get("fault") is None, st
                assert time.monotonic() - t0 < 60, r
                r = c.request({"cmd": "enable"})
            c.close()
            assert r["state"] == "holding" and r["hold_mm"] == r["position_mm"], r
            time.sleep(0.5)
            st = ask(sock, {"cmd": "status"})
            assert st["state"] == "holding" and st["fault"] is None, st
            assert max(abs(a - b) for a, b in zip(st["position_mm"], r["hold_mm"])) < 1.0, (st, r)
            outcomes.append("held" if first["ok"] else "refused, then held")
        finally:
            p.kill()
            p.wait(10)
            errf.close()
    print(f"enable at the first instant: {outcomes.count('held')} held the measured pose at once, "
          f"{outcomes.count('refused, then held')} refused (not ready), then held it at the first accepted enable")
    assert len(outcomes) == 10, outcomes


def test_status_reports_readiness_and_the_cli_waits_for_it(daemon, capsys):
    p, notify, sock = daemon(wait_ready=False)
    from rpmctl.cli import main

    assert main(["enable", "--socket", sock]) == 0  # waits until ready, then enables
    assert "enable: holding at (" in capsys.readouterr().out
    st = ok(ask(sock, {"cmd": "status"}), ready=True, state="holding")
    assert st["not_ready"] is None
    assert main(["status", "--socket", sock]) == 0
    text = capsys.readouterr().out
    assert text.startswith("rpmctl  holding (simulator, profile ") and "; ready" in text
    assert "  pose      (" in text and "  loop      250 Hz" in text and "OPERATION ENABLED" in text
    assert main(["disable", "--socket", sock]) == 0
    assert "disable: inactive" in capsys.readouterr().out


def test_unknown_keys_and_wrong_types_are_refused_naming_the_key(daemon):
    p, notify, sock = daemon()
    r = ask(sock, {"cmd": "enable", "speed": "max"})
    assert r["ok"] is False and r["field"] == "speed" and "speed" in r["error"], r
    assert ask(sock, {"cmd": "status"})["state"] == "inactive"  # nothing enabled
    r = ask(sock, {"cmd": "calibrate", "path": "grid", "seed": "one"})
    assert r["ok"] is False and r["field"] == "seed", r
    r = ask(sock, {"cmd": "track", "name": "x", "trajectory": "path: {kind: line}", "realtime": "yes"})
    assert r["ok"] is False and r["field"] == "realtime", r


def test_two_hundred_connection_attempts(daemon, tmp_path):
    """At most max_clients are served, the rest get a clear refusal, status still answers
    (idle clients time out), and the loop misses no more cycles than without them."""
    p, notify, sock = daemon(service={"max_clients": 16, "idle_timeout_s": 1.0})
    import select

    ok(ask(sock, {"cmd": "enable"}), state="holding")
    s0 = ask(sock, {"cmd": "status"})
    t0 = time.monotonic()
    time.sleep(2.0)
    s1 = ask(sock, {"cmd": "status"})
    t1 = time.monotonic()
    baseline = s1["missed_cycles"] - s0["missed_cycles"]
    socks, refused = [], 0
    for _ in range(200):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(5)
        for _ in range(500):
            try:
                s.connect(sock)
                break
            except BlockingIOError:  # the listen backlog is full for a moment
                time.sleep(0.002)
        socks.append(s)
    # a refused client gets the refusal, then EOF; a served one nothing, until its idle timeout
    # closes it (EOF alone): each told by what it receives, however late the daemon answers
    served, pending = 0, list(socks)
    deadline = time.monotonic() + 10
    while pending and time.monotonic() < deadline:
        ready, _, _ = select.select(pending, [], [], 0.1)
        for s in ready:
            pending.remove(s)
            data = s.recv(4096)
            if not data:
                served += 1  # accepted, then closed as idle after idle_timeout_s
                continue
            assert b"too many clients" in data and b"max_clients = 16" in data, data
            refused += 1
    served += len(pending)  # accepted and still open (waiting for a request)
    assert served <= 16 and served + refused == 200, (served, refused)
    time.sleep(1.5)  # the idle ones are closed after idle_timeout_s
    s2 = ok(ask(sock, {"cmd": "status"}), state="holding")
    t2 = time.monotonic()
    assert s2["clients"]["refused"] >= 184
    flood = s2["missed_cycles"] - s1["missed_cycles"]
    for s in socks:
        s.close()
    # without clients again, as long as the flood took: the machine's own share of misses, before
    # (scaled to the flood's length) and after (a loaded machine's other work comes and goes)
    time.sleep(t2 - t1)
    s3 = ask(sock, {"cmd": "status"})
    after = s3["missed_cycles"] - s2["missed_cycles"]
    without = max(baseline * (t2 - t1) / (t1 - t0), after)
    print(f"served {served}, refused {refused}; missed cycles: {baseline} in {t1 - t0:.1f} s before, {flood} in "
          f"{t2 - t1:.1f} s during and after, {after} in as long again without clients")
    # the machine's own misses come and go (beside two busy loops: 0-20 in 2.6 s with no client
    # at all, in either window), so the flood may add up to 4 % of its cycles before this fails:
    # what it guards against is the daemon holding the loop (200 refusals at 10 ms of GIL each
    # would be ~500 misses), not this machine's noise
    cycles = (s2["cycles"] + s2["missed_cycles"]) - (s1["cycles"] + s1["missed_cycles"])
    assert flood <= without + 3 + 0.04 * cycles, (flood, baseline, after, cycles)


def test_a_client_that_stops_reading_is_disconnected_and_the_job_completes(daemon, tmp_path):
    p, notify, sock = daemon(service={"progress_interval_s": 0.002, "outbox_messages": 8, "max_dropped_messages": 20,
                                      "client_send_buffer_bytes": 4096})
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
    raw.connect(sock)
    raw.sendall((json.dumps(track_req(ROOT / "profiles/trajectories/line.yaml", output=str(tmp_path / "s.mcap")))
                 + "\n").encode())
    t0 = time.monotonic()
    while time.monotonic() - t0 < 30:  # never reads; the daemon drops its progress, then hangs up
        st = ask(sock, {"cmd": "status"})
        if st["clients"]["disconnected_slow"] >= 1:
            break
        time.sleep(0.2)
    assert st["clients"]["disconnected_slow"] >= 1 and st["clients"]["dropped_messages"] > 20, st["clients"]
    while time.monotonic() - t0 < 60:
        st = ask(sock, {"cmd": "status"})
        if st["job"] is None and st["last_result"]:
            break
        time.sleep(0.2)
    assert st["last_result"]["outcome"] == "completed", st["last_result"]
    raw.close()


def test_options_the_daemon_cannot_honour_are_refused(daemon, tmp_path, capsys):
    from rpmctl.cli import main

    p, notify, sock = daemon()
    other = ROOT / "tests/data/profile-250hz.yaml"
    for argv, needle in ((["--profile", str(other)], "differs from the daemon's profile"),
                         (["--fault", "drive_fault@100:node=2,code=0x2310"], "fault injection is not available"),
                         (["--plot", str(tmp_path / "p.png")], "--plot is not available"),
                         (["--sim-build", str(ROOT / "profiles/sim/table1-noisy.yaml")], "not the daemon's simulated build")):
        rc = main(["track", "line", "--socket", sock, "--no-progress"] + argv)
        err = capsys.readouterr().err
        assert rc == 2 and needle in err, (argv, rc, err)
    assert ask(sock, {"cmd": "status"})["state"] == "inactive"  # nothing moved
    # the daemon's own profile sent explicitly is honoured
    rc = main(["track", "line", "--socket", sock, "--no-progress", "--json", "--profile",
               str(ROOT / "tests/data/profile-service.yaml"), "--output", str(tmp_path / "own.mcap")])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["outcome"] == "completed" and out["log"] == str(tmp_path / "own.mcap"), out


def test_ctrl_c_on_the_client_stops_the_job_on_the_daemon(daemon, tmp_path):
    p, notify, sock = daemon()
    cli = subprocess.Popen(RPMCTL + ["track", long_line(tmp_path, 20), "--socket", sock, "--json", "--no-progress",
                                     "--output", str(tmp_path / "c.mcap")], cwd=ROOT,
                           env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    wait_state(sock, "moving")
    cli.send_signal(signal.SIGINT)
    out, err = cli.communicate(timeout=60)
    assert cli.returncode == 130, (cli.returncode, err)
    s = json.loads(out)
    assert s["outcome"] == "stopped (client)" and s["fault"] is None, s
    ok(ask(sock, {"cmd": "status"}), state="holding")  # a ramped stop, still cycling and holding


def test_a_recorder_that_fails_never_leaves_the_daemon_busy(daemon, tmp_path):
    p, notify, sock = daemon()
    c = DaemonClient(sock, timeout=60)
    got = job_replies(c, track_req(ROOT / "profiles/trajectories/line.yaml", output="/dev/full"))
    assert got[-1]["event"] == "rejected" and "No space left on device" in got[-1]["error"], got[-1]
    st = ask(sock, {"cmd": "status"})
    assert st["job"] is None and st["last_result"]["event"] == "rejected", st
    got = job_replies(c, track_req(ROOT / "profiles/trajectories/line.yaml", output=str(tmp_path / "next.mcap")))
    c.close()
    ok(got[-1], outcome="completed")  # the next job runs


def test_a_recorder_failing_at_close_is_in_the_result():
    from types import SimpleNamespace

    from rpmctl.daemon import Daemon

    class Broken:
        path, dropped = Path("/x.mcap"), 3

        def close(self):
            raise RuntimeError("MCAP recorder failed: [Errno 28] No space left on device")

    result = {"ok": True}
    Daemon._close_log(SimpleNamespace(engine=SimpleNamespace(attach=lambda r: None)), Broken(), result)
    assert result["ok"] is False and "No space left" in result["recorder_error"] and result["recorder_dropped"] == 3
    assert any("may be incomplete" in w for w in result["warnings"])


def test_live_view_a_websocket_client_receives_the_scene_and_the_errors_during_a_job(daemon, tmp_path):
    import json as _json
    import struct

    from websockets.sync.client import connect

    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    p, notify, sock = daemon(service={"live": True, "live_port": port})
    ok(ask(sock, {"cmd": "enable"}))
    c = DaemonClient(sock, timeout=60)
    try:
        t_job = time.monotonic()
        c.send(track_req(long_line(tmp_path, 6)))
        got, seen = {}, []  # seen: what the client was told, and when (for a failure's message)
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                     open_timeout=30) as ws:
            seen.append((round(time.monotonic() - t_job, 2), "connected"))
            subs, want = {}, {"/scene": "foxglove.SceneUpdate", "/command": "rpmctl.Command"}
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and len(got) < len(want):
                try:
                    m = ws.recv(timeout=1.0)
                except TimeoutError:
                    continue
                if isinstance(m, str):
                    d = _json.loads(m)
                    if d.get("op") == "advertise":
                        seen.append((round(time.monotonic() - t_job, 2), "advertised",
                                     [ch["topic"] for ch in d["channels"]]))
                        for ch in d["channels"]:
                            if ch["topic"] in want and ch["topic"] not in subs.values():
                                assert ch["schemaName"] == want[ch["topic"]]
                                sid = len(subs) + 1
                                subs[sid] = ch["topic"]
                                ws.send(_json.dumps({"op": "subscribe", "subscriptions": [{"id": sid, "channelId": ch["id"]}]}))
                elif m[0] == 0x01:
                    sid = struct.unpack_from("<I", m, 1)[0]
                    if subs[sid] not in got:
                        seen.append((round(time.monotonic() - t_job, 2), "first message", subs[sid]))
                    got.setdefault(subs[sid], _json.loads(m[13:]))
        if set(got) != {"/scene", "/command"}:  # say what happened: the client's view, the job's end, the daemon's log
            final = next((r for r in c.replies() if r.get("event") in ("done", "rejected")), None)
            raise AssertionError(f"received {sorted(got)}; {seen}; the job: {final}; the daemon: {p.err.text()[-3000:]}")
        assert {e["id"] for e in got["/scene"]["entities"]} >= {"robot"}
        assert "ex" in got["/command"] and "ey" in got["/command"]
        final = None
        for r in c.replies():
            if r.get("event") in ("done", "rejected"):
                final = r
                break
        assert final is not None and final.get("outcome") == "completed", final
    finally:
        c.close()


def _skip_unless_fifo_permitted() -> None:
    """Skip the test where this system refuses SCHED_FIFO (probed in a thread of its own)."""
    allowed = []

    def probe():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            allowed.append(True)
        except (OSError, AttributeError):
            pass

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    if not allowed:
        pytest.skip("needs permission for SCHED_FIFO")


def _task_policies(pid: int) -> dict:
    """Thread name -> (policy, priority) of every thread of a process (Linux)."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            name = open(f"/proc/{pid}/task/{tid}/comm").read().strip()
            out.setdefault(name, []).append((os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority))
        except OSError:
            pass
    return out


def test_helper_threads_really_run_at_their_priority_and_children_do_not(daemon):
    """helper_rt_priority reaches the threads (SCHED_RESET_ON_FORK would reset them), the loop
    thread runs at its own priority, the writer and worker processes at normal scheduling."""
    _skip_unless_fifo_permitted()
    p, notify, sock = daemon()
    pol = [x for v in _task_policies(p.pid).values() for x in v]  # (Python does not name OS threads)
    assert pol.count((os.SCHED_FIFO, 80)) == 1, pol  # the loop thread
    # every thread started after the set-up inherits the helpers' priority (the main thread, the
    # control socket, CAN receive, ...); those the child processes' start-up made before it are
    # raised to it (a Python thread at normal priority that holds the GIL when ordinary work
    # preempts it holds the loop thread too); left at normal scheduling: only threads that are not
    # Python's (numpy's BLAS pool: at most one per further core it may run on), which never take the GIL
    assert pol.count((os.SCHED_FIFO, 10)) >= 3, pol
    assert pol.count((os.SCHED_OTHER, 0)) <= len(os.sched_getaffinity(p.pid)) - 1, pol
    children = [int(c) for c in open(f"/proc/{p.pid}/task/{p.pid}/children").read().split()]
    assert children, "no child processes (writer, identification worker)"
    for c in children:
        assert os.sched_getscheduler(c) == os.SCHED_OTHER, (c, open(f"/proc/{c}/cmdline").read())
    p.send_signal(signal.SIGTERM)
    err = stopped(p)
    assert "helper threads at SCHED_FIFO 10 (a new thread inherits it: checked)" in err, err[-1500:]
    raised = [ln for ln in err.splitlines() if "threads started before: raised to SCHED_FIFO 10" in ln]
    assert raised and "QueueFeederThread" in raised[0], err[-1500:]  # the worker's call queue


def test_an_idle_daemon_cycles_slowly_and_enables_at_once(daemon):
    """Every drive disabled and nothing asked: the loop drops to control.idle_rate_hz (SYNC
    supervision off on the drives, the heartbeat still on time), status says so; an enable
    from idle brings back the full rate and 0x1006 first, then enables (issue 17)."""
    p, notify, sock = daemon(config=None)  # the built-in profile: 1 kHz, idle 50 Hz after 1 s
    deadline = time.time() + 60
    while (ask(sock, {"cmd": "status"})["loop"].get("idle_rate_hz") is None) and time.time() < deadline:
        time.sleep(0.2)
    st = ask(sock, {"cmd": "status"})
    assert st["loop"]["idle_rate_hz"] == 50, st["loop"]
    c0, m0, t0 = st["cycles"], st["missed_cycles"], time.time()
    time.sleep(1.0)
    st = ask(sock, {"cmd": "status"})
    rate = (st["cycles"] - c0) / (time.time() - t0)
    assert rate < 200, f"{rate:.0f} cycles/s while idle (expected ~50)"
    assert st["loop"]["idle_rate_hz"] == 50, st["loop"]  # idle all along
    # idle cycles are not missed ones (~950 a second if a 20 ms cycle counted 19)
    assert st["missed_cycles"] - m0 < 20, (m0, st)
    ok(ask(sock, {"cmd": "enable"}), state="holding")
    st = ask(sock, {"cmd": "status"})
    assert st["loop"]["idle_rate_hz"] is None and st["fault"] is None, st
    ok(ask(sock, {"cmd": "disable"}), state="inactive")
    p.send_signal(signal.SIGTERM)
    err = stopped(p)
    assert "idle rate: SYNC supervision (0x1006) off on nodes [1, 2, 3]" in err, err[-1500:]
    assert "idle rate left: SYNC supervision (0x1006) restored" in err, err[-1500:]
    assert "0x8700" not in err and "0x8130" not in err, err[-1500:]


def test_a_standalone_real_time_run_puts_its_python_threads_at_the_helpers_priority(tmp_path):
    """rpmctl track --standalone --realtime, as on a robot without the daemon: the loop thread at
    control.rt_priority and every other Python thread (the CAN receive threads, the recorder's,
    the simulated drives' here) at SCHED_FIFO 10, as rpmctl serve runs its helpers; a thread left
    at normal priority that holds the GIL when ordinary work preempts it holds the loop too."""
    import time

    from benchmarks.sync_gaps import Canaries, stall_fault_gap_s

    _skip_unless_fifo_permitted()
    canaries = Canaries()  # the host's own stalls of the vCPUs, to judge the run's outcome by
    p = subprocess.Popen(RPMCTL + ["track", "line", "--standalone", "--realtime", "--no-progress", "--json",
                                   "--output", str(tmp_path / "rt.mcap")], cwd=ROOT,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    t_loop = None  # when the loop thread was first seen at its priority
    try:
        pol, deadline = [], time.monotonic() + 60
        while p.poll() is None and time.monotonic() < deadline:
            pol = [x for v in _task_policies(p.pid).values() for x in v] or pol  # (the last while it ran)
            if (os.SCHED_FIFO, 80) in pol:
                t_loop = time.time()
                time.sleep(0.5)  # the loop runs: every thread is there, each at its priority
                pol = [x for v in _task_policies(p.pid).values() for x in v] or pol
                break
            time.sleep(0.02)
        out, err = p.communicate(timeout=120)
        t_end = time.time()
    finally:
        if p.poll() is None:
            p.kill()
        canaries.close()
    assert pol.count((os.SCHED_FIFO, 80)) == 1, pol  # the loop thread
    assert pol.count((os.SCHED_FIFO, 10)) >= 4, pol  # this thread, CAN receive, the recorder's, ...
    # left at normal scheduling: only threads that are not Python's (numpy's BLAS pool; the run's
    # cores are this process's, which it inherited)
    assert pol.count((os.SCHED_OTHER, 0)) <= len(os.sched_getaffinity(0)) - 1, pol
    # the run completed, or its loop found a stall the host made: a stall fault whose gap a stall of
    # the VM's vCPUs (the canaries) while the loop ran was as long as (less 4 ms), in a run whose
    # threads are at their priorities (above); any other fault, or a stall without one, is rpmctl's
    r = json.loads(out) if out.strip() else {}
    outcome, fault = r.get("outcome"), r.get("fault") or {}
    if outcome != "completed":
        stalls = canaries.stalls_between(t_loop, t_end) if t_loop is not None else []
        host = stalls[0][0] if stalls else 0.0  # the longest while the loop ran
        gap = stall_fault_gap_s(fault)
        # (the loop's gap is the stall, up to a period either side, and the canary's 1 ms resolution)
        assert gap is not None and host >= gap - 4e-3, (
            f"outcome {outcome!r} ({fault}); the host's longest stall of a vCPU while the loop ran "
            f"{host * 1e3:.1f} ms; {err[-2000:]}")
    else:
        assert p.returncode == 0, err[-2000:]


def test_helpers_at_or_above_the_loops_priority_are_refused_at_start(tmp_path):
    """helper_rt_priority at or above control.rt_priority would run the helpers at or above the
    loop: exit 2 before anything starts, naming the key, the allowed range and the profile."""
    cfg = tmp_path / "svc.yaml"
    cfg.write_text(yaml.safe_dump({"profile": str(ROOT / "tests/data/profile-service.yaml"),
                                   "socket": str(tmp_path / "c.sock"), "log_dir": str(tmp_path),
                                   "helper_rt_priority": 85}))
    r = subprocess.run(RPMCTL + ["serve", "--config", str(cfg)], cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "helper_rt_priority = 85: allowed 0..79, below the loop's control.rt_priority (80)" in r.stderr, r.stderr
    assert not (tmp_path / "c.sock").exists()


def test_a_profile_marked_not_trusted_keeps_the_service_from_starting(tmp_path):
    """The service refuses a calibrated profile marked provenance.trusted: false with exit 2 (the
    unit's RestartPreventExitStatus: no restart loop), naming the field; no socket, no torque."""
    d = yaml.safe_load((ROOT / "tests/data/profile-service.yaml").read_text())
    d["provenance"] = {"trusted": False, "condition_number": 7.8e5}
    for key in ("drives",):
        if isinstance(d.get(key), str):
            d[key] = str((ROOT / "tests/data" / d[key]).resolve())
    if isinstance(d.get("bus", {}).get("eds"), str):
        d["bus"]["eds"] = str((ROOT / "tests/data" / d["bus"]["eds"]).resolve())
    prof = tmp_path / "cal.yaml"
    prof.write_text(yaml.safe_dump(d))
    cfg = tmp_path / "svc.yaml"
    cfg.write_text(yaml.safe_dump({"profile": str(prof), "socket": str(tmp_path / "c.sock"), "log_dir": str(tmp_path)}))
    r = subprocess.run(RPMCTL + ["serve", "--config", str(cfg)], cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "provenance.trusted: false" in r.stderr and "condition number 7.8e+05" in r.stderr, r.stderr[-2000:]
    assert not (tmp_path / "c.sock").exists()
    unit = (ROOT / "systemd/rpmctl.service").read_text()
    assert "\nRestartPreventExitStatus=2\n" in unit


WARM_CHECK = r"""
import json, sys, types
import numpy as np
from pathlib import Path
from rpmctl import config as C, daemon, jobs
from rpmctl.trajectory import check_plan, plan_trajectory

profile = C.load_profile()
build = None
daemon.Daemon._warm_imports(types.SimpleNamespace(profile=profile, build=build))
before = set(sys.modules)
g = profile.geometry.to_geometry()
planned = []
for f in sorted(Path(sys.argv[1]).glob("*.yaml")):
    traj = C.load_trajectory(f)
    plan = plan_trajectory(traj, (0.2165, 0.25), g, profile.limits)
    check_plan(plan, g, profile.limits, profile.control.torque_limit_nm, profile.limits.task_mass_estimate_kg)
    plan.sample(0.5 * plan.duration)
    planned.append(f.name)
from rpmctl.runner import RunStats
RunStats(lateness_us=np.arange(10.0)).as_dict()  # a job's summary (and status's lateness): percentiles
new = sorted(m for m in set(sys.modules) - before if getattr(sys.modules[m], "__file__", None))
print(json.dumps({"planned": planned, "new": new}))
"""


def test_the_daemon_imports_before_its_loop_runs_every_module_a_job_plans_with(tmp_path):
    """A job thread that imports a module with torque on takes the loop's GIL for the whole
    of a C extension's initialisation, or of compile() where no .pyc can be written (this
    environment's PYTHONDONTWRITEBYTECODE, a read-only install): planning every shipped
    trajectory (line, square, blended square, ruckig, the calibration grid and circles) and
    a job's summary after the daemon's warm-up import no module from a file (numpy imports
    numpy.ma at its first percentile)."""
    import rpmctl_profiles

    folder = Path(rpmctl_profiles.__file__).parent / "trajectories"
    out = subprocess.run([sys.executable, "-c", WARM_CHECK, str(folder)], capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, PYTHONDONTWRITEBYTECODE="1"))
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(got["planned"]) >= 7, got
    assert got["new"] == [], f"imported by a job's planning or summary after the warm-up: {got['new']}"
