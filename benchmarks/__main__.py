"""rpmctl's figures, measured and printed: ``python -m benchmarks [--seconds 30] [--quick]``.

Each figure with its spread, the target and whether it was met.  Timing on a shared
2-core machine varies from run to run: rerun before relying on one figure.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
os.chdir(ROOT)
sys.path.insert(0, str(ROOT))

from rpmctl import config as C  # noqa: E402
from rpmctl import jobs  # noqa: E402
from rpmctl import kinematics as K  # noqa: E402

RESULTS: list[dict] = []


def report(name, value, unit, target=None, ok=None, spread=None, note=""):
    RESULTS.append({"name": name, "value": value, "unit": unit, "target": target, "met": ok, "spread": spread,
                    "note": note})
    mark = "" if ok is None else ("  [met]" if ok else "  [NOT MET]")
    t = f"  target {target}" if target else ""
    sp = f"  ({spread})" if spread else ""
    print(f"{name:46s} {value}{unit and ' ' + unit}{sp}{t}{mark}{('  ' + note) if note else ''}", flush=True)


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
    hub.bus(channel="peer")  # someone to receive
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


# ------------------------------------------------------------------ recorder: thread or process
def _writer_process(q, path):
    """The alternative: the MCAP writer in a process of its own, fed by a multiprocessing queue."""
    from rpmctl.recorder import Recorder

    rec = Recorder(path)
    while True:
        item = q.get()
        if item is None:
            break
        rec._write(item)
    rec.close()


def bench_recorder():
    print("\n== recorder: writer thread (kept) vs writer process, one cycle = 6 records ==")
    import multiprocessing as mp

    from rpmctl.recorder import Recorder

    js = (0.9, 3.0, -1.1, 0.0, 0.0, 0.0, 972217, 3168096, -1204501, float("nan"), float("nan"), float("nan"),
          0x237, 0x237, 0x237, 7)
    cycle = [("/joint_state", js), ("/task_state", (0.29, 0.25, 0.0, 0.0, 0.5)),
             ("/reference", (0.29, 0.25, 0.0, 0.0, 0.0, 0.0, 1, 2)),
             ("/command", (0.1, 0.2, 0.3, 1.0, 2.0, 1e-4, 2e-4, 1.0, 0)),
             ("/loop", (1, 20.0, 30.0, 0, 0)), ("/sim/truth", (0.29, 0.25, 0.0, 0.0))]
    n = 20000
    with tempfile.TemporaryDirectory() as tmp:
        rec = Recorder(Path(tmp) / "t.mcap")
        t = time.perf_counter()
        for k in range(n):
            for topic, v in cycle:
                rec.record(topic, k * 1e-3, v)
        put_thread = (time.perf_counter() - t) / n * 1e6
        rec.close()
        total_thread = time.perf_counter() - t
        ctx = mp.get_context("spawn")
        q = ctx.Queue(maxsize=200_000)
        proc = ctx.Process(target=_writer_process, args=(q, str(Path(tmp) / "p.mcap")))
        proc.start()
        time.sleep(1.0)  # let it import
        t = time.perf_counter()
        for k in range(n):
            for topic, v in cycle:
                q.put((topic, k * 1e-3, v))
        put_proc = (time.perf_counter() - t) / n * 1e6
        q.put(None)
        proc.join()
        total_proc = time.perf_counter() - t
    report("loop side, thread: 6 x record() (deque append)", round(put_thread, 2), "us per cycle", ok=None)
    report("loop side, process: 6 x multiprocessing put", round(put_proc, 2), "us per cycle",
           note=f"{put_proc / put_thread:.1f}x the thread's cost, paid inside the cycle")
    report("writer throughput, thread / process", f"{6 * n / total_thread:.0f} / {6 * n / total_proc:.0f}", "records/s",
           note="the thread is kept: the loop pays least; its GIL share shows in the real-time figures")


# ------------------------------------------------------------------ 3. lockstep
def bench_lockstep():
    print("\n== lockstep simulator ==")
    prof = C.load_profile()
    build = C.load_sim_build()
    traj = C.load_trajectory("line")
    speeds = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(3):
            res = jobs.track(prof, build, traj, output=Path(tmp) / f"l{k}.mcap")
            speeds.append(res.summary["loop"]["speed_x_realtime"])
    med = statistics.median(speeds)
    report("lockstep speed, paper's line, recording on", med, "x real time", ">= 5", med >= 5,
           spread=f"{min(speeds)}-{max(speeds)}")


# ------------------------------------------------------------------ 1. real time
def bench_realtime(seconds: float):
    print(f"\n== real-time loop at 1 kHz for {seconds:g} s, recording on ==")
    import yaml

    d = yaml.safe_load(open("profiles/trajectories/line.yaml"))
    d["repeats"] = max(1, int(seconds / 0.85) + 1)  # one pass of the line with its settle: ~0.9 s
    prof = C.load_profile()
    build = C.load_sim_build()
    with tempfile.TemporaryDirectory() as tmp:
        tp = Path(tmp) / "long.yaml"
        tp.write_text(yaml.safe_dump(d))
        traj = C.load_trajectory(tp)
        res = jobs.track(prof, build, traj, output=Path(tmp) / "rt.mcap", lockstep=False)
    s = res.summary
    lp = s["loop"]
    lat, cmp_ = lp["lateness_us"], lp["compute_us"]
    rt = lp["realtime"] or {}
    fifo = str(rt.get("sched_fifo", "")).startswith("on")
    print(f"   real-time settings: {', '.join(f'{k} {v}' for k, v in rt.items())}")
    report("run length", lp["sim_s"], "s", ">= 30", lp["sim_s"] >= 30 or None)
    report("lateness p50 / p99 / p99.9 / max", f"{lat['p50']} / {lat['p99']} / {lat['p99.9']} / {lat['max']}", "us",
           "p99 <= 200" + ("" if fifo else " (SCHED_FIFO refused)"), lat["p99"] <= 200 if fifo else None)
    report("missed cycles", f"{s['missed_cycles']} ({lp['missed_pct']} %)", "", "<= 0.5 %", lp["missed_pct"] <= 0.5)
    stp = lp["step_us"]
    report("compute p50 / p99 (estimate, reference, control, checks, record)", f"{cmp_['p50']} / {cmp_['p99']}", "us",
           "p99 <= 100", cmp_["p99"] <= 100)
    report("whole step p50 / p99 incl. the HAL and the inline simulator", f"{stp['p50']} / {stp['p99']}", "us",
           note="the loopback simulator runs inside read(): its physics and frames count here")
    report("recorder drops", s["recorder_dropped"], "", "0", s["recorder_dropped"] == 0)
    if s["fault"]:
        report("fault during the run", s["fault"]["reason"], "", ok=False)
    return s


def bench_realtime_process(seconds: float):
    """The simulator in its own process, over the loopback socketcand server."""
    print(f"\n== real-time loop at 1 kHz for {seconds:g} s, simulator in its own process (socketcand) ==")
    import yaml

    port = 29700 + os.getpid() % 200
    sim = subprocess.Popen([sys.executable, "-m", "rpmctl.cli", "sim", "--listen", f"127.0.0.1:{port}"], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "ready" in sim.stdout.readline()
        with tempfile.TemporaryDirectory() as tmp:
            pd = yaml.safe_load(open("profiles/robot.yaml"))
            pd["drives"] = str(ROOT / "profiles" / "drives.yaml")
            pd["bus"].update(interface="socketcand", channel="can0", simulate=False,
                             options={"host": "127.0.0.1", "port": port, "tcp_tune": True}, tpdo_wait_fraction=0.7)
            pp = Path(tmp) / "p.yaml"
            pp.write_text(yaml.safe_dump(pd))
            d = yaml.safe_load(open("profiles/trajectories/line.yaml"))
            d["repeats"] = max(1, int(seconds / 1.0))
            tp = Path(tmp) / "long.yaml"
            tp.write_text(yaml.safe_dump(d))
            res = jobs.track(C.load_profile(pp), None, C.load_trajectory(tp), output=Path(tmp) / "p.mcap")
        s = res.summary
        lp = s["loop"]
        lat, cmp_ = lp["lateness_us"], lp["compute_us"]
        report("lateness p50 / p99 / p99.9 / max", f"{lat['p50']} / {lat['p99']} / {lat['p99.9']} / {lat['max']}",
               "us", "p99 <= 200", lat["p99"] <= 200)
        report("missed cycles", f"{s['missed_cycles']} ({lp['missed_pct']} %)", "", "<= 0.5 %", lp["missed_pct"] <= 0.5)
        report("compute p50 / p99", f"{cmp_['p50']} / {cmp_['p99']}", "us", "p99 <= 100", cmp_["p99"] <= 100)
        stp = lp["step_us"]
        report("whole step p50 / p99 incl. waiting for TPDOs over TCP", f"{stp['p50']} / {stp['p99']}", "us")
        if s["fault"]:
            report("fault during the run", f"{s['fault']['reason']}: {s['fault']['detail']}", "", ok=False,
                   note="three Python processes relaying frames over TCP on 2 cores")
    finally:
        sim.terminate()
        sim.wait(10)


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
def bench_replay():
    print("\n== replay ==")
    import yaml

    from rpmctl.replay import replay

    with tempfile.TemporaryDirectory() as tmp:
        d = yaml.safe_load(open("profiles/trajectories/line.yaml"))
        d["repeats"] = 10
        tp = Path(tmp) / "long.yaml"
        tp.write_text(yaml.safe_dump(d))
        log = Path(tmp) / "r.mcap"
        jobs.track(C.load_profile(), C.load_sim_build(), C.load_trajectory(tp), output=log)
        speeds = [replay(log).summary for _ in range(3)]
    x = [s["speed_x_realtime"] for s in speeds]
    report(f"replay of a {speeds[0]['duration_s']:.0f} s 1 kHz log (read + recompute)", statistics.median(x),
           "x real time", ">= 50", statistics.median(x) >= 50, spread=f"{min(x)}-{max(x)}",
           note="identical" if speeds[0]["identical"] else "NOT identical")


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


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks")
    ap.add_argument("--seconds", type=float, default=30.0, help="real-time run length (default 30)")
    ap.add_argument("--quick", action="store_true", help="shorter runs (not the published figures)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    ap.add_argument("--skip-process", action="store_true", help="skip the separate-process simulator run")
    args = ap.parse_args()
    secs = 5.0 if args.quick else args.seconds
    print(f"rpmctl benchmarks on {os.cpu_count()} cores, Python {sys.version.split()[0]}")
    bench_compute()
    bench_cyclic_frames()
    bench_recorder()
    bench_bus()
    bench_lockstep()
    bench_identification(args.quick)
    bench_replay()
    bench_realtime(secs)
    if not args.skip_process:
        bench_realtime_process(min(secs, 10.0))
    if args.json:
        Path(args.json).write_text(json.dumps(RESULTS, indent=2))
    missed = [r["name"] for r in RESULTS if r["met"] is False]
    print(f"\n{len(RESULTS)} figures, {len(missed)} targets not met" + (f": {'; '.join(missed)}" if missed else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
