"""Where the time of one lockstep cycle goes: ``python -m benchmarks.breakdown [--runs N]``.

The paper's line on the lockstep simulator with recording on (as ``rpmctl track line``),
with perf_counter timers wrapped around the parts of a cycle (inclusive times; the parts
below a part are indented).  The recorder's MCAP writer runs in a process of its own (the
loop's process pays the record() calls, inside "recording", and a helper thread that is
measured separately).  The timers' own cost (perf_counter and
thread_time, about 1 us per wrapped call here) is measured on an empty function and subtracted
per call from each part and from the parts above it.  The wall column includes waits for the GIL and for the CPU (2 shared cores); the
CPU column is the loop thread's own time.
"""

from __future__ import annotations

import argparse
import collections
import functools
import statistics
import sys
import tempfile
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


def _timer_cost(n: int = 20000) -> tuple[float, float]:
    """What one wrapped call costs the timers themselves (wall, CPU seconds): measured on an
    empty function with the same wrapper, subtracted per call from every part."""
    acc, cnt = collections.Counter(), collections.Counter()
    pc, tt = time.perf_counter, time.thread_time

    def empty():
        return None

    def w():
        t, c = pc(), tt()
        try:
            return empty()
        finally:
            acc["x"] += pc() - t
            acc["x", "cpu"] += tt() - c
            cnt["x"] += 1

    best = None
    for _ in range(3):
        t0, c0 = pc(), tt()
        for _ in range(n):
            w()
        bare0, bc0 = pc(), tt()
        for _ in range(n):
            empty()
        bare = (pc() - bare0, tt() - bc0)
        one = ((bare0 - t0 - bare[0]) / n, (bc0 - c0 - bare[1]) / n)
        best = one if best is None or one[0] < best[0] else best
    return best


def _writer_cpu():
    """Wrap the recorder's helper thread (loop's process) to measure its CPU time."""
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
            cycles, wall = 0, 0.0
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
    # every part's inclusive time holds its own timers' cost and that of the wrapped calls
    # below it: subtract both, per call (the timers are a syscall each here, ~1 us a call)
    cost_w, cost_c = _timer_cost()
    children: dict = collections.defaultdict(list)
    stack: list = []
    for _, _, label, depth in PARTS:
        while stack and stack[-1][1] >= depth:
            stack.pop()
        for parent, _ in stack:
            children[parent].append(label)
        stack.append((label, depth))
    for _, _, label, _ in PARTS:
        calls = cnt[label] + sum(cnt[c] for c in children[label])
        acc[label] -= calls * cost_w
        acc[label, "cpu"] -= calls * cost_c
    rows = []
    for _, _, label, depth in PARTS:
        rows.append((label, depth, round(acc[label] / steps * 1e6, 1), round(acc[label, "cpu"] / steps * 1e6, 1),
                     round(cnt[label] / steps, 2) if depth else None))
    inner = [p[2] for p in PARTS if p[3] == 2]
    own = [(acc["loop step", k] if k else acc["loop step"]) - sum(acc[(x, k) if k else x] for x in inner)
           for k in (None, "cpu")]
    rows.insert(2, ("loop's own code (step minus the parts below it)", 2, round(own[0] / steps * 1e6, 1),
                    round(own[1] / steps * 1e6, 1), None))
    whole = [acc["whole run (runner, per cycle)", k] if k else acc["whole run (runner, per cycle)"] for k in (None, "cpu")]
    step = [acc["loop step", k] if k else acc["loop step"] for k in (None, "cpu")]
    rows.insert([r[0] for r in rows].index("runner: until/progress after the step"),
                ("runner's own code incl. the until-predicate (whole run minus loop step)", 1,
                 round((whole[0] - step[0]) / steps * 1e6, 1), round((whole[1] - step[1]) / steps * 1e6, 1), None))
    rows.append(("recorder helper thread (loop's process; the writer is a process)", 0, None,
                 round(box["cpu"] / steps * 1e6, 1), None))
    return {"rows": rows, "cycles": steps, "speed_x_realtime": statistics.median(speeds),
            "wall_us_per_cycle": round(wall / steps * 1e6, 1),
            "timer_cost_us": (round(cost_w * 1e6, 2), round(cost_c * 1e6, 2))}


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
    print(f"   (the timers' own cost, {res['timer_cost_us'][0]} us wall / {res['timer_cost_us'][1]} us CPU per wrapped "
          "call, is subtracted from every part)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
