"""rpmctl's figures, measured and printed: ``python -m benchmarks [--seconds 30] [--quick]``.

Each figure with its spread, the target and whether it was met, and at the end the table of
issue 15 (every row measured in this one run, with its target, met / not met and a ratio to
a reference measured in the same run where one exists: ``cyclictest`` from rt-tests for the
loop's lateness, the controller's own compute for the simulator's cycle).  Timing on a
shared 2-core machine varies from run to run: rerun before relying on one figure.  The run
ends by itself in every mode (children are stopped, queues are not joined to dead
processes, and threads left behind by a library are reported, then not waited for).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
os.chdir(ROOT)
sys.path.insert(0, str(ROOT))

from benchmarks.procs import end  # noqa: E402
from rpmctl import config as C  # noqa: E402
from rpmctl import jobs  # noqa: E402
from rpmctl import kinematics as K  # noqa: E402

RESULTS: list[dict] = []
TABLE: list[dict] = []  # issue 15's rows, printed together at the end
LOAD0 = os.getloadavg()[0]


def report(name, value, unit, target=None, ok=None, spread=None, note=""):
    RESULTS.append({"name": name, "value": value, "unit": unit, "target": target, "met": ok, "spread": spread,
                    "note": note})
    mark = "" if ok is None else ("  [met]" if ok else "  [NOT MET]")
    t = f"  target {target}" if target else ""
    sp = f"  ({spread})" if spread else ""
    print(f"{name:46s} {value}{unit and ' ' + unit}{sp}{t}{mark}{('  ' + note) if note else ''}", flush=True)


def table_row(figure, value, target, met, reference="", note=""):
    """A row of issue 15's table (printed at the end, in the issue's order)."""
    TABLE.append({"figure": figure, "value": value, "target": target, "met": met, "reference": reference,
                  "note": note})


def rpmctl_json(args, timeout=600):
    """``rpmctl ARGS --json`` in a child process (the command as a user runs it): its JSON, or an error dict."""
    cmd = [sys.executable, "-m", "rpmctl.cli"] + list(args) + ["--json"]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s: {' '.join(args)}"}
    wall = time.perf_counter() - t0
    try:
        out = json.loads(p.stdout)
    except json.JSONDecodeError:
        return {"error": f"exit {p.returncode}: {(p.stderr or p.stdout)[-400:]}"}
    if not isinstance(out, dict):
        return {"error": f"exit {p.returncode}: not a JSON object: {p.stdout[:200]}"}
    out["_command_wall_s"] = round(wall, 3)  # the whole command as a user waits for it: start to exit
    return out


def timeit(fn, n=20000, repeat=5):
    """Per-call microseconds: median and min-max over ``repeat`` batches."""
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t) / n * 1e6)
    return statistics.median(runs), min(runs), max(runs)


# ------------------------------------------------------------------ 2. per-cycle compute
def bench_compute():
    print("\n== per-cycle compute (microseconds per call) ==")
    from rpmctl.control import Estimator, TaskPD
    from rpmctl.trajectory import plan_trajectory

    prof = C.load_profile()
    g = prof.geometry.to_geometry()
    q = tuple(float(v) for v in K.inverse(g, [0.3, 0.26]))
    est = Estimator(g, 1e-3, 150)
    e = est.update(q)
    pd = TaskPD(prof.control.kp_n_per_m, prof.control.kv_n_s_per_m, prof.control.torque_limit_nm)
    plan = plan_trajectory(C.load_trajectory("line"), (0.29, 0.25))
    plan_r = plan_trajectory(C.load_trajectory("line-ruckig"), (0.29, 0.25))
    for name, fn in (("estimator (FK + S + S^+ thdot, closed form)", lambda: est.update(q)),
                     ("controller (PD + S (S^T S)^-1, closed form)", lambda: pd.compute(e, 0.3, 0.26, 0.0, 0.0)),
                     ("profile sample, trapezoidal", lambda: plan.sample(1.5)),
                     ("profile sample, ruckig at_time()", lambda: plan_r.sample(1.5))):
        med, lo, hi = timeit(fn)
        report(name, round(med, 2), "us", spread=f"{lo:.2f}-{hi:.2f}")
    # the choice: numpy (pinv) against the closed forms
    def numpy_cycle():
        O = K.forward(g, np.array(q))
        S = K.jacobian(g, O, np.array(q))
        np.linalg.pinv(S) @ np.zeros(3)  # S^+ thdot
        return np.linalg.pinv(S.T) @ np.array([1.0, 2.0])

    ck = K.CycleKinematics(g)

    def closed_cycle():
        x, y, S, m = ck.forward_jacobian(*q)
        ck.velocity(S, 0.0, 0.0, 0.0)
        return ck.torques(S, 1.0, 2.0)

    a = timeit(numpy_cycle, 3000)
    b = timeit(closed_cycle)
    report("choice: FK + J + distribution, numpy pinv", round(a[0], 1), "us", spread=f"{a[1]:.1f}-{a[2]:.1f}")
    report("choice: the same, closed forms (kept)", round(b[0], 2), "us", spread=f"{b[1]:.2f}-{b[2]:.2f}",
           note=f"{a[0] / b[0]:.0f}x faster")


def bench_cyclic_frames():
    """canopen's PDO objects against raw frames packed with struct, master side, 3 drives."""
    print("\n== cyclic frames: canopen PDO objects vs raw struct frames (master side, one cycle) ==")
    import canopen

    from rpmctl_hal.canopen import pdo
    from rpmctl_hal.sim.loopback import LoopbackHub

    hub = LoopbackHub()
    bus = hub.bus(channel="master")
    peer = hub.bus(channel="peer")  # someone to receive
    net = canopen.Network(bus)
    net.NOTIFIER_CYCLE = 0.1
    net.connect()
    nodes = []
    for nid in (1, 2, 3):
        node = canopen.RemoteNode(nid, canopen.import_od("profiles/drive.eds", nid))
        net.add_node(node)
        r, t = node.rpdo[1], node.tpdo[1]
        r.clear(); r.add_variable(0x6040); r.add_variable(0x6071); r.cob_id = 0x200 + nid; r.enabled = True
        t.clear(); t.add_variable(0x6041); t.add_variable(0x6064); t.cob_id = 0x180 + nid; t.enabled = True
        t.subscribe()
        nodes.append(node)
    frames = [struct_pack for struct_pack in [pdo.PdoLayout(pdo.DEFAULT_TPDO_FIELDS).struct.pack(0x237, 12345 + i)
                                              for i in range(3)]]

    def with_pdo_objects():
        for i, node in enumerate(nodes):
            node.rpdo[1]["Controlword"].raw = 15
            node.rpdo[1]["Target torque"].raw = 100
            node.rpdo[1].transmit()
            net.notify(0x181 + i, frames[i], 0.0)
            node.tpdo[1]["Statusword"].raw
            node.tpdo[1]["Position actual value"].raw

    rp = pdo.PdoLayout(pdo.RPDO_FIELDS).struct
    tp = pdo.PdoLayout(pdo.DEFAULT_TPDO_FIELDS).struct
    import can

    msgs = [can.Message(arbitration_id=0x201 + i, data=bytes(4), is_extended_id=False) for i in range(3)]

    def raw():
        for i in range(3):
            m = msgs[i]
            m.data = rp.pack(15, 100)
            bus.send(m)
            tp.unpack(frames[i])

    a = timeit(with_pdo_objects, 3000)
    b = timeit(raw, 20000)
    report("canopen PDO objects, 3 RPDO + 3 TPDO", round(a[0], 1), "us", spread=f"{a[1]:.1f}-{a[2]:.1f}")
    report("raw python-can frames + struct (kept)", round(b[0], 1), "us", spread=f"{b[1]:.1f}-{b[2]:.1f}",
           note=f"{a[0] / b[0]:.0f}x faster")
    net.disconnect()
    bus.shutdown()
    peer.shutdown()


# ------------------------------------------------------------------ recorder: what it costs the loop
def bench_recorder():
    print("\n== recorder: what it costs the loop's process (one cycle = 6 records; the writer in its own "
          "process; CPU clocks) ==")
    from benchmarks.recorder_cost import measure

    b = measure()
    report("loop thread: 6 x record() incl. the batch sends", round(b["record_calls_us"], 2), "us per cycle", "<= 5",
           b["record_calls_us"] <= 5, note=f"6 calls of a no-op function: {b['noop_calls_us']:.2f} us")
    report("loop thread: one record_many() of the 6 instead", round(b["record_many_us"], 2), "us per cycle", "<= 5",
           b["record_many_us"] <= 5)
    report("loop's process: all the recorder adds (helper thread, close)", round(b["process_us"], 2), "us per cycle",
           "<= 5", b["process_us"] <= 5)
    report("writer process CPU (encode + mcap, beside the loop, no scene)", round(b["writer_process_us"], 1),
           "us per cycle", "< 50 (a 20x lockstep cycle)", b["writer_process_us"] < 50,
           note="in lockstep the loop waits for it: its throughput bounds the speed")
    report("lockstep wait for the writer (20000 cycles as fast as possible)", round(b["waited_s"], 2), "s")


# ------------------------------------------------------------------ 3. lockstep
def bench_lockstep(tmp: Path) -> Path:
    """``rpmctl track line --json`` three times (as a user runs it), and where a cycle's time goes."""
    print("\n== lockstep simulator: rpmctl track line --json (paper's line, 1 kHz, recording on) ==")
    from benchmarks import breakdown

    speeds, per_cycle, compute, command, loop_wall = [], [], [], [], []
    log = tmp / "line0.mcap"
    for k in range(3):
        s = rpmctl_json(["track", "line", "--standalone", "--no-progress", "--output", str(tmp / f"line{k}.mcap")])
        if "loop" not in s:
            report("rpmctl track line", "failed", "", ok=False, note=str(s.get("error", s))[:300])
            continue
        lp = s["loop"]
        speeds.append(lp["speed_x_realtime"])
        per_cycle.append(lp["wall_s"] / max(1, s["cycles"]) * 1e6)
        compute.append(lp["compute_us"]["p50"])
        command.append(s["_command_wall_s"])
        loop_wall.append(lp["wall_s"])
    if not speeds:
        table_row("lockstep simulator, paper's line at 1 kHz, recording on", "failed", ">= 20x", False)
        return log
    med = statistics.median(speeds)
    cyc, cmp_ = statistics.median(per_cycle), statistics.median(compute)
    report("lockstep speed (speed_x_realtime)", med, "x real time", ">= 20", med >= 20,
           spread=f"{min(speeds)}-{max(speeds)}")
    report("lockstep cycle, all in (wall / cycles)", round(cyc, 1), "us",
           note=f"{cyc / cmp_:.1f}x the controller's own compute p50 ({cmp_} us) in the same runs")
    report("rpmctl track line, the whole command (start to exit)", statistics.median(command), "s",
           spread=f"{min(command)}-{max(command)}",
           note=f"of which the loop's cycles {statistics.median(loop_wall):.2f} s; the rest is start-up "
                "(imports, EDS, commissioning by SDO) and shut-down")
    print("   where one cycle goes (instrumented run, python -m benchmarks.breakdown):")
    try:
        b = breakdown.measure(1)
        breakdown.print_rows(b)
    except Exception as err:  # noqa: BLE001 - a figure, not a reason to stop
        print(f"   breakdown failed: {type(err).__name__}: {err}")
    table_row("lockstep simulator, paper's line at 1 kHz, recording on (speed_x_realtime of rpmctl track --json)",
              f"{med}x ({min(speeds)}-{max(speeds)})", ">= 20x", med >= 20,
              f"one cycle {cyc:.0f} us = {cyc / cmp_:.1f}x the controller's compute p50 ({cmp_} us)")
    return log


# ------------------------------------------------------------------ 4. identification
def bench_identification(quick: bool):
    print("\n== identification ==")
    from rpmctl.calibration.identify import DESettings, identify
    from rpmctl.calibration.params import parse_datum
    from rpmctl.calibration.paths import grid_points

    nom = K.NOMINAL
    d = parse_datum("mean_length", nom)
    rng = np.random.default_rng(3)
    grid = grid_points(nom, (0.04, 0.5), (0.02, 0.48), 100, 0.3)
    q_grid = K.inverse(K.TABLE_I, grid) + rng.normal(0, 1e-4 / math.sqrt(50), (len(grid), 3))
    circle = K.circle_points([0.29, 0.25], 0.04, 100)
    q_circle = np.round(K.inverse(K.TABLE_I, circle) * 1e6) / 1e6
    times = []
    for seed in range(3):
        t = time.perf_counter()
        r = identify(q_grid, nom, d, DESettings(seed=seed))
        times.append(time.perf_counter() - t)
    report("recommended: grid, DE 200 gen + refinement", round(statistics.median(times), 2), "s", "<= 5",
           statistics.median(times) <= 5, spread=f"{min(times):.2f}-{max(times):.2f}",
           note=f"{r.de.evaluations + r.refined.evaluations} evaluations, objective {r.refined.objective:.3e} m^4")
    gens = 1000 if quick else 5000
    t = time.perf_counter()
    r = identify(q_circle, nom, d, DESettings.paper(maxiter=gens))
    el = time.perf_counter() - t
    report(f"paper's settings: circle, DE {r.de.iterations} gen, N=110", round(el, 2), "s", "<= 30", el <= 30,
           note=f"{r.de.evaluations} evaluations, DE objective {r.de.objective:.3e}, refined {r.refined.objective:.3e} m^4")


# ------------------------------------------------------------------ 5. replay
def bench_replay(log: Path):
    print("\n== replay: rpmctl replay --json of the log the lockstep track wrote (through ControlLoop) ==")
    runs = [rpmctl_json(["replay", str(log)]) for _ in range(3)] if log.exists() else []
    runs = [r for r in runs if "speed_x_realtime" in r]
    if not runs:
        report("rpmctl replay", "failed", "", ok=False, note="no log from the lockstep runs" if not log.exists() else "")
        table_row("rpmctl replay of a 1 kHz log (reading included), through ControlLoop", "failed", ">= 100x", False)
        return
    x = [r["speed_x_realtime"] for r in runs]
    med = statistics.median(x)
    s = runs[0]
    per_cycle = s["wall_s"] / max(1, s["cycles"]) * 1e6
    report(f"replay of a {s['duration_s']:.1f} s 1 kHz log (read + recompute)", med, "x real time", ">= 100",
           med >= 100, spread=f"{min(x)}-{max(x)}",
           note=("identical" if s["identical"] else "NOT identical") + f", {per_cycle:.1f} us per cycle")
    table_row("rpmctl replay of a 1 kHz log (reading included), through ControlLoop",
              f"{med}x ({min(x)}-{max(x)})", ">= 100x", med >= 100,
              f"{per_cycle:.1f} us per recorded cycle; " + ("identical" if s["identical"] else "NOT identical"))


# ------------------------------------------------------------------ calibrate
def bench_calibrate(tmp: Path):
    print("\n== calibration on the simulator: rpmctl calibrate --json (default grid path) ==")
    s = rpmctl_json(["calibrate", "--standalone", "--no-progress", "--output", str(tmp / "cal.yaml"),
                     "--log", str(tmp / "cal.mcap")], timeout=900)
    if "time_s" not in s:
        report("rpmctl calibrate", "failed", "", ok=False, note=str(s.get("error", s))[:300])
        table_row("rpmctl calibrate on the simulator, wall time (time_s), default grid path", "failed", "<= 8 s", False)
        return
    ident = (s.get("de") or {}).get("time_s", 0.0) + (s.get("refinement") or {}).get("time_s", 0.0)
    report("calibrate time_s", s["time_s"], "s", "<= 8", s["time_s"] <= 8,
           note=f"identification {ident:.2f} s, outcome {s.get('outcome')}")
    report("rpmctl calibrate, the whole command (start to exit)", s["_command_wall_s"], "s",
           note="time_s runs from the job's start (after the imports and the profile) to the report")
    table_row("rpmctl calibrate on the simulator, wall time (time_s), default grid path", f"{s['time_s']} s",
              "<= 8 s", s["time_s"] <= 8, f"of which identification {ident:.2f} s; the whole command "
              f"{s['_command_wall_s']} s")


# ------------------------------------------------------------------ 6. bus load
def bench_bus():
    print("\n== CAN bus load, configured PDO layout, worst-case bit stuffing ==")
    from rpmctl_hal.canopen import pdo

    prof = C.load_profile()
    layout = pdo.PdoLayout(tuple(prof.bus.tpdo_fields))
    for rate in (250, 500, 1000):
        load = pdo.bus_load(rate, prof.bus.bitrate, layout, heartbeat_hz=1000 / prof.bus.drive_heartbeat_ms)
        report(f"bus load at {rate} Hz, {prof.bus.bitrate // 1000} kbit/s, TPDO {layout.size} bytes",
               round(load * 100, 1), "%", "< 70", load < 0.7)


# ------------------------------------------------------------------ 1. real time
def _long_line(tmp: Path, seconds: float, name: str) -> Path:
    import yaml

    d = yaml.safe_load(open("profiles/trajectories/line.yaml"))
    d["repeats"] = max(1, int(seconds / 0.85) + 1)  # one pass of the line with its settle: ~0.9 s
    tp = tmp / f"{name}.yaml"
    tp.write_text(yaml.safe_dump(d))
    return tp


def _lat(lp) -> str:
    lat = lp["lateness_us"]
    return f"{lat['p50']} / {lat['p99']} / {lat['p99.9']} / {lat['max']}"


def bench_realtime(seconds: float, tmp: Path):
    print(f"\n== real-time loop at 1 kHz for about {seconds:g} s, recording on, simulator inside the loop's process ==")
    prof = C.load_profile()
    build = C.load_sim_build()
    res = jobs.track(prof, build, C.load_trajectory(_long_line(tmp, seconds, "rt")), output=tmp / "rt.mcap",
                     lockstep=False)
    s = res.summary
    lp = s["loop"]
    lat, cmp_ = lp["lateness_us"], lp["compute_us"]
    rt = lp["realtime"] or {}
    fifo = str(rt.get("sched_fifo", "")).startswith("on")
    print(f"   real-time settings: {', '.join(f'{k} {v}' for k, v in rt.items())}")
    report("run length", lp["sim_s"], "s", f">= {seconds:g}", lp["sim_s"] >= seconds or None)
    report("lateness p50 / p99 / p99.9 / max", _lat(lp), "us",
           "p99 <= 200" + ("" if fifo else " (SCHED_FIFO refused)"), lat["p99"] <= 200 if fifo else None)
    report("missed cycles", f"{s['missed_cycles']} ({lp['missed_pct']} %)", "", "<= 0.5 %", lp["missed_pct"] <= 0.5)
    stp = lp["step_us"]
    report("compute p50 / p99 (estimate, reference, control, checks, listeners; not the HAL, not recording)", f"{cmp_['p50']} / {cmp_['p99']}", "us",
           "p99 <= 100", cmp_["p99"] <= 100)
    report("whole step p50 / p99 incl. the HAL and the inline simulator", f"{stp['p50']} / {stp['p99']}", "us",
           note="the loopback simulator runs inside read(): its physics and frames count here")
    report("recorder drops", s["recorder_dropped"], "", "0", s["recorder_dropped"] == 0)
    if s["fault"]:
        report("fault during the run", s["fault"]["reason"], "", ok=False)
    table_row(f"missed cycles at 1 kHz in real time, default settings, {lp['sim_s']:.0f} s",
              f"{lp['missed_pct']} % ({s['missed_cycles']})", "<= 0.5 %", lp["missed_pct"] <= 0.5,
              f"lateness p99 {lat['p99']} us, compute p99 {cmp_['p99']} us (targets 200, 100)"
              + (f"; FAULT {s['fault']['reason']}" if s["fault"] else ""))
    table_row("real-time loop's own compute p99 at 1 kHz (kept)", f"{cmp_['p99']} us", "<= 100 us", cmp_["p99"] <= 100)
    return s


TRANSPORTS = {
    "wire": "python-can interface rpmctl-sim: binary frames over a Unix socket",
    "socketcand": "python-can interface socketcand: text frames over TCP",
}


def bench_realtime_process(seconds: float, tmp: Path, transport: str = "wire"):
    """The simulator in its own process (``rpmctl sim``), the loop reaching it through a
    python-can interface: ``rpmctl-sim`` (``--wire``, the default) or ``socketcand`` (``--listen``)."""
    print(f"\n== real-time loop at 1 kHz for {seconds:g} s, simulator in its own process ({TRANSPORTS[transport]}) ==")
    import yaml

    port = 29700 + os.getpid() % 200
    wire = str(tmp / f"sim-{transport}.sock")
    sim = subprocess.Popen([sys.executable, "-m", "rpmctl.cli", "sim", "--listen", f"127.0.0.1:{port}", "--wire", wire],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        first = _readline(sim, 30.0)
        if "ready" not in first:
            raise RuntimeError(f"rpmctl sim did not start: {first!r}")
        threading.Thread(target=lambda: [None for _ in sim.stdout], daemon=True).start()  # keep its pipe drained
        pd = yaml.safe_load(open("profiles/robot.yaml"))
        pd["drives"] = str(ROOT / "profiles" / "drives.yaml")
        pd["bus"]["eds"] = str(ROOT / "profiles" / "drive.eds")
        if transport == "wire":
            pd["bus"].update(interface="rpmctl-sim", channel=wire, options={})
        else:
            pd["bus"].update(interface="socketcand", channel="can0", options={"host": "127.0.0.1", "port": port,
                                                                               "tcp_tune": True})
        pd["bus"].update(simulate=False, tpdo_wait_fraction=0.7)
        pp = tmp / "p.yaml"
        pp.write_text(yaml.safe_dump(pd))
        d = yaml.safe_load(open("profiles/trajectories/line.yaml"))
        d["repeats"] = max(1, int(seconds / 0.85) + 1)
        tp = tmp / "plong.yaml"
        tp.write_text(yaml.safe_dump(d))
        from rpmctl.errors import SafetyFault

        for attempt in range(3):  # a TPDO across processes may miss a cycle: the enable test wants two in a row
            try:
                res = jobs.track(C.load_profile(pp), None, C.load_trajectory(tp), output=tmp / f"p{attempt}.mcap")
                break
            except SafetyFault as err:
                if err.reason != "not_ready" or attempt == 2:
                    raise
                print(f"   enable refused ({err}); again")
                time.sleep(1.0)
        s = res.summary
        lp = s["loop"]
        lat, cmp_ = lp["lateness_us"], lp["compute_us"]
        report("run length", lp["sim_s"], "s", f">= {seconds:g}", lp["sim_s"] >= seconds or None)
        report("lateness p50 / p99 / p99.9 / max", _lat(lp), "us", "p99 <= 200", lat["p99"] <= 200)
        report("missed cycles", f"{s['missed_cycles']} ({lp['missed_pct']} %)", "", "<= 0.5 %", lp["missed_pct"] <= 0.5)
        report("compute p50 / p99", f"{cmp_['p50']} / {cmp_['p99']}", "us", "p99 <= 100", cmp_["p99"] <= 100)
        stp = lp["step_us"]
        report("whole step p50 / p99 incl. waiting for the TPDOs from the other process", f"{stp['p50']} / {stp['p99']}", "us")
        fault = f"{s['fault']['reason']}: {s['fault']['detail']}" if s["fault"] else None
        if fault:
            report("fault during the run", fault, "", ok=False, note=f"the simulator's process reached by {transport}")
        ok = lp["missed_pct"] <= 0.5 and fault is None and lp["sim_s"] >= seconds * 0.95
        how = "rpmctl sim --wire + interface rpmctl-sim" if transport == "wire" else "rpmctl sim --listen + socketcand"
        table_row(f"1 kHz with the simulator in its own process ({how}), {lp['sim_s']:.0f} s",
                  f"{lp['missed_pct']} % missed ({s['missed_cycles']}), " + (f"FAULT {fault}" if fault else "no fault"),
                  "<= 0.5 % missed, no fault", ok, f"lateness p99 {lat['p99']} us, step p50 / p99 {stp['p50']} / {stp['p99']} us")
        return s
    except Exception as err:  # noqa: BLE001 - report and go on: the table shows it
        report(f"simulator in its own process ({transport})", "failed", "", ok=False, note=f"{type(err).__name__}: {err}"[:300])
        table_row(f"1 kHz with the simulator in its own process ({transport})", "failed", "<= 0.5 % missed, no fault",
                  False, note=f"{type(err).__name__}: {err}"[:200])
        return None
    finally:
        end(sim)


def _readline(proc, timeout: float) -> str:
    box = []
    t = threading.Thread(target=lambda: box.append(proc.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout)
    return box[0] if box else ""


def bench_cyclictest(seconds: float):
    """The machine's own timer latency: ``cyclictest -p 80 -m -i 1000`` (rt-tests), p50 / p99 / p99.9 / max."""
    print(f"\n== reference: cyclictest -p 80 -m -i 1000 for {seconds:g} s ==")
    exe = shutil.which("cyclictest")
    if exe is None:
        report("cyclictest", "not installed", "", note="apt-get install rt-tests")
        return None
    cmd = [exe, "-p", "80", "-m", "-i", "1000", "-D", f"{int(seconds)}", "-q", "-h", "20000"]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 30)
    except subprocess.TimeoutExpired:
        report("cyclictest", "timed out", "", ok=False)
        return None
    counts, overflow = {}, 0
    for line in p.stdout.splitlines():
        if line.startswith("#"):
            if "Histogram Overflows" in line:
                overflow = int(line.split(":")[1].split()[0])
            continue
        parts = line.split()
        if len(parts) >= 2 and parts[0].isdigit():
            c = int(parts[1])
            if c:
                counts[int(parts[0])] = c
    total = sum(counts.values()) + overflow
    if total == 0:
        report("cyclictest", "no samples", "", ok=False, note=(p.stderr or p.stdout)[-200:])
        return None

    def pct(q):
        k, acc = int(math.ceil(q * total)), 0
        for us in sorted(counts):
            acc += counts[us]
            if acc >= k:
                return us
        return float("inf")

    mx = max(counts) if not overflow else float("inf")
    out = {"p50": pct(0.5), "p99": pct(0.99), "p99.9": pct(0.999), "max": mx, "samples": total}
    report("cyclictest latency p50 / p99 / p99.9 / max", f"{out['p50']} / {out['p99']} / {out['p99.9']} / {mx}", "us",
           note=f"{total} samples")
    return out


def print_table(args):
    print("\n== issue 15: the figures, measured in this run ==")
    w = max(len(r["figure"]) for r in TABLE) if TABLE else 40
    w = min(w, 96)
    for r in TABLE:
        mark = "met" if r["met"] else ("NOT MET" if r["met"] is False else "-")
        print(f"{r['figure'][:w]:{w}s} | {r['value']} | target {r['target']} | {mark}")
        if r["reference"] or r["note"]:
            print(f"{'':{w}s}   {'; '.join(x for x in (r['reference'], r['note']) if x)}")


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks")
    ap.add_argument("--seconds", type=float, default=30.0, help="real-time run length (default 30)")
    ap.add_argument("--quick", action="store_true", help="shorter runs (not the published figures)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    ap.add_argument("--skip-process", action="store_true", help="skip the separate-process simulator run")
    args = ap.parse_args()
    secs = 5.0 if args.quick else args.seconds
    print(f"rpmctl benchmarks on {os.cpu_count()} cores, Python {sys.version.split()[0]}, "
          f"load average {LOAD0:.2f} at the start" + (" (--quick: short runs, not the published figures)"
                                                        if args.quick else ""))
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        bench_compute()
        bench_cyclic_frames()
        bench_recorder()
        bench_bus()
        log = bench_lockstep(tmp)
        bench_replay(log)
        bench_identification(args.quick)
        bench_calibrate(tmp)
        bench_realtime(secs * 1.1, tmp)  # the 33 s at the default 30
        proc = None
        if not args.skip_process:
            proc = bench_realtime_process(secs, tmp, "wire")
            bench_realtime_process(min(secs, 10.0), tmp, "socketcand")  # the text protocol over TCP, beside it
        else:
            table_row("1 kHz with the simulator in its own process", "skipped (--skip-process)",
                      "<= 0.5 % missed, no fault", None)
        ct = bench_cyclictest(min(secs, 15.0))
        if proc is not None and ct is not None and ct["p99"]:
            lat = proc["loop"]["lateness_us"]
            ratio = lat["p99"] / ct["p99"]
            table_row("loop lateness p99 at 1 kHz vs cyclictest -p 80 -m -i 1000 in the same run, simulator outside "
                      "the loop's process", f"{lat['p99']} vs {ct['p99']} us = {ratio:.1f}x", "<= 1.5x", ratio <= 1.5,
                      f"p50 {lat['p50']} vs {ct['p50']}; p99.9 {lat['p99.9']} vs {ct['p99.9']}; lateness p99 target "
                      f"<= 200 us: {'met' if lat['p99'] <= 200 else 'NOT MET'}")
        else:
            why = "cyclictest not installed (apt-get install rt-tests)" if ct is None else "no separate-process run"
            table_row("loop lateness p99 at 1 kHz vs cyclictest, simulator outside the loop's process",
                      f"not measured: {why}", "<= 1.5x", None)
    print_table(args)
    if args.json:
        Path(args.json).write_text(json.dumps({"figures": RESULTS, "issue15": TABLE}, indent=2, default=str))
    missed = [r["name"] for r in RESULTS if r["met"] is False]
    print(f"\n{len(RESULTS)} figures, {len(missed)} targets not met" + (f": {'; '.join(missed)}" if missed else ""))
    return 0


def _exit(code: int) -> None:
    """End now even if a library left a non-daemon thread behind (reported, not waited for)."""
    sys.stdout.flush()
    left = [t for t in threading.enumerate() if t is not threading.main_thread() and not t.daemon and t.is_alive()]
    for t in left:
        t.join(2.0)
    left = [t.name for t in left if t.is_alive()]
    if left:
        print(f"(threads still running at exit, not waited for: {', '.join(left)})", file=sys.stderr, flush=True)
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    _exit(main())
