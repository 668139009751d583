"""Where the time of one lockstep cycle goes: ``python -m benchmarks.breakdown [--runs N]``.

The paper's line on the lockstep simulator with recording on (as ``rpmctl track line``),
with perf_counter timers wrapped around the parts of a cycle (inclusive times; the parts
below a part are indented).  The recorder's writer thread runs beside the loop under the
same GIL: its CPU time per cycle is measured separately (``thread_time`` in that thread),
and in lockstep it adds to the wall time almost one for one.  The timers cost about 0.3 us
each, perf_counter plus thread_time (about 10 us of the cycle, counted in the outer
parts).  The wall column includes waits for the GIL and for the CPU (2 shared cores); the
CPU column is the loop thread's own time.
"""

from __future__ import annotations

import argparse
import collections
import functools
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

# (class path, method, label, depth): inclusive timers
PARTS = (
    ("rpmctl.runner:Runner", "_run", "whole run (runner, per cycle)", 0),
    ("rpmctl.loop:ControlLoop", "_step", "loop step", 1),
    ("rpmctl_hal.canopen.hardware:CanopenHardware", "_read", "master read(): SYNC out, TPDOs in", 2),
    ("rpmctl_hal.sim.drives:SimulatedDrives", "_on_sync", "simulated drives: SYNC handler incl. TPDO send", 3),
    ("rpmctl_hal.sim.drives:SimulatedDrives", "_step_physics", "drives: torques + physics", 4),
    ("rpmctl_hal.sim.physics:RobotPhysics", "step", "physics: one RK4 step", 5),
    ("rpmctl_hal.sim.drives:SimulatedDrives", "_sample_encoders", "drives: encoders", 4),
    ("rpmctl_hal.sim.drives:SimulatedDrives", "_tpdo_frames", "drives: TPDO packing", 4),
    ("rpmctl_hal.canopen.hardware:CanopenHardware", "_write", "master write(): RPDOs out (ACTIVE)", 2),
    ("rpmctl_hal.sim.drives:SimulatedDrives", "_on_rpdo", "drives: RPDO handler (x3)", 3),
    ("rpmctl.control:Estimator", "update", "estimator", 2),
    ("rpmctl.control:TaskPD", "compute", "controller", 2),
    ("rpmctl.loop:ControlLoop", "_check_readings", "checks on the readings", 2),
    ("rpmctl.loop:ControlLoop", "_record", "recording (6 x record())", 2),
    ("rpmctl.runner:Runner", "_after_step", "runner: until/progress after the step", 1),
)


def _resolve(path):
    mod, cls = path.split(":")
    __import__(mod)
    return getattr(sys.modules[mod], cls)


def _instrument(acc, cnt):
    undo = []
    pc, tt = time.perf_counter, time.thread_time
    for path, name, label, _ in PARTS:
        cls = _resolve(path)
        f = getattr(cls, name)

        def make(f, label):
            @functools.wraps(f)
            def w(*a, **k):
                t, c = pc(), tt()
                try:
                    return f(*a, **k)
                finally:
                    acc[label] += pc() - t
                    acc[label, "cpu"] += tt() - c
                    cnt[label] += 1
            return w

        setattr(cls, name, make(f, label))
        undo.append((cls, name, f))
    return undo


def _writer_cpu():
    """Wrap the recorder's writer thread to measure its CPU time."""
    from rpmctl import recorder as R

    box = {"cpu": 0.0}
    orig = R.Recorder._run

    def run(self):
        t = time.thread_time()
        try:
            orig(self)
        finally:
            box["cpu"] += time.thread_time() - t

    R.Recorder._run = run
    return box, (R.Recorder, "_run", orig)


def measure(runs: int = 1) -> dict:
    """One warm-up track and ``runs`` instrumented ones: per-cycle microseconds per part."""
    from rpmctl import config as C
    from rpmctl import jobs

    prof, build, traj = C.load_profile(), C.load_sim_build(), C.load_trajectory("line")
    acc, cnt = collections.Counter(), collections.Counter()
    with tempfile.TemporaryDirectory() as tmp:
        jobs.track(prof, build, traj, output=Path(tmp) / "warm.mcap")
        box, wr = _writer_cpu()
        undo = _instrument(acc, cnt) + [wr]
        try:
            cycles, wall, main_cpu = 0, 0.0, 0.0
            speeds = []
            for k in range(runs):
                res = jobs.track(prof, build, traj, output=Path(tmp) / f"b{k}.mcap")
                lp = res.summary["loop"]
                cycles += res.summary["cycles"]
                wall += lp["wall_s"]
                speeds.append(lp["speed_x_realtime"])
        finally:
            for cls, name, f in undo:
                setattr(cls, name, f)
    steps = cnt["loop step"] or 1
    rows = []
    for _, _, label, depth in PARTS:
        rows.append((label, depth, round(acc[label] / steps * 1e6, 1), round(acc[label, "cpu"] / steps * 1e6, 1),
                     round(cnt[label] / steps, 2) if depth else None))
    inner = [p[2] for p in PARTS if p[3] == 2]
    own = [(acc["loop step", k] if k else acc["loop step"]) - sum(acc[(x, k) if k else x] for x in inner)
           for k in (None, "cpu")]
    rows.insert(2, ("loop's own code (step minus the parts below it)", 2, round(own[0] / steps * 1e6, 1),
                    round(own[1] / steps * 1e6, 1), None))
    rows.append(("recorder writer thread (beside the loop, same GIL)", 0, None, round(box["cpu"] / steps * 1e6, 1), None))
    return {"rows": rows, "cycles": steps, "speed_x_realtime": statistics.median(speeds),
            "wall_us_per_cycle": round(wall / steps * 1e6, 1)}


def print_rows(res: dict, out=print) -> None:
    out(f"   {'':60s} {'wall':>8s}    {'CPU':>8s}  (us per cycle; CPU = this thread's, no GIL waits)")
    for label, depth, us, cpu, calls in res["rows"]:
        c = f"  ({calls:g} calls)" if calls not in (None, 1.0) else ""
        w = f"{us:8.1f}" if us is not None else f"{'':8s}"
        out(f"   {'  ' * depth}{label:{60 - 2 * depth}s} {w}    {cpu:8.1f}{c}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.breakdown")
    ap.add_argument("--runs", type=int, default=2)
    args = ap.parse_args(argv)
    res = measure(args.runs)
    print(f"lockstep, paper's line, recording on: {res['cycles']} cycles, instrumented speed "
          f"{res['speed_x_realtime']}x real time")
    print_rows(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
