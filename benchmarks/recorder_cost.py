"""What the recorder costs the loop's process, now that the MCAP writing runs in a writer
process of its own (``python -m benchmarks`` calls :func:`measure`).

The loop's thread pays 6 x ``record()`` per cycle (a deque append each, and every 120
records one pickle and one non-blocking ``os.write``); the recorder's helper thread wakes
a few times a second; the writer process's CPU is beside it, on the other core.  Measured
with CPU clocks (robust to the machine's other load): the caller's ``thread_time`` for the
record() calls against the same loop calling a no-op, the whole process's ``process_time``
for everything the recorder adds in the loop's process (its helper thread included), and
the writer process's CPU from ``/proc/<pid>/stat`` (its throughput: in lockstep, where the
loop waits for it, it bounds the speed).
"""

from __future__ import annotations

import os
import random
import tempfile
import time
from pathlib import Path


def _cycles(n: int):
    """Fresh tuples like the loop's (new floats every cycle: pickle cannot share them)."""
    r = random.Random(1).random
    out = []
    for k in range(n):
        js = (r(), r(), r(), r(), r(), r(), 972217 + k, 3168096 - k, -1204501, r(), r(), r(), 0x237, 0x237, 0x237, 7)
        out.append((k * 1e-3, [("/joint_state", js), ("/task_state", (r(), r(), r(), r(), r())),
                               ("/reference", (r(), r(), r(), r(), r(), r(), 1, 2)),
                               ("/command", (r(), r(), r(), r(), r(), r(), r(), r(), 0)),
                               ("/loop", (k, r(), r(), 0, 0)), ("/sim/truth", (r(), r(), r(), r()))]))
    return out


def _proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measure(n: int = 20000, repeats: int = 3) -> dict:
    from rpmctl.recorder import Recorder, writer_service

    cycles = _cycles(n)
    writer_service()  # warm (as after the first recorder of a process)
    best = {}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(repeats):
            def noop(topic, t, values):
                pass

            t0 = time.thread_time()
            for t, recs in cycles:
                for topic, v in recs:
                    noop(topic, t, v)
            base = time.thread_time() - t0

            rec = Recorder(Path(tmp) / f"r{rep}.mcap", backpressure=True, queue_size=50_000)
            pid = rec._svc.proc.pid
            w0 = _proc_cpu_s(pid)
            p0, t0, wall0 = time.process_time(), time.thread_time(), time.perf_counter()
            record = rec.record
            for t, recs in cycles:
                for topic, v in recs:
                    record(topic, t, v)
            loop_thread = time.thread_time() - t0
            rec.close()
            proc = time.process_time() - p0
            wall = time.perf_counter() - wall0
            writer = _proc_cpu_s(pid) - w0
            assert rec.dropped == 0 and rec.written == 6 * n, (rec.dropped, rec.written)
            many = Recorder(Path(tmp) / f"m{rep}.mcap", backpressure=True, queue_size=50_000)
            t0 = time.thread_time()
            for t, recs in cycles:
                many.record_many(t, tuple(recs))  # (the loop builds this tuple instead of 6 calls)
            many_thread = time.thread_time() - t0
            many.close()
            row = {
                "record_many_us": many_thread / n * 1e6,  # one call per cycle
                "record_calls_us": loop_thread / n * 1e6,  # 6 x record(), as the loop pays them
                "noop_calls_us": base / n * 1e6,  # 6 calls of a no-op function: the calls alone
                "process_us": proc / n * 1e6,  # + the helper thread, close()
                "writer_process_us": writer / n * 1e6,  # tick resolution 10 ms: n >= 20000
                "waited_s": rec.waited_s,
                "wall_us": wall / n * 1e6,
            }
            for k, v in row.items():
                best[k] = min(best.get(k, v), v)
    return best

