"""Clocks for the loop.  The runner is the only place that reads the clock.

Real time: absolute deadlines from ``time.monotonic_ns()`` (``time.sleep`` sleeps with
``clock_nanosleep`` to an absolute deadline internally on 3.11), the last ``spin_us``
before each deadline spent spinning (measured here: lateness p99 25-45 us against
170-180 us sleeping all the way, for about a fifth of a core); lateness and compute are
measured every cycle; a cycle later than a whole period counts the periods it missed
and skips them: the next deadline is the next one in the future, never a burst.

Lockstep: ``now = k * period`` with no sleeping: the simulator advances the physics by one
period per SYNC, so a run is deterministic.

Real-time set-up (when permitted): SCHED_FIFO for the loop thread, mlockall,
``/dev/cpu_dma_latency`` held at 0, the garbage collector frozen and disabled, a short GIL
switch interval.  What was refused is reported, never fatal.  It is done once per
:class:`RealtimeSession`, which lives across runs (the daemon holds one for its life, a
standalone job one per job): a run starts no set-up pause.  The garbage collector runs only
while no drive can produce torque: every ``gc_interval_s`` of loop time in real time (when
the drives are disabled then), or on request (``collect_garbage()``).

Pauses between runs: while torque is possible (the loop's ``torque_possible()``) the time
between two runs is not left out: it arrives as missed cycles and as one long gap, which
the loop's stall check judges.  Only a pause with every drive disabled re-anchors the
grid (counted in ``RunStats.idle_pause_s``).

The idle rate (real time only): with ``idle_rate_hz`` set, a loop that is IDLE with every drive
confirmed disabled and nothing requested (``ControlLoop.quiescent()``) for ``idle_after_s`` is
cycled at that rate instead of the full one: the hardware first stops the drives' SYNC
supervision (``enter_idle_rate()``: 0x1006 = 0, one SDO per cycle at the full rate); the master
heartbeat still goes out from each read() when due (the rate is validated against the drives'
heartbeat consumer time and the loop's stall limit).  When anything is asked (an enable, a plan,
a reset) or a drive is no longer seen disabled, the runner returns to the full rate and the
hardware restores 0x1006 (``leave_idle_rate()``, the SDOs beside cycles at the full rate) before
the loop takes the request: a request from another thread ends the idle sleep at once (the loop's
request_*() set an Event), so an enable from idle waits for the wake-up and those SDOs only; the
loop keeps an enable pending while the hardware is at the idle rate.  A restore that failed (the
loop faults ``idle_rate``) is tried again at the next enable.  Idle cycles are counted apart
(``RunStats.idle_cycles``, ``idle_s``): they are neither missed cycles nor in the lateness
figures.  In lockstep the idle rate does not apply (the simulated clock advances only with the
cycles; nothing runs between them).

Host-side fault injection: ``faults`` of kind ``loop_stall`` block the loop thread for
``value`` s at their cycle or time (``self._sleep``: every other thread keeps running); in
lockstep the loop's clock jumps by ``value`` instead.
"""

from __future__ import annotations

import ctypes
import gc
import logging
import math
import os
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
from rpmctl_hal.base import mid_period_delay

from .errors import ConfigError

log = logging.getLogger(__name__)

MCL_CURRENT, MCL_FUTURE = 1, 2

# The real-time loop's GIL courtesy window.  A helper thread of the loop's process (the
# recorder's writer) that runs pure Python takes the GIL from the loop: with the switch
# interval at 0.1 ms every forced switch costs the loop a slice (measured at 1 kHz with the
# inline simulator: lateness p99 440-710 us and compute p99 315-470 us with recording on,
# 110-160 and 110-140 us with the writer idle).  While a real-time run cycles, the runner
# publishes here when its next deadline is (0 while it steps); :func:`loop_is_quiet` tells a
# helper whether it may take the GIL now.
_QUIET_UNTIL_NS: list = [None]  # None: no real-time loop cycling in this process
_STEP_NS: list = [0]  # the period of its steps at the full rate; 0 at the idle rate (no torque: no alignment)


def loop_is_quiet(margin_us: float = 150.0) -> bool:
    """True unless a real-time loop of this process steps now or wakes within ``margin_us``.

    For helper threads that share the loop's GIL: do a small piece of work (a few records)
    while this is True, else sleep briefly (``time.sleep`` releases the GIL).  Always True
    in lockstep and when no run is active.
    """
    until = _QUIET_UNTIL_NS[0]
    return until is None or time.monotonic_ns() < until - margin_us * 1000.0


def off_cycle_delay(min_s: float) -> float:
    """Seconds from now to the middle of a cycle period at least ``min_s`` ahead (at most a
    period more); ``min_s`` when no real-time loop cycles in this process at its full rate.

    For threads of the loop's process that wake by themselves to poll (a job waiting for
    its plan, the control socket's idle timeout, the recorder's helper): the loop steps at
    the start of each period and sleeps through most of it, so a poll there finds the GIL
    free; at any other phase a poll sometimes lands in the loop's compute, which then waits
    for it through at least one switch interval.  (Measured at 1 kHz by the threads' CPU
    clocks, a job's engine polling 200 times a second at any phase: of 289 steps with a
    compute above 100 us, 29 had another thread of the process run in them; the rest were
    the loop thread itself running slower.  With the polls aligned the compute p99 was 71-92
    us in seven 33-36 s runs, without 66-139 us in four: not distinguishable from the noise.)"""
    until, step = _QUIET_UNTIL_NS[0], _STEP_NS[0]
    if until is None or step <= 0:
        return min_s
    now = time.monotonic_ns()
    if until == 0:  # stepping now: the next step about a period after this one began
        until = now + step
    return mid_period_delay(now * 1e-9, until * 1e-9, step * 1e-9, min_s)


@dataclass
class RealtimeReport:
    sched_fifo: str = "not requested"
    mlockall: str = "not requested"
    cpu_dma_latency: str = "not requested"
    gc: str = "not requested"
    switch_interval: str = "not requested"

    def as_dict(self):
        return dict(self.__dict__)

    @property
    def fifo_on(self) -> bool:
        """The thread that opened the session got its SCHED_FIFO priority."""
        return self.sched_fifo.startswith("on")

    def summary(self) -> str:
        return ", ".join(f"{k}: {v}" for k, v in self.__dict__.items())


def _libc() -> ctypes.CDLL:
    """The C library's functions from the symbols the process already has (dlopen(NULL)):
    ``ctypes.util.find_library("c")`` runs ``/sbin/ldconfig -p`` in a subprocess (a fork of a
    large, memory-locked process; 4 ms in a small one) at every open and close of a session (an
    audit-hook trace of ``rpmctl serve`` showed both)."""
    return ctypes.CDLL(None, use_errno=True)


class RealtimeSession:
    """Apply what the system permits; undo on exit."""

    def __init__(self, priority: int = 80, enabled: bool = True):
        self.priority = priority
        self.enabled = enabled
        self.report = RealtimeReport()
        self._dma_fd: Optional[int] = None
        self._old_policy = None
        self._old_switch = sys.getswitchinterval()
        self._gc_was_enabled = gc.isenabled()
        self._open = False

    @property
    def is_open(self) -> bool:
        return self._open

    def open(self) -> "RealtimeSession":
        """Apply the set-up once (idempotent)."""
        if self._open:
            return self
        self._open = True
        if not self.enabled:
            return self
        self._gc_was_enabled = gc.isenabled()
        try:
            self._old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
            self._tid = threading.get_native_id()  # the thread whose policy this sets (the loop's)
        except (OSError, AttributeError):
            pass
        refused = set_sched_fifo(self.priority)
        if refused is None:
            self.report.sched_fifo = f"on, priority {self.priority}"
        else:
            self.report.sched_fifo = f"refused ({refused})"
            try:  # a policy inherited from the thread that started this one (the helpers' SCHED_FIFO)
                if os.sched_getscheduler(0) == os.SCHED_FIFO:
                    self.report.sched_fifo += f"; runs at the inherited SCHED_FIFO {os.sched_getparam(0).sched_priority}"
            except OSError:
                pass
        try:
            libc = _libc()
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
                self.report.mlockall = "on"
            else:
                self.report.mlockall = f"refused ({os.strerror(ctypes.get_errno())})"
        except OSError as err:
            self.report.mlockall = f"unavailable ({err})"
        try:
            fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(fd, struct.pack("i", 0))
            self._dma_fd = fd
            self.report.cpu_dma_latency = "held at 0"
        except OSError as err:
            self.report.cpu_dma_latency = f"unavailable ({err.strerror})"
        gc.collect()
        gc.freeze()
        gc.disable()
        self.report.gc = "frozen and disabled"
        sys.setswitchinterval(1e-4)
        self.report.switch_interval = "0.1 ms"
        return self

    def collect(self) -> None:
        """A garbage collection, then freeze again (call only with every drive disabled)."""
        if self._open and self.enabled:
            gc.unfreeze()
            gc.collect()
            gc.freeze()

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        """Undo the set-up (idempotent)."""
        if not self._open:
            return
        self._open = False
        if not self.enabled:
            return
        if self.report.mlockall == "on":
            try:
                _libc().munlockall()
            except OSError:
                pass
        if self._gc_was_enabled:
            gc.enable()
        gc.unfreeze()
        sys.setswitchinterval(self._old_switch)
        if self._dma_fd is not None:
            os.close(self._dma_fd)
            self._dma_fd = None
        if self._old_policy is not None and self.report.fifo_on:
            try:  # the thread it was set on (closed from another, when that one has ended: nothing to undo)
                if getattr(self, "_tid", None) == threading.get_native_id():
                    os.sched_setscheduler(0, self._old_policy[0], self._old_policy[1])
            except OSError:
                pass



HELPER_RT_PRIORITY = 10  # a standalone real-time run's other Python threads (rpmctl serve: helper_rt_priority)


def raise_python_threads(priority: int) -> tuple[list, list[str]]:
    """SCHED_FIFO ``priority`` for every other Python thread of this process at SCHED_OTHER:
    each takes the GIL, and one preempted by ordinary work while it holds it holds a real-time
    loop thread too (priority inversion).  Threads at any other policy (real time already,
    SCHED_BATCH or IDLE by choice) are left alone; call it before the loop thread starts.
    Returns ([(thread, (policy, param) before)], ["name: why" of those refused])."""
    raised, failed = [], []
    me = threading.get_native_id()
    for t in threading.enumerate():
        tid = t.native_id
        # (a _DummyThread, a foreign thread that once called into Python, is never removed: its id may be stale)
        if tid is None or tid == me or isinstance(t, threading._DummyThread):
            continue
        try:
            policy = os.sched_getscheduler(tid)
            if policy != os.SCHED_OTHER:
                continue
            before = (policy, os.sched_getparam(tid))
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            raised.append((t, before))
        except ProcessLookupError:  # it ended meanwhile
            continue
        except OSError as err:  # the system refused
            failed.append(f"{t.name}: {err.strerror or err}")
    return raised, failed


def inversion_possible(runner: "Runner", helpers_raised: bool) -> bool:
    """Whether a Python thread at normal priority could hold this runner's real-time loop up by
    holding the GIL: only when the loop thread is at SCHED_FIFO and the helpers were not raised."""
    return not runner.lockstep and not helpers_raised and runner.realtime.report.fifo_on


def set_sched_fifo(priority: int) -> Optional[str]:
    """SCHED_FIFO ``priority`` for the calling thread (threads it starts inherit it): None when
    set, else why it was refused (the reason as the OS words it)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError, AttributeError) as err:
        return str(getattr(err, "strerror", None) or err)
    return None


@dataclass
class RunStats:
    cycles: int = 0
    missed: int = 0
    wall_s: float = 0.0
    sim_s: float = 0.0
    idle_pause_s: float = 0.0  # pauses between runs with every drive disabled (not missed cycles)
    idle_cycles: int = 0  # cycles at the idle rate (not in the lateness figures, never missed)
    idle_s: float = 0.0  # loop time spent at the idle rate
    idle_entries: int = 0
    stalls_injected: int = 0
    lateness_us: np.ndarray = field(default_factory=lambda: np.zeros(0))
    compute_us: np.ndarray = field(default_factory=lambda: np.zeros(0))  # the loop's own work
    step_us: np.ndarray = field(default_factory=lambda: np.zeros(0))  # the whole step, HAL I/O included
    realtime: Optional[dict] = None

    def percentiles(self, arr, ps=(50, 99, 99.9)):
        if arr.size == 0:
            return {f"p{p:g}": None for p in ps} | {"max": None}
        q = np.percentile(arr, ps)
        return {f"p{p:g}": round(float(v), 1) for p, v in zip(ps, q)} | {"max": round(float(arr.max()), 1)}

    def as_dict(self):
        return {
            "cycles": self.cycles,
            "missed_cycles": self.missed,
            "missed_pct": round(100.0 * self.missed / max(self.cycles + self.missed, 1), 3),
            "idle_pause_s": round(self.idle_pause_s, 3),
            "idle_cycles": self.idle_cycles,
            "idle_s": round(self.idle_s, 3),
            "wall_s": round(self.wall_s, 3),
            "sim_s": round(self.sim_s, 3),
            "speed_x_realtime": round(self.sim_s / self.wall_s, 2) if self.wall_s > 0 else None,
            "lateness_us": self.percentiles(self.lateness_us),
            "compute_us": self.percentiles(self.compute_us, (50, 99)),
            "step_us": self.percentiles(self.step_us, (50, 99)),
            "realtime": self.realtime,
        }


class Runner:
    """Steps a loop on one of the two clocks.

    ``realtime``: a :class:`RealtimeSession` held by the caller across runs (opened here on
    the first run if it is not open yet, never closed here).  Without one, and with
    ``realtime_setup``, the runner makes its own, opened at the first run and closed by
    :meth:`close` (or :meth:`finish`).  ``faults``: fault events; the runner takes those of
    kind ``loop_stall`` (the others belong to the HAL and the simulator).
    """

    def __init__(self, loop, *, lockstep: bool, realtime_setup: bool = True, rt_priority: int = 80,
                 capacity: int = 2_000_000, clock_ns: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep, spin_us: float = 0.0,
                 realtime: Optional[RealtimeSession] = None, faults=(), gc_interval_s: float = 60.0,
                 idle_rate_hz: float = 0.0, idle_after_s: float = 1.0):
        self.loop = loop
        self.period = loop.period
        self.lockstep = lockstep
        self.realtime_setup = realtime_setup and not lockstep
        self.rt_priority = rt_priority
        self.now = 0.0  # the loop's clock at the last cycle (readable from any thread)
        self._k = 0  # lockstep cycle counter
        self._lat = np.zeros(capacity)
        self._cmp = np.zeros(capacity)
        self._stp = np.zeros(capacity)
        # per-cycle stores go through memoryviews of the same buffers (a float store without
        # numpy's scalar conversion: 20 against 50 ns)
        self._lat_mv, self._cmp_mv, self._stp_mv = memoryview(self._lat), memoryview(self._cmp), memoryview(self._stp)
        self._n = 0
        self._cap = capacity
        self.stats = RunStats()
        self._t0_ns: Optional[int] = None
        self._next_ns = 0
        self.on_fault_fired: Optional[Callable] = None  # (cycle, event) when an injected loop_stall blocks
        self._clock_ns = clock_ns
        self._sleep = sleep
        self.spin_us = spin_us
        if realtime is not None:
            self._rt, self._own_rt = realtime, False
        else:
            self._rt, self._own_rt = RealtimeSession(rt_priority, self.realtime_setup), True
        self._stalls = [e for e in faults if getattr(e, "kind", None) == "loop_stall"]
        self.gc_interval_s = gc_interval_s  # real time: collect this often while no drive can produce torque
        self._next_gc = gc_interval_s
        self.stats_gc = 0
        self.idle_rate_hz = self._validated_idle_rate(idle_rate_hz)
        if not (idle_after_s >= 0.0 and math.isfinite(idle_after_s)):
            raise ConfigError(f"idle_after_s = {idle_after_s!r}: allowed >= 0 s", field="idle_after_s")
        self.idle_after_s = float(idle_after_s)
        self.idle = False  # cycling at the idle rate now
        self._quiet_since: Optional[float] = None  # loop time since which the loop has been quiescent
        self._idle_t0 = 0.0
        self._idle_retry_s = 10.0  # after a failed enter_idle_rate(): quiet this much longer before the next try
        self._wake = threading.Event()  # set by the loop's request_*() and submit(): ends an idle-rate sleep
        if hasattr(loop, "_driver"):
            loop._driver = self  # the loop's blocking wrappers (enable(), disable()) cycle through here
            loop._waker = self._wake.set

    def _validated_idle_rate(self, rate_hz) -> float:
        """0 (off), or a rate below the loop's whose period the drives tolerate while disabled:
        at most the hardware's ``max_idle_period_s()`` (the heartbeat goes out from the cycle)
        and under half of the loop's stall limit (an enable request from idle must not look
        like a stalled loop)."""
        if rate_hz is None or rate_hz == 0:
            return 0.0
        r = float(rate_hz)
        full = 1.0 / self.period
        if not (math.isfinite(r) and 0.0 < r < full):
            raise ConfigError(f"control.idle_rate_hz = {rate_hz!r}: allowed 0 (off) or > 0 and below the loop's "
                              f"rate ({full:g} Hz)", field="control.idle_rate_hz")
        hw = getattr(self.loop, "hw", None)
        limits = [("what the drives' heartbeat consumer time leaves (the heartbeat goes out from the cycle)",
                   hw.max_idle_period_s() if hw is not None and hasattr(hw, "max_idle_period_s") else None)]
        stall = getattr(getattr(self.loop, "limits", None), "max_stall_s", None)
        if stall is not None:
            limits.append(("half of limits.max_stall_s", 0.5 * stall))
        for why, limit in limits:
            if limit is not None and 1.0 / r > limit + 1e-12:
                raise ConfigError(f"control.idle_rate_hz = {r:g}: the idle period {1e3 / r:g} ms exceeds {why} "
                                  f"({limit * 1e3:g} ms): allowed >= {1.0 / limit:g} Hz", field="control.idle_rate_hz")
        return r

    @property
    def realtime(self) -> RealtimeSession:
        return self._rt

    def _clock_start(self) -> None:
        if self._t0_ns is None:
            self._t0_ns = self._clock_ns()
            self._next_ns = self._t0_ns

    def epoch_wall_ns(self) -> int:
        """The wall time (``time.time_ns()``) at which the loop's clock reads 0: what a log
        adds the loop's times to.  In real time the clock starts here if no run has started it
        (a log opened before the first cycle: the pause until then is loop time, the cycles
        after it are stamped when they happened); in lockstep the simulated clock is put at
        the present."""
        if self.lockstep:
            return time.time_ns() - int(self.now * 1e9)
        self._clock_start()
        return time.time_ns() - (self._clock_ns() - self._t0_ns)

    def clock_s(self) -> float:
        """The loop's clock now (s): in real time read off the clock between cycles too (an
        event of the start-up, stamped when it happened), in lockstep the simulated time."""
        if self.lockstep or self._t0_ns is None:
            return self.now
        return (self._clock_ns() - self._t0_ns) * 1e-9

    def run(self, until: Callable[[], bool], *, max_s: float = 3600.0, progress: Optional[Callable[[float], None]] = None,
            stop: Optional[threading.Event] = None, on_stop: Optional[Callable[[float], None]] = None) -> RunStats:
        """Step until ``until()`` is true (checked after each cycle) or ``max_s`` of loop time.

        ``stop`` set from elsewhere (a signal) calls ``on_stop(now)`` once and carries on
        (so the loop can ramp down), then ``until`` decides.
        """
        period = self.period
        period_ns = int(round(period * 1e9))
        loop = self.loop
        end = self.now + max_s
        sim0 = self.now
        self._rt.open()  # (mlockall and the rest, the first time: not loop time, nor wall time of the run)
        wall0 = time.perf_counter()
        if not self.lockstep and self._t0_ns is not None:
            now_ns = self._clock_ns()
            if now_ns - self._next_ns > period_ns and not self._torque_possible():
                # every drive disabled: a pause between runs is harmless; start again on the
                # grid at the present.  With torque possible the pause is not left out: it
                # comes to the loop as missed cycles and one long gap (the stall check).
                skipped = (now_ns - self._next_ns) // period_ns
                self.stats.idle_pause_s += skipped * period
                self._next_ns += skipped * period_ns
                sim0 += skipped * period  # no cycle ran in it: not loop time of this run (speed_x_realtime)
                end += skipped * period  # nor of its max_s
        publish = not self.lockstep and self._clock_ns is time.monotonic_ns
        if publish:
            _QUIET_UNTIL_NS[0] = 0
        try:
            self._run(until, end, period, period_ns, loop, stop, on_stop, progress, publish)
        finally:
            if publish:
                _QUIET_UNTIL_NS[0] = None
            if self.idle:  # whoever cycles next (or enables by hand) finds the drives as at the full rate
                self._leave_idle("the run ended")
        self.stats.wall_s += time.perf_counter() - wall0
        self.stats.sim_s += self.now - sim0
        return self.stats

    def _torque_possible(self) -> bool:
        fn = getattr(self.loop, "torque_possible", None)
        return True if fn is None else bool(fn())

    def collect_garbage(self) -> bool:
        """A garbage collection now if no drive can produce torque (else nothing); True if done."""
        if self._torque_possible():
            return False
        self._rt.collect()
        return True

    def _after_step(self, st: dict, stop, on_stop, until, progress) -> bool:
        """After each cycle: a stop request (once), the end condition, progress every 0.25 s."""
        if stop is not None and stop.is_set() and not st["stopped"]:
            st["stopped"] = True
            if on_stop:
                on_stop(self.now)
        if until():
            return True
        if progress is not None and self.now - st["progress"] >= 0.25:
            st["progress"] = self.now
            progress(self.now)
        return False

    def _stall_due(self) -> Optional[float]:
        """The length of an injected loop_stall due before the next cycle, else None."""
        if not self._stalls:
            return None
        cycle = getattr(self.loop, "cycle", self.stats.cycles)
        for k, e in enumerate(self._stalls):
            if (e.at_cycle is not None and cycle >= e.at_cycle) or (e.at_time_s is not None and self.now >= e.at_time_s):
                del self._stalls[k]
                self.stats.stalls_injected += 1
                if self.on_fault_fired is not None:
                    self.on_fault_fired(cycle + 1, e)  # it delays the next cycle
                ev = getattr(self.loop, "event", None)
                if ev is not None:
                    ev(self.now, "warning", f"injected loop_stall: the loop thread blocks for {e.value:.3f} s")
                return max(float(e.value), 0.0)
        return None

    def _run(self, until, end, period, period_ns, loop, stop, on_stop, progress, publish=False) -> None:
        st = {"stopped": False, "progress": 0.0}
        self.stats.realtime = self._rt.report.as_dict() if self.realtime_setup else {"mode": "lockstep" if self.lockstep else "not requested"}
        if self.lockstep:
            perf = time.perf_counter
            plain = stop is None and progress is None  # then _after_step is until()
            while self.now < end:
                missed = 0
                stall = self._stall_due() if self._stalls else None
                if stall:  # the loop's clock jumps: the cycles that did not run are missed
                    missed = int(round(stall / period))
                    self._k += missed
                    self.stats.missed += missed
                self._k += 1
                self.now = self._k * period
                c0 = perf()
                loop.step(self.now, 0.0, missed)
                self._push(0.0, perf() - c0)
                if until() if plain else self._after_step(st, stop, on_stop, until, progress):
                    break
        else:
            self._clock_start()
            sleep = self._sleep
            mono = self._clock_ns
            spin_ns = int(self.spin_us * 1000)
            idle_ns = int(round(1e9 / self.idle_rate_hz)) if self.idle_rate_hz else 0
            watch_enable = hasattr(loop, "_req_enable")
            wakeable = sleep is time.sleep  # an idle-rate sleep ends at a request (not with an injected sleep)
            while self.now < end:
                stall = self._stall_due()
                if stall:
                    if publish:
                        _QUIET_UNTIL_NS[0] = mono() + int(stall * 1e9)
                    sleep(stall)  # the loop thread blocks; the heartbeat it sends stops with it
                idle = self.idle
                step_ns = idle_ns if idle else period_ns
                self._next_ns += step_ns
                if publish:
                    _STEP_NS[0] = 0 if idle else step_ns  # (at the idle rate a poll would wait up to its long period)
                    _QUIET_UNTIL_NS[0] = self._next_ns  # helpers may take the GIL until shortly before
                delay = self._next_ns - mono() - spin_ns
                if idle:
                    # the idle period ends early at a request from another thread (the daemon's
                    # socket, a job): cleared before the check, so a request made after the check
                    # sets it and one made before fails the check
                    if delay > 0:
                        if wakeable:
                            self._wake.clear()
                            if loop.quiescent() and self._wake.wait(delay * 1e-9):
                                # woken early (a request, or loop.wake(): a call posted for a
                                # listener): this idle cycle goes now, the idle grid from here
                                self._next_ns = min(self._next_ns, mono())
                        else:
                            sleep(delay * 1e-9)
                    if not loop.quiescent():
                        # asked for something (or a drive not seen disabled): the full rate and
                        # 0x1006 back now, before a cycle takes the request (then at once, on the grid)
                        self._leave_idle("a request or a drive not disabled")
                        continue
                elif delay > 0:
                    sleep(delay * 1e-9)
                if spin_ns:
                    while mono() < self._next_ns:  # the last stretch: spin (FACTS.md: p99 70-110 us)
                        pass
                wake = mono()
                late = wake - self._next_ns
                missed = 0
                if late >= step_ns:
                    skipped = late // step_ns
                    self._next_ns += skipped * step_ns
                    late -= skipped * step_ns
                    if not idle:  # at the idle rate no drive can move: a late wake is no missed cycle
                        missed = skipped
                        self.stats.missed += missed
                if publish:
                    _QUIET_UNTIL_NS[0] = 0  # stepping: helpers keep off the GIL
                self.now = (self._next_ns - self._t0_ns) * 1e-9
                c0 = time.perf_counter()
                loop.step(self.now, late * 1e-9, missed)
                if idle:
                    self.stats.idle_cycles += 1
                else:
                    self._push(late * 1e-3, time.perf_counter() - c0)
                if self.now >= self._next_gc:
                    self._next_gc = self.now + self.gc_interval_s
                    if self._rt.is_open and self.collect_garbage():  # only with every drive disabled
                        self.stats_gc += 1
                if self._after_step(st, stop, on_stop, until, progress):
                    break
                if idle_ns or (watch_enable and loop._req_enable):  # (the second: see _idle_rate_step)
                    self._idle_rate_step()

    # ------------------------------------------------------------ the idle rate (real time)
    def _idle_rate_step(self) -> None:
        """After a cycle: go to the idle rate after ``idle_after_s`` of quiescence, back to the
        full rate as soon as the loop is not quiescent (a request, a drive seen enabled)."""
        loop = self.loop
        quiet = loop.quiescent()
        if self.idle:
            if not quiet:
                self._leave_idle("a request or a drive not disabled")
            return
        if not quiet:
            self._quiet_since = None
            if loop.enable_pending and getattr(loop.hw, "at_idle_rate", False):
                # at the full rate, but a drive still has 0x1006 = 0 (a restore that failed before,
                # or an enter whose undo failed): the loop keeps the enable pending; try again now
                self._leave_idle("an enable: SYNC supervision not restored yet")
            return
        if not self.idle_rate_hz:
            return
        if self._quiet_since is None:
            self._quiet_since = self.now
        if self.now - self._quiet_since < self.idle_after_s:
            return
        hw = self.loop.hw
        try:
            ok = hw.enter_idle_rate()
        except Exception as err:  # the SDO path failed in a way the HAL did not catch: stay at full rate
            log.warning("idle rate: %s", err)
            ok = False
        self._reanchor()
        if not ok:
            # try again later (or at the next quiet stretch): 10 s, then twice as long each time
            # up to 10 min (a drive that refuses 0x1006 in OPERATIONAL refuses it every time)
            self._quiet_since = self.now + self._idle_retry_s
            self._idle_retry_s = min(2.0 * self._idle_retry_s, 600.0)
            return
        self._idle_retry_s = 10.0
        self.idle = True
        self._idle_t0 = self.now
        self.stats.idle_entries += 1
        self.loop.event(self.now, "info", f"idle rate {self.idle_rate_hz:g} Hz: every drive disabled, nothing asked "
                                          "(SYNC supervision off, heartbeat on)")

    def idle_seconds(self) -> float:
        """Loop time at the idle rate so far, the stretch going on now included (any thread)."""
        t0 = self._idle_t0 if self.idle else None
        return self.stats.idle_s + (max(0.0, self.now - t0) if t0 is not None else 0.0)

    def _leave_idle(self, why: str) -> None:
        """Back to the full rate; the hardware restores the drives' SYNC supervision first (each
        time it is called while the hardware is at the idle rate, whatever ``self.idle`` says).
        If it cannot, the loop faults (no enable of a drive that does not watch SYNC); the
        pending enable goes with the fault, and the next enable after a reset tries again."""
        if self.idle:
            self.idle = False
            self.stats.idle_s += max(0.0, self.now - self._idle_t0)
        self._quiet_since = None
        try:
            self.loop.hw.leave_idle_rate()
        except Exception as err:
            log.error("leaving the idle rate: %s", err)
            fault = getattr(self.loop, "external_fault", None)
            if fault is not None:
                fault(self.now, "idle_rate", str(err))
        self._reanchor()
        ended = getattr(self.loop, "pause_ended", None)
        if ended is not None:
            ended()
        self.loop.event(self.now, "info", f"full rate again ({why})")

    def _reanchor(self) -> None:
        """After blocking work between cycles (the hardware cycled by itself at the full rate
        meanwhile, its last cycle one period ago): the next cycle goes at once (a drive that
        watches SYNC again sees no gap), then on the grid from there; nothing counted as missed."""
        if self._t0_ns is not None and not self.lockstep:
            self._next_ns = self._clock_ns() - int(round(self.period * 1e9))

    def _push(self, lateness_us: float, step_s: float) -> None:
        i = self._n % self._cap
        self._lat_mv[i] = lateness_us
        self._stp_mv[i] = step_s * 1e6
        self._cmp_mv[i] = getattr(self.loop, "last_compute_s", step_s) * 1e6
        self._n += 1
        self.stats.cycles += 1

    def close(self) -> None:
        """Undo the real-time set-up if this runner made it (idempotent)."""
        if self._own_rt:
            self._rt.close()

    def recent_lateness_us(self, n: int = 1000) -> Optional[float]:
        """p99 lateness over the last ``n`` cycles (real time; None in lockstep or before a run),
        for status displays from other threads (a copy of a ring slice; no lock needed)."""
        if self.lockstep or self._n == 0:
            return None
        return float(np.percentile(self._lat[self._ring(self._n, n)], 99))

    def _ring(self, end: int, n: int) -> np.ndarray:
        """Indices into the per-cycle buffers of the last ``n`` cycles pushed before count ``end``
        (as many as the ring still holds)."""
        k = min(n, end, self._cap)
        return np.arange(end - k, end) % self._cap

    def mark(self) -> tuple[int, int]:
        """Where the full-rate cycles' figures stand now: for :meth:`stats_since` (any thread)."""
        return self._n, self.stats.missed

    def stats_since(self, mark: tuple[int, int]) -> dict:
        """The loop's figures over the full-rate cycles since ``mark`` (a daemon's job: the
        runner cycles on across jobs), in the shape of ``RunStats.as_dict``'s; the ring holds
        the last ``capacity`` cycles."""
        n0, missed0 = mark
        n1, missed = self._n, self.stats.missed - missed0
        cycles = n1 - n0
        idx = self._ring(n1, cycles)
        st = RunStats()
        out = {"cycles": cycles, "missed_cycles": missed,
               "missed_pct": round(100.0 * missed / max(cycles + missed, 1), 3),
               "lateness_us": st.percentiles(self._lat[idx] if not self.lockstep else np.zeros(0)),
               "compute_us": st.percentiles(self._cmp[idx], (50, 99)),
               "step_us": st.percentiles(self._stp[idx], (50, 99))}
        return out

    def finish(self) -> RunStats:
        self.close()
        n = min(self._n, self._cap)
        self.stats.lateness_us = self._lat[:n].copy() if not self.lockstep else np.zeros(0)
        self.stats.compute_us = self._cmp[:n].copy()
        self.stats.step_us = self._stp[:n].copy()
        return self.stats
