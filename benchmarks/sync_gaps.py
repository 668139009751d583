"""SYNC gaps on the wire while a drive is OPERATION ENABLED, across a daemon session.

The simulated robot runs in its own process (``rpmctl sim --listen``), the daemon on a
socketcand profile at 250 Hz, and a sniffer (a third socketcand client of the same hub)
records every frame with the hub's own timestamp.  The session: ``enable``, two ``track``
jobs back to back, a ``calibrate`` (small paths; identification in its worker process
while the robot holds), ``disable``.  Reported: the largest gap between two SYNC frames
while any drive's last TPDO statusword said OPERATION ENABLED, in periods (target <= 5),
the gap distribution, and the largest gap less the machine's own stalls (see CANARY).

    .venv/bin/python -m benchmarks.sync_gaps [--repeats 1]

``measure()`` is also used by tests/test_service_sync_gaps.py.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

from benchmarks.procs import end

ROOT = Path(__file__).resolve().parent.parent
RPMCTL = [sys.executable, "-m", "rpmctl.cli"]
RATE_HZ = 250


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Sniffer:
    """Every frame on the hub: (hub timestamp, id, data)."""

    def __init__(self, port: int):
        import can

        self.bus = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=port)
        self.frames: list[tuple[float, int, bytes]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(0.1)
            if m is not None:
                self.frames.append((m.timestamp, m.arbitration_id, bytes(m.data)))

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.bus.shutdown()


# One per CPU, pinned, at SCHED_FIFO 99, memory locked, in a process of its own (no GIL
# shared with anyone): sleeps 1 ms at a time and records a wake-up more than 2 ms after the
# one before it was due only when the guest's scheduler did not keep it waiting (its schedstat
# run_delay grew by less than 0.5 ms since): then the lateness is the vCPU itself not running, the VM's
# host, and not RT throttling, a non-preemptible kernel path or a higher-priority task in
# this guest, which would delay rpmctl's threads as rpmctl's own doing.  A kernel trace of
# one late SYNC showed the daemon's SCHED_FIFO 80 loop thread woken on an idle vCPU and run
# 16 ms later with nothing else running there.  It exits with its parent, and at once where
# SCHED_FIFO is refused (then nothing is subtracted).
CANARY = r"""
import ctypes, json, os, signal, sys, time
os.sched_setaffinity(0, {int(sys.argv[1])})
parent = os.getppid()
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
except OSError:
    print(json.dumps({"ready": True, "rt": False}), flush=True)
    print(json.dumps({"rt": False, "stalls": []}), flush=True)
    sys.exit(0)
try:
    ctypes.CDLL("libc.so.6", use_errno=True).mlockall(3)  # MCL_CURRENT | MCL_FUTURE: no page fault counts
except OSError:
    pass
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
def run_delay(f=open("/proc/thread-self/schedstat")):
    f.seek(0)
    return int(f.read().split()[1]) * 1e-9
stalls = []
print(json.dumps({"ready": True, "rt": True}), flush=True)
d0 = run_delay()
t0 = time.time()
while not stop and os.getppid() == parent:
    ts = time.time()
    time.sleep(0.001)
    t1 = time.time()
    d1 = run_delay()
    if d1 - d0 < 0.0005:  # not kept waiting since the last wake-up (RT throttling would show here)
        if ts - t0 > 0.002:  # the vCPU stalled while this loop ran (from its wake-up to its sleep)
            stalls.append((t0, ts))
        if t1 - ts > 0.003:  # a wake-up more than 2 ms late
            stalls.append((ts + 0.001, t1))
    t0, d0 = t1, d1
print(json.dumps({"rt": True, "stalls": stalls}), flush=True)
"""


class Canaries:
    """The machine's own stalls during a session, per CPU (see CANARY)."""

    def __init__(self):
        self.procs = []
        self.stalls: dict[int, list[tuple[float, float]]] = {}
        self.rt = False
        try:
            for cpu in sorted(os.sched_getaffinity(0)):
                p = subprocess.Popen([sys.executable, "-c", CANARY, str(cpu)], stdout=subprocess.PIPE, text=True)
                self.procs.append((cpu, p))
            ready = [json.loads(p.stdout.readline() or "{}") for _, p in self.procs]
            self.rt = bool(ready) and all(r.get("rt") for r in ready)
        except (OSError, ValueError):
            self.rt = False
        if not self.rt:  # refused or failed: no canary, every gap counts
            self.close()

    def close(self) -> None:
        for cpu, p in self.procs:
            if p.poll() is None:
                p.terminate()
        for cpu, p in self.procs:
            try:
                out, _ = p.communicate(timeout=10)
                self.stalls[cpu] = [tuple(x) for x in json.loads(out.strip().splitlines()[-1])["stalls"]]
            except (subprocess.TimeoutExpired, ValueError, IndexError, KeyError):
                p.kill()
                p.wait(5)
                self.stalls[cpu] = []
        self.procs = []

    def stalls_between(self, a: float = -math.inf, b: float = math.inf) -> list[tuple[float, float]]:
        """The stalls of any CPU that overlap [a, b]: (their length inside it, when they ended),
        in s, longest first (call after close())."""
        return sorted(((min(y, b) - max(x, a), y) for iv in self.stalls.values() for x, y in iv if y > a and x < b),
                      reverse=True)

    def excused(self, t_prev: float, t: float, period_s: float, cpus=None) -> float:
        """How much of the SYNC gap (t_prev, t] the host's stalls explain: on a CPU the loop
        thread was seen on in the gap (``cpus``; every CPU when not known; the others: below),
        the run of stalls that ended within 1.5 periods before the SYNC came (that one held it
        back), with the stalls before it that follow one another by less than a period; their overlap with the gap,
        the best CPU's.  The holes between the stalls of the run, and all before the run began,
        stay the daemon's: a loop already late when the host took its vCPU, a pause of its own
        on another CPU, a stall long before the SYNC.

        (Until this round a single stall had to begin by the time the SYNC was due, or nothing
        was excused.  A kernel trace of a 45 ms gap that rule left unexplained showed the loop
        thread woken on time, kept off its vCPU 4 ms by short host stalls (timer interrupts
        arriving in a batch; the canary's run_delay grew by 1.4 ms there, so that part was not
        recorded as the host's), then 33 ms of that vCPU not running at all: no event of any kind
        on it, the armed 1 ms canary timer included.)

        On a CPU the loop thread was not seen on, the run must have ended within half a period
        before the SYNC: on a host that stops both vCPUs ~100 ms at a time, gaps of 26 periods
        ended 0.2-1.5 ms after a stall of the other vCPU, with none on the loop's own."""
        best = 0.0
        for cpu, intervals in self.stalls.items():
            # on a CPU the loop was not seen on, only a run that ended within half a period of the
            # SYNC: the SYNC came the moment that vCPU ran again (a GIL holder or the relay there,
            # which the sampler, itself on a stopped vCPU, may not have seen)
            mine = cpus is None or cpu in cpus
            inside = sorted((a, b) for a, b in intervals if b > t_prev and a < t)
            if not inside or not inside[-1][1] > t - (1.5 if mine else 0.5) * period_s:
                continue
            if not mine and inside[-1][1] > t + 0.25 * period_s:
                continue  # still stopped after the SYNC came: it did not hold it back
            k = len(inside) - 1
            while k > 0 and inside[k][0] - inside[k - 1][1] < period_s:
                k -= 1
            best = max(best, sum(min(b, t) - max(a, t_prev) for a, b in inside[k:]))
        return best


class LoopCpu:
    """Where the daemon's loop thread (its SCHED_FIFO 80 thread) runs, or last ran while it
    sleeps: its CPU from /proc/<pid>/task/<tid>/stat (field 39), sampled every millisecond
    from a thread here (observation only); ``seen(a, b)``: the CPUs it was on in [a, b], None
    when unknown."""

    def __init__(self, pid: int, priority: int = 80):
        self.path = None
        for tid in sorted(os.listdir(f"/proc/{pid}/task"), key=int):
            try:
                f = open(f"/proc/{pid}/task/{tid}/stat").read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(f[38]) == os.SCHED_FIFO and int(f[37]) == priority:
                self.path = f"/proc/{pid}/task/{tid}/stat"
                break
        self.samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        if self.path is not None:
            self._t.start()

    def _run(self) -> None:
        try:
            f = open(self.path)
        except OSError:
            return
        last = None
        while not self._stop.wait(0.001):
            try:
                f.seek(0)
                cpu = int(f.read().rsplit(")", 1)[1].split()[36])
            except (OSError, ValueError, IndexError):
                return
            if cpu != last:
                self.samples.append((time.time(), cpu))
                last = cpu

    def close(self) -> None:
        self._stop.set()
        if self._t.is_alive():
            self._t.join(2)

    def seen(self, a: float, b: float):
        if not self.samples:
            return None
        out = set()
        for k, (t, cpu) in enumerate(self.samples):
            end = self.samples[k + 1][0] if k + 1 < len(self.samples) else math.inf
            if t <= b and end >= a:
                out.add(cpu)
        return out or None


def _quantile(sorted_values, q: float, period_s: float):
    """The q-quantile of sorted gaps (s), in periods; None without any."""
    n = len(sorted_values)
    return round(sorted_values[min(n - 1, int(q * n))] / period_s, 2) if n else None


def analyse(frames, period_s: float, nodes=(1, 2, 3), canaries: "Canaries | None" = None,
            loop_cpu: "LoopCpu | None" = None) -> dict:
    """Largest SYNC gap while any drive was OPERATION ENABLED (by its last TPDO statusword)."""
    from rpmctl_hal import cia402

    state = {n: None for n in nodes}
    last_sync = None
    gaps_raw, times = [], []
    worst = (0.0, None)
    for t, cid, data in sorted(frames, key=lambda f: f[0]):
        if 0x181 <= cid <= 0x1FF and cid - 0x180 in state and len(data) >= 2:
            state[cid - 0x180] = cia402.decode_status(int.from_bytes(data[:2], "little"))
        elif cid == 0x080:
            enabled = any(s is cia402.State.OPERATION_ENABLED for s in state.values())
            if last_sync is not None and enabled:
                g = t - last_sync
                gaps_raw.append(g)
                times.append(t)
                if g > worst[0]:
                    worst = (g, t)
            last_sync = t
    gaps = sorted(gaps_raw)
    n = len(gaps)

    def pct(p):
        return _quantile(gaps, p / 100, period_s)

    top = sorted(((g, t) for g, t in zip(gaps_raw, times)), reverse=True)[:5]
    out = {"worst_at": [(round(g / period_s, 1), t) for g, t in top], "sync_gaps_with_torque": n, "max_gap_ms": round(worst[0] * 1e3, 2),
           "max_gap_periods": round(worst[0] / period_s, 2), "p50_periods": pct(50), "p99_periods": pct(99),
           "p999_periods": pct(99.9), "gaps_over_5_periods": sum(1 for g in gaps if g > 5 * period_s),
           "frames": len(frames)}
    if canaries is not None and canaries.rt:
        # each gap less the run of host stalls that held its SYNC back on the loop's CPU (Canaries.excused): what the machine does not explain
        def seen(a, b):
            return loop_cpu.seen(a - 0.001, b) if loop_cpu is not None else None

        rest = [(g - canaries.excused(t - g, t, period_s, seen(t - g, t)), g, t) for g, t in zip(gaps_raw, times)]
        r, g, t = max(rest, default=(0.0, 0.0, None))
        all_stalls = [y - x for iv in canaries.stalls.values() for x, y in iv]
        adjusted = [(gg, rr) for rr, gg, tt in rest if rr < gg]
        worst_left = next((rr for rr, gg, tt in rest if tt == worst[1]), 0.0)  # the largest raw gap's, already judged
        out.update(max_unexplained_gap_periods=round(r / period_s, 2),
                   p999_unexplained_periods=_quantile(sorted(x[0] for x in rest), 0.999, period_s),
                   unexplained_worst={"raw_periods": round(g / period_s, 1), "unexplained_periods": round(r / period_s, 2),
                                      "t": t, "gap_s": None if t is None else (round(t - g, 4), round(t, 4)),
                                      # the stalls and the CPUs near it, to see why they did not explain it
                                      "stalls_near": None if t is None else {
                                          cpu: [(round(a, 4), round(b, 4)) for a, b in iv if b > t - g - 0.05 and a < t + 0.05]
                                          for cpu, iv in canaries.stalls.items()},
                                      "loop_cpus": None if t is None else sorted(seen(t - g, t) or ())},
                   largest_gap_left_periods=round(worst_left / period_s, 2),
                   machine_stalls={"count": len(all_stalls), "max_ms": round(max(all_stalls, default=0.0) * 1e3, 2),
                                   "total_ms": round(sum(all_stalls) * 1e3, 1), "gaps_adjusted": len(adjusted),
                                   "excused_ms": round(sum(gg - rr for gg, rr in adjusted) * 1e3, 1)})
    else:
        out.update(max_unexplained_gap_periods=out["max_gap_periods"], p999_unexplained_periods=out["p999_periods"],
                   unexplained_worst=None, largest_gap_left_periods=out["max_gap_periods"],
                   machine_stalls=None)  # no SCHED_FIFO canary here: every gap counts
    return out


def stall_fault_gap_s(fault) -> "float | None":
    """The gap (s) of the loop's stall fault ({reason, detail}), None for any other fault."""
    import re

    m = re.match(r"([0-9.]+) s since the last completed cycle", (fault or {}).get("detail", ""))
    return float(m.group(1)) if m and fault.get("reason") == "stall" else None


def _phase_of(t: float, marks: dict) -> str:
    name, t0 = "before enable", None
    for k, v in marks.items():
        if t >= v:
            name, t0 = k, v
    return name if t0 is None else f"{name} +{t - t0:.2f} s"


def _ask(sock, req, timeout=60.0):
    from rpmctl.client import ask

    return ask(sock, req, timeout)


def _job(sock, req, timeout=300.0) -> dict:
    from rpmctl.client import DaemonClient

    with DaemonClient(sock, timeout) as c:
        c.send(req)
        for r in c.replies():
            if r.get("event") in ("done", "rejected") or (r.get("ok") is False and "event" not in r):
                return r
    raise RuntimeError("the daemon closed the connection")


def measure(tmp: Path, *, slow_client: bool = False, max_stall_s: float | None = None) -> dict:
    """One session; the figures and each job's outcome."""
    from rpmctl.client import wait_ready

    tmp = Path(tmp)
    port = _free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    sim = subprocess.Popen(RPMCTL + ["sim", "--listen", f"127.0.0.1:{port}"], cwd=ROOT, env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    daemon = None
    journal = None
    sniffer = None
    canaries = None
    loop_cpu = None
    try:
        canaries = Canaries()
        if "ready" not in sim.stdout.readline():
            raise RuntimeError("rpmctl sim did not start")
        sniffer = Sniffer(port)
        prof = yaml.safe_load(open(ROOT / "profiles/robot.yaml"))
        prof["drives"] = str(ROOT / "profiles/drives.yaml")
        prof["bus"]["eds"] = str((ROOT / "profiles" / prof["bus"].get("eds", "drive.eds")).resolve())
        prof["control"].update(rate_hz=RATE_HZ, velocity_filter_hz=60, kp_n_per_m=[10000, 10000],
                               kv_n_s_per_m=[150, 150])
        if max_stall_s is not None:  # a test on a loaded machine: the session, not the stall fault
            prof.setdefault("limits", {}).update(max_stall_s=max_stall_s, missed_cycle_streak=50,
                                                 encoder_jump_factor=10.0, following_error_mm=40,
                                                 following_error_per_m_s_mm=50, closure_tolerance_mm=20)
        prof["bus"].update(interface="socketcand", channel="can0", simulate=False,
                           options={"host": "127.0.0.1", "port": port, "tcp_tune": True},
                           tpdo_wait_fraction=0.8, stale_cycles_fault=10 if max_stall_s is None else 50)
        if max_stall_s is not None:  # as tests/data/profile-service.yaml: 500 ms, the heartbeat thread
            prof["bus"]["heartbeat_timeout_factor"] = 5.0  # delayed on a loaded machine (CI: 250 ms passed once)
        pf = tmp / "robot-socketcand.yaml"
        pf.write_text(yaml.safe_dump(prof))
        sock = str(tmp / "gaps.sock")
        cfg = tmp / "svc.yaml"
        cfg.write_text(yaml.safe_dump({"profile": str(pf), "socket": sock, "log_dir": str(tmp)}))
        # the daemon's journal to a file: a pipe no one reads would block its logging once full
        journal = open(tmp / "daemon.log", "w")
        daemon = subprocess.Popen(RPMCTL + ["serve", "--config", str(cfg)], cwd=ROOT, env=env,
                                  stdout=subprocess.DEVNULL, stderr=journal, text=True)
        wait_ready(sock, 60.0)
        loop_cpu = LoopCpu(daemon.pid)  # (its loop thread exists once the socket is ready)
        line = (ROOT / "profiles/trajectories/line.yaml").read_text()
        results = {}
        details = {}  # each job's fault (reason, detail), None when it had none
        done_at = {}  # when each job's reply came
        t0 = time.monotonic()
        marks = {"enable": time.time()}
        results["enable"] = _ask(sock, {"cmd": "enable"})
        stalled = None
        if slow_client:  # a client that starts nothing, asks for status and never reads again
            stalled = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            stalled.connect(sock)
            stalled.sendall(b'{"cmd": "status"}\n' * 2000)
        for k in (1, 2):
            marks[f"track{k}"] = time.time()
            r = _job(sock, {"cmd": "track", "name": "line.yaml", "trajectory": line,
                            "output": str(tmp / f"track{k}.mcap")})
            results[f"track{k}"] = r.get("outcome") or r.get("error")
            details[f"track{k}"] = r.get("fault")
            done_at[f"track{k}"] = time.time()
            if str(results[f"track{k}"]).startswith("faulted"):  # as an operator would: reset, enable, go on
                results[f"track{k}_recovery"] = (_ask(sock, {"cmd": "reset"}).get("ok"),
                                                 _ask(sock, {"cmd": "enable"}).get("ok"))
        marks["calibrate"] = time.time()
        # the mini path with 16 stations: one whose window a host stall swallows is left out (12 would not be enough)
        mini = (ROOT / "tests/data/calibration_mini.yaml").read_text().replace("count: 12", "count: 16")
        r = _job(sock, {"cmd": "calibrate", "path": mini,
                        "validation": (ROOT / "tests/data/validation_mini.yaml").read_text(),
                        "output": str(tmp / "cal.yaml"), "log": str(tmp / "cal.mcap")})
        results["calibrate"] = r.get("outcome") or r.get("error")
        details["calibrate"] = r.get("fault")
        done_at["calibrate"] = time.time()
        if str(results["calibrate"]).startswith("faulted"):
            results["calibrate_recovery"] = (_ask(sock, {"cmd": "reset"}).get("ok"),)
        marks["disable"] = time.time()
        results["disable"] = _ask(sock, {"cmd": "disable"})
        marks["end"] = time.time()
        time.sleep(0.5)
        status = _ask(sock, {"cmd": "status"})
        wall = time.monotonic() - t0
        if stalled is not None:
            stalled.close()
    finally:
        if sniffer is not None:
            sniffer.close()
        if daemon is not None:
            end(daemon, 20)
        if journal is not None:
            journal.close()
        end(sim)
        if canaries is not None:
            canaries.close()
        if loop_cpu is not None:
            loop_cpu.close()
    out = analyse(sniffer.frames, 1.0 / RATE_HZ, canaries=canaries, loop_cpu=loop_cpu)
    out["loop_cpu_changes"] = len(loop_cpu.samples) if loop_cpu is not None and loop_cpu.path else None
    out["worst_at"] = [(g, _phase_of(t, marks)) for g, t in out["worst_at"]]
    if out["unexplained_worst"] is not None and out["unexplained_worst"]["t"] is not None:
        out["unexplained_worst"]["t"] = _phase_of(out["unexplained_worst"]["t"], marks)
    # the host's stalls (any vCPU, by the canaries) in each job, to judge its outcome by: each one's
    # length and how long before the job's reply it ended (ms), longest first
    out["job_host_stalls"] = {}
    if canaries is not None and canaries.rt:
        for job, t_done in done_at.items():
            out["job_host_stalls"][job] = [(round(ms * 1e3, 1), round((t_done - end) * 1e3, 1))
                                           for ms, end in canaries.stalls_between(marks[job], t_done)[:5]]
    faulted = [k for k, v in details.items() if v]
    warnings = [ln for ln in (tmp / "daemon.log").read_text().splitlines() if ln.startswith(("WARNING", "ERROR", "CRITICAL"))]
    out.update(session_s=round(wall, 1), jobs=results, job_faults=details,
               daemon_journal_warnings=warnings[-20:] if faulted else len(warnings), daemon_missed_cycles=status.get("missed_cycles"),
               daemon_fault=status.get("fault"))
    return out


def main() -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--slow-client", action="store_true", help="a client that stops reading, during the session")
    args = ap.parse_args()
    worst = unexplained = stall = 0.0
    canaries = True
    for k in range(args.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            r = measure(Path(tmp), slow_client=args.slow_client)
        print(json.dumps(r), flush=True)
        worst = max(worst, r["max_gap_periods"])
        unexplained = max(unexplained, r["max_unexplained_gap_periods"])
        if r["machine_stalls"] is None:
            canaries = False
        else:
            stall = max(stall, r["machine_stalls"]["max_ms"])
    print(f"largest SYNC gap with a drive OPERATION ENABLED: {worst} periods (target <= 5): "
          + ("met" if worst <= 5 else "NOT MET"))
    if canaries:
        print(f"  less the host's stalls of the vCPUs (a SCHED_FIFO 99 canary per CPU; the longest {stall} ms): "
              f"{unexplained} periods (target <= 5): " + ("met" if unexplained <= 5 else "NOT MET"))
    else:
        print("  (no canary: SCHED_FIFO refused here; nothing subtracted)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
