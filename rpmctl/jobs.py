"""Jobs: the one job runner for ``track``, ``calibrate``, ``enable-test`` and ``replay``,
used by the standalone commands and by the daemon.

A job never cycles the loop itself and never runs on the loop thread: it plans and checks
the motion, opens and closes its log, hands the loop a ready plan (``loop.submit``) and
waits for its outcome through an :class:`Engine`:

* :class:`InlineEngine` (standalone): the job's thread steps the runner while it waits
  (lockstep: deterministic; real time: planning happens before the drives are enabled, so
  nothing pauses with torque on);
* :class:`ThreadedEngine` (the daemon): the loop thread cycles from start-up to shutdown;
  commands for the loop (enable, disable, reset, a recorder to attach) are queued and taken
  by a loop listener at the next cycle; the job thread only waits.

Every job ends with an ``outcome`` (``completed`` / ``faulted (reason)`` / ``stopped
(signal|client|estop)``), ``drives_after`` (the HAL's ``drives_report()``) and ``null``
for figures without data; the exit code follows the outcome (:func:`exit_code`).
Identification runs in a worker process (:func:`identify_in_worker`).
"""

from __future__ import annotations

import concurrent.futures as cf
import datetime as _dt
import logging
import math
import multiprocessing
import os
import platform
import queue
import signal
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import yaml

from rpmctl_hal.sim.faults import FaultEvent, FaultScript
from rpmctl_hal.types import Lifecycle

from . import __version__
from .config import RobotProfile, SimBuildModel, Trajectory
from .errors import ConfigError, PlanningError, RpmctlError, SafetyFault
from .loop import ControlLoop, Mode, TrackingStats
from .recorder import Recorder
from .rig import Rig, build_rig, configure
from .runner import Runner, off_cycle_delay
from .trajectory import Plan, check_plan, plan_trajectory

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAULT, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
ENABLE_TIMEOUT_S = 10.0
MISSED_TARGET_PCT = 0.5  # the loop's missed-cycle target (README, benchmarks)
STALE_TARGET_PCT = 1.0  # stale TPDOs the enable test accepts


def default_log_path(kind: str, folder: str | Path = "runs", suffix: str = "") -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path(folder) / f"{kind}-{stamp}{suffix}.mcap"


def _file_bytes(path) -> bytes:
    try:
        return Path(path).read_bytes()
    except (OSError, TypeError):
        return b""


# ------------------------------------------------------------------ log metadata
def run_metadata(kind: str, profile: RobotProfile, build: Optional[SimBuildModel], extra: dict | None = None):
    md = {
        "rpmctl": {"job": kind, "python": platform.python_version(), "host": platform.node()},
        "profile": {"name": profile.name, "source": str(profile.source), "sha256": str(profile.sha256),
                    "rate_hz": str(profile.control.rate_hz), "kp_n_per_m": str(list(profile.control.kp_n_per_m)),
                    "kv_n_s_per_m": str(list(profile.control.kv_n_s_per_m)),
                    "geometry": yaml.safe_dump(profile.geometry.model_dump(mode="json"), default_flow_style=True).strip()},
    }
    try:
        import can
        import canopen
        import mcap
        import numpy
        import ruckig
        import scipy

        md["versions"] = {"rpmctl": __version__, "python-can": can.__version__, "canopen": canopen.__version__,
                          "numpy": numpy.__version__, "scipy": scipy.__version__,
                          "mcap": getattr(mcap, "__version__", "?"), "ruckig": getattr(ruckig, "__version__", "?")}
    except ImportError:
        pass
    if build is not None:
        md["sim_build"] = {"name": build.name, "source": str(build.source), "sha256": str(build.sha256),
                           "encoder_noise_rad": str(build.encoder.noise_rad), "seed": str(build.encoder.seed),
                           "geometry": yaml.safe_dump(build.geometry.model_dump(mode="json"), default_flow_style=True).strip()}
    for k, v in (extra or {}).items():
        md[k] = {kk: str(vv) for kk, vv in v.items()}
    return md


def attachments_for(profile: RobotProfile, build: Optional[SimBuildModel], *others) -> list:
    """The profiles used, attached to the log as they were read; ``others``: (name, path or bytes)."""
    out = [("profile.yaml", yaml.safe_dump(profile.model_dump(mode="json", exclude_none=True), sort_keys=False).encode(),
            "application/yaml")]
    if build is not None:
        out.append(("sim_build.yaml", yaml.safe_dump(build.model_dump(mode="json"), sort_keys=False).encode(),
                    "application/yaml"))
    for name, src in others:
        data = src if isinstance(src, bytes) else _file_bytes(src)
        if data:
            out.append((name, data, "application/yaml"))
    return out


# ------------------------------------------------------------------ the loop's requests
def _enable(loop: ControlLoop, now: float) -> None:
    """Refused (SafetyFault not_ready) unless a fresh estimate exists; holds the measured pose."""
    loop.request_enable(now)


def _stop(loop: ControlLoop, now: float, why: str) -> None:
    loop.request_stop(why)


MOTION_MODES = ("ENABLING", "HOLD", "TRACK", "STOPPING")


def readiness(loop: Optional[ControlLoop]) -> tuple[bool, Optional[str]]:
    """(ready, why not): whether the loop can serve motion now (enabled already, or an
    enable would be accepted: a recent estimate from fresh readings of all three drives)."""
    if loop is None:
        return False, "starting: the bus is not up yet"
    snap = loop.snapshot()
    mode = snap.get("mode")
    if mode in MOTION_MODES:
        return True, None
    if mode == "FAULT":
        f = snap.get("fault") or {}
        return False, f"fault: {f.get('reason')}: {f.get('detail')}; reset it first (rpmctl reset)"
    if mode != "IDLE":
        return False, f"the loop is in {mode}"
    return bool(snap.get("ready")), snap.get("not_ready")


def drives_report(hw) -> list[dict]:
    """Per drive: node, name, CiA 402 state read back and every EMCY code received (hex)."""
    try:
        if hasattr(hw, "drives_report"):
            return hw.drives_report()
        return [{"node_id": d["node_id"], "name": d["name"], "state": d["state"], "emcy": None}
                for d in hw.describe()]
    except Exception as err:  # a report, never a reason to lose the job's result
        return [{"error": f"drives report failed: {err}"}]


# ------------------------------------------------------------------ engines
class Engine:
    """How a job talks to the loop; the job logic is written once against this."""

    rig: Rig
    loop: ControlLoop
    runner: Runner
    profile: RobotProfile
    build: Optional[SimBuildModel]

    @property
    def now(self) -> float:
        return self.runner.now

    def call(self, fn: Callable[[ControlLoop, float], Any]) -> Any:
        raise NotImplementedError

    def wait(self, done: Callable[[], bool], max_s: float, *, progress=None, stop=None, on_stop=None) -> bool:
        raise NotImplementedError

    # built on the two above
    def attach(self, recorder: Optional[Recorder]) -> None:
        def swap(loop, now):
            loop.recorder = recorder
        self.call(swap)

    ready_wait_s = 1.0  # how long enable() waits for a moment of readiness (fresh TPDOs may miss a cycle)

    def enable(self) -> None:
        """Enable through the loop and wait until it holds the measured pose.  A refusal
        because a reading was not fresh is retried for ``ready_wait_s``; the loop decides."""
        loop = self.loop
        t_end = time.monotonic() + self.ready_wait_s
        while True:
            try:
                self._enable_once()
                return
            except SafetyFault as err:
                if err.reason != "not_ready" or time.monotonic() >= t_end or loop.mode is not Mode.IDLE:
                    raise
            self.wait(lambda: False, 2 * self.profile.period_s)

    def _enable_once(self) -> None:
        loop = self.loop
        if loop.mode is Mode.FAULT:
            raise SafetyFault("fault_active", f"{loop.fault.reason if loop.fault else 'fault'}: reset the fault first")
        if loop.mode.name in MOTION_MODES[1:]:
            return
        loop.request_result = None
        self.call(_enable)
        refused = []

        def done():
            if loop.mode in (Mode.HOLD, Mode.FAULT):
                return True
            if loop.mode is Mode.IDLE and loop.request_result and not loop._req_enable:
                refused.append(loop.request_result)
                return True
            return False

        self.wait(done, ENABLE_TIMEOUT_S)
        if refused:
            raise SafetyFault("not_ready", refused[0])
        if loop.mode is not Mode.HOLD:
            raise loop.fault or SafetyFault("enable_timeout", f"not holding after {ENABLE_TIMEOUT_S} s ({loop.mode.name})")

    def disable(self, max_s: float = 15.0) -> None:
        loop = self.loop
        if loop.mode is Mode.IDLE and self.rig.hardware.state is Lifecycle.INACTIVE:
            return
        if loop.mode is Mode.FAULT:
            return  # the quick stop holds; a reset ends it
        self.call(lambda lp, now: lp.request_disable(now))
        self.wait(lambda: loop.mode in (Mode.IDLE, Mode.FAULT), max_s)

    def reset(self) -> None:
        loop = self.loop
        if loop.mode is not Mode.FAULT:
            return
        loop.request_result = None
        self.call(lambda lp, now: lp.request_reset(now))
        self.wait(lambda: loop.mode is Mode.IDLE or (loop.mode is Mode.FAULT and bool(loop.request_result)),
                  ENABLE_TIMEOUT_S)
        if loop.mode is not Mode.IDLE:
            raise loop.fault or SafetyFault("reset_failed", loop.request_result or "the fault reset did not complete")


class InlineEngine(Engine):
    """The caller's thread steps the loop while it waits (standalone commands)."""

    def __init__(self, rig: Rig, loop: ControlLoop, runner: Runner, profile: RobotProfile, build=None):
        self.rig, self.loop, self.runner, self.profile, self.build = rig, loop, runner, profile, build

    def call(self, fn):
        return fn(self.loop, self.runner.now)

    def cycles(self, n: int) -> None:
        k = [0]

        def until():
            k[0] += 1
            return k[0] >= n

        self.runner.run(until)

    def wait(self, done, max_s, *, progress=None, stop=None, on_stop=None) -> bool:
        if done():
            return True
        self.runner.run(done, max_s=max_s, progress=progress, stop=stop, on_stop=on_stop)
        return done()


class ThreadedEngine(Engine):
    """The loop thread cycles for the engine's life; calls are taken by a listener."""

    progress_interval_s = 0.25

    def __init__(self, rig: Rig, loop: ControlLoop, runner: Runner, profile: RobotProfile, build=None):
        self.rig, self.loop, self.runner, self.profile, self.build = rig, loop, runner, profile, build
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self.shutdown = threading.Event()
        self.thread: Optional[threading.Thread] = None
        self.error: Optional[BaseException] = None
        loop.listeners.append(self._take)

    def _take(self, loop, now, js, est) -> None:
        """Loop thread, every cycle: at most one queued call (each is non-blocking)."""
        try:
            fn, fut = self._calls.get_nowait()
        except queue.Empty:
            return
        try:
            fut.set_result(fn(loop, now))
        except BaseException as err:  # handed to the caller
            fut.set_exception(err)

    def start(self) -> None:
        def run():
            try:
                self.runner.run(self.shutdown.is_set, max_s=10 * 365 * 86400.0)
            except BaseException as err:
                self.error = err
                log.exception("the loop thread ended")

        self.thread = threading.Thread(target=run, name="control-loop", daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.shutdown.set()
        if self.thread is not None:
            self.thread.join(10)

    def post(self, fn, fut: Optional[cf.Future] = None) -> cf.Future:
        """Queue ``fn(loop, now)`` for the next cycle without waiting."""
        fut = fut or cf.Future()
        self._calls.put((fn, fut))
        wake = getattr(self.loop, "wake", None)
        if wake is not None:  # at the idle rate: the next cycle now, not up to an idle period later
            wake()
        return fut

    def call(self, fn, timeout_s: float = 5.0):
        if self.thread is None or not self.thread.is_alive():
            raise RpmctlError("the control loop is not running")
        return self.post(fn).result(timeout_s)

    def wait(self, done, max_s, *, progress=None, stop=None, on_stop=None) -> bool:
        t_end = time.monotonic() + max_s
        last = 0.0
        stopped = False
        while not done():
            if self.shutdown.is_set() or time.monotonic() > t_end:
                return False
            if stop is not None and stop.is_set() and not stopped:
                stopped = True
                if on_stop:
                    on_stop(self.now)
            if progress is not None and time.monotonic() - last >= self.progress_interval_s:
                last = time.monotonic()
                progress(self.now)
            time.sleep(off_cycle_delay(0.005))  # between the loop's steps: its compute keeps the GIL
        return True


# ------------------------------------------------------------------ building the pieces
def heartbeat_rates(profile: RobotProfile) -> dict:
    """The heartbeats' frame rates a bus load counts (``pdo.bus_load_from_report``'s keywords)."""
    b = profile.bus
    return {"heartbeat_hz": 1000.0 / b.drive_heartbeat_ms, "master_heartbeat_hz": 1000.0 / b.master_heartbeat_ms}


def check_bus_budget(profile: RobotProfile) -> float:
    """The planned CAN load at the loop's rate (worst-case stuffing, heartbeats included); a
    cycle whose frames do not fit on the bus is a configuration error, before any drive is
    touched (it ran, the drives' TPDOs late by design)."""
    from rpmctl_hal.canopen import pdo

    b = profile.bus
    report = pdo.planned_report([d.node_id for d in profile.drives], tuple(b.tpdo_fields))
    kw = heartbeat_rates(profile)
    load = pdo.bus_load_from_report(report, profile.control.rate_hz, b.bitrate, **kw)
    if load > 1.0:
        bits = pdo.cycle_bits_from_report(report)
        top = b.bitrate * (1.0 - pdo.bus_load_from_report(report, 0.0, b.bitrate, **kw)) / bits
        raise ConfigError(f"{profile.source}: bus.bitrate = {b.bitrate} bit/s with control.rate_hz = "
                          f"{profile.control.rate_hz:g}: the cycle's {bits} bits (worst-case stuffing) take "
                          f"{load * 100:.0f} % of the bus; allowed: control.rate_hz <= {top:.0f} Hz at this bitrate, "
                          f"or a bitrate of at least {int(b.bitrate * load) + 1} bit/s, or fewer bus.tpdo_fields",
                          field="bus.bitrate")
    return load


def build_machine(profile: RobotProfile, build: Optional[SimBuildModel], *, lockstep: Optional[bool] = None,
                  faults: tuple[str, ...] = (), trace_capacity: int = 0):
    """Rig, loop and runner from profiles (the hardware configured)."""
    check_bus_budget(profile)
    try:
        events = [FaultEvent.parse(s, nodes=tuple(d.node_id for d in profile.drives)) for s in faults]
    except ValueError as err:
        raise ConfigError(f"--fault: {err}", field="--fault") from None
    script = FaultScript(events)
    if events and not profile.bus.simulate and not all(e.kind in ("loop_stall", "send_error") for e in events):
        raise ConfigError("--fault: drive-side fault injection needs the simulator (bus.simulate: true)", field="--fault")
    rig = build_rig(profile, build, lockstep=lockstep, faults=script)
    rig.fault_script = script  # what was injected and when it fired (the summary reports it)
    try:
        loop = ControlLoop(rig.hardware, profile, truth=(lambda: rig.sim.truth) if rig.sim else None,
                           trace_capacity=trace_capacity)
        runner = Runner(loop, lockstep=rig.lockstep, realtime_setup=profile.control.realtime,
                        rt_priority=profile.control.rt_priority, spin_us=profile.control.spin_us, faults=events,
                        idle_rate_hz=profile.control.idle_rate_hz, idle_after_s=profile.control.idle_after_s)
    except BaseException:
        rig.close()
        raise
    runner.on_fault_fired = script.mark_fired  # an injected loop_stall reports its cycle as the simulator's do
    if rig.sim is not None and not rig.lockstep:
        # "@1.5s" on the log's clock for the simulated drives' faults too: in real time the loop's
        # clock starts when the log opens, the simulated time at the first SYNC (0.2-0.6 s later)
        rig.sim.fault_clock = runner.clock_s
    return rig, loop, runner


def open_recorder(kind: str, engine: Engine, path: Path, *, attach=(), extra_metadata=None, live=None) -> Recorder:
    """The job's MCAP log, with the 3D scene (the profile's linkage, and on the simulator the
    build's true one) and, with ``live``, the Foxglove WebSocket view fed from its writer."""
    from .scene import SceneTap

    build = engine.build if engine.rig.sim is not None else None
    start_ns = engine.runner.epoch_wall_ns()  # loop time 0 on the wall clock: the records' stamps are when they happened
    scene = SceneTap(engine.profile.geometry.to_geometry(),
                     true_geometry=build.geometry.to_geometry() if build is not None else None, start_ns=start_ns)
    return Recorder(path, metadata=run_metadata(kind, engine.profile, build, extra_metadata),
                    attachments=attachments_for(engine.profile, build, *attach), start_ns=start_ns,
                    # records: lockstep waits when the writer lags; real time keeps the recorder's
                    # default backlog (5 s of records at 1 kHz), then counts drops
                    **({"queue_size": 50_000} if engine.rig.lockstep else {}), backpressure=engine.rig.lockstep,
                    scene=scene, live=live)


@dataclass
class Standalone:
    """A standalone job's machine: configured hardware, an inline engine, the job's log
    recording from the first cycle.  ``close()`` disables, releases the bus, finishes the log."""

    engine: Engine
    recorder: Recorder
    drives_after: Optional[list] = None
    commissioning_warnings: list = field(default_factory=list)  # what commissioning found (a cleared offset...)
    helpers_policy: Optional[tuple] = None  # the calling thread's scheduling before helper_priority()
    helpers_raised: list = field(default_factory=list)  # (thread, its scheduling before) of the others raised

    def release(self) -> None:
        """Disable the drives, read their report, release the bus (the log stays open).  Idempotent."""
        eng = self.engine
        if eng.rig.hardware.state is Lifecycle.FINALIZED:
            return
        try:
            if eng.loop.mode is not Mode.IDLE or eng.rig.hardware.state is not Lifecycle.INACTIVE:
                eng.disable()
        except Exception as err:  # still release the bus and finish the log
            log.error("disabling the drives failed: %s", err)
        finally:
            # the report while the loop still cycles (drives with SYNC supervision watch every gap),
            # then the loop thread stops and the rig's orderly shutdown follows at once
            try:
                self.drives_after = drives_report(eng.rig.hardware)
            finally:
                if isinstance(eng, ThreadedEngine):
                    eng.stop()
                eng.rig.close()

    def helper_priority(self, loop_priority: int) -> None:
        """A real-time run, before the loop thread starts: this thread and every other Python
        thread of the process at SCHED_FIFO min(HELPER_RT_PRIORITY, loop_priority - 1), below
        the loop's, as rpmctl serve runs its helpers: the CAN receive threads, the recorder's,
        the identification pool's; threads started later inherit it (the loop thread raises
        itself).  At normal priority, one preempted by ordinary work while it holds the GIL
        holds the loop thread too.  Undone by close()."""
        from .runner import HELPER_RT_PRIORITY, raise_python_threads, set_sched_fifo

        prio = min(HELPER_RT_PRIORITY, loop_priority - 1)
        if prio < 1:
            log.info("helper threads at normal priority (control.rt_priority %d leaves no priority below it)",
                     loop_priority)
            return
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0))
        except OSError:
            return
        refused = set_sched_fifo(prio)
        if refused is not None:
            log.info("helper threads at normal priority (SCHED_FIFO refused: %s)", refused)
            return
        self.helpers_policy = old
        raised, failed = raise_python_threads(prio)
        self.helpers_raised = raised
        log.info("helper threads at SCHED_FIFO %d: this one and %s", prio,
                 ", ".join(t.name for t, _ in raised) or "no other")
        if failed:
            log.warning("threads left at their priority: %s", "; ".join(failed))

    def _restore_helpers(self) -> None:
        """The scheduling helper_priority() changed, back (the rest of the command, and a caller
        using this as a library, run as before)."""
        for t, (policy, param) in self.helpers_raised:
            if t.is_alive() and t.native_id is not None:
                try:
                    os.sched_setscheduler(t.native_id, policy, param)
                except OSError:
                    pass
        self.helpers_raised = []
        if self.helpers_policy is not None:
            policy, param = self.helpers_policy
            self.helpers_policy = None
            try:
                os.sched_setscheduler(0, policy, param)
            except OSError as err:
                log.warning("could not restore this thread's scheduling: %s", err)

    @property
    def no_priority_inversion(self) -> bool:
        """No thread here can hold a real-time loop up by holding the GIL at normal priority."""
        from .runner import inversion_possible

        return not inversion_possible(self.engine.runner, self.helpers_policy is not None)

    def close(self) -> None:
        try:
            self.release()
        finally:
            try:
                self.engine.runner.finish()  # closes the runner's real-time session (gc back on)
            finally:
                try:
                    self.recorder.close()
                finally:
                    self._restore_helpers()  # the rest of the command (plots, ...) at its old policy


def open_standalone(kind: str, profile: RobotProfile, build: Optional[SimBuildModel], *, output: Optional[Path],
                    lockstep: Optional[bool] = None, faults: tuple[str, ...] = (), trace_capacity: int = 0,
                    extra_metadata: dict | None = None, attach=(), live=None) -> Standalone:
    from .recorder import writer_service

    writer_service()  # the log's writer process starts now, importing while the machine comes up
    rig, loop, runner = build_machine(profile, build, lockstep=lockstep, faults=faults, trace_capacity=trace_capacity)
    # lockstep: the job's thread steps the loop (the simulated clock stands still between
    # steps); real time: the loop thread cycles from configure to release (drives watch SYNC)
    eng = (InlineEngine if rig.lockstep else ThreadedEngine)(rig, loop, runner, profile, build)
    try:
        rec = open_recorder(kind, eng, Path(output) if output else default_log_path(kind), attach=attach,
                            extra_metadata=extra_metadata, live=live)
    except BaseException:
        rig.close()
        raise
    loop.recorder = rec
    s = Standalone(eng, rec)
    try:
        try:
            configure(rig, profile)
        except Exception as err:  # the log records why nothing moved, and the error names the log
            rec.event(eng.runner.clock_s(), "error", f"commissioning failed, no drive was switched on: {err}")
            err.log = str(rec.path)
            raise
        rec.event(eng.runner.clock_s(), "info", f"hardware configured ({'lockstep simulator' if rig.lockstep else 'real time'})")
        s.commissioning_warnings = commissioning_warnings(rig.hardware)
        for w in s.commissioning_warnings:
            rec.event(eng.runner.clock_s(), "warning", f"commissioning: {w}")
        if isinstance(eng, ThreadedEngine):
            if profile.control.realtime:  # before the loop thread starts: it inherits this and raises itself
                s.helper_priority(profile.control.rt_priority)
            eng.start()
        c0 = loop.cycle
        eng.wait(lambda: loop.cycle - c0 >= 5, 5.0)  # a measured pose and a warm joint-rate filter first
    except BaseException:
        s.close()
        raise
    return s


def commissioning_warnings(hw) -> list[str]:
    """Every drive's commissioning warnings (a torque offset cleared, an EMCY identifier of its
    own, a drive found in FAULT at start ...), in node order."""
    report = getattr(hw, "commissioning_report", None)
    return [w for rep in (report() if report is not None else []) for w in rep.get("warnings") or []]


# ------------------------------------------------------------------ outcomes
@dataclass
class Outcome:
    kind: str  # completed / faulted / stopped
    detail: Optional[str] = None  # the fault's reason, or signal / client / estop

    def __str__(self) -> str:
        return self.kind if self.detail is None else f"{self.kind} ({self.detail})"

    @property
    def exit_code(self) -> int:
        if self.kind == "completed":
            return EXIT_OK
        if self.kind == "stopped" and self.detail == "signal":
            return EXIT_INTERRUPTED
        return EXIT_FAULT


def exit_code(summary: dict) -> int:
    """The exit code a summary's ``outcome`` gives: completed 0, faulted 1, stopped by a
    signal 130, stopped by a client or an emergency stop 1."""
    out = str(summary.get("outcome", "completed"))
    if out == "completed":
        return EXIT_OK
    if out == "stopped (signal)":
        return EXIT_INTERRUPTED
    return EXIT_FAULT


class StopFlag:
    """Why a job was asked to stop: set by a signal handler, a client or the daemon's estop."""

    def __init__(self):
        self.event = threading.Event()
        self.why: Optional[str] = None
        self.message: Optional[str] = None  # what the loop's "ramped stop" event says

    def set(self, why: str, message: Optional[str] = None) -> None:
        if self.why is None:
            self.why = why
            self.message = message or why
        self.event.set()

    def is_set(self) -> bool:
        return self.event.is_set()


def _outcome(loop: ControlLoop, stop: Optional[StopFlag], since_cycle: int) -> Outcome:
    """The job's outcome: a fault raised since the job began (cycle ``since_cycle``), a stop."""
    fault = loop.fault if loop.fault is not None and (loop.fault_cycle or 0) >= since_cycle else None
    if fault is not None and fault.reason == "estop":
        return Outcome("stopped", "estop")
    if fault is not None:
        return Outcome("faulted", fault.reason)
    if stop is not None and stop.why is not None:
        return Outcome("stopped", stop.why)
    return Outcome("completed")


# ------------------------------------------------------------------ following a plan
def follow(engine: Engine, plan: Plan, *, progress=None, stop: Optional[StopFlag] = None,
           post_fault_s: float = 0.3, listener: Optional[Callable] = None) -> None:
    """Enable if needed, hand the loop the plan, wait until it is done, stopped or faulted."""
    loop = engine.loop
    try:
        engine.enable()
    except SafetyFault:
        if loop.mode is Mode.FAULT or (stop is not None and stop.is_set()):
            return  # an emergency stop or a fault came first: the outcome says which
        raise
    if stop is not None and stop.is_set():
        return  # stopped before the plan started
    if listener is not None:
        engine.call(lambda lp, now: lp.listeners.append(listener))
    try:
        ticket = loop.submit(plan)
        begin = getattr(progress, "begin_plan", None)  # a terminal bar: this plan's length and start
        if begin is not None:
            begin(plan.name, plan.duration, engine.now)
        fault_at = [None]

        inline = isinstance(engine, InlineEngine)
        motion = {Mode[m] for m in MOTION_MODES}
        moving = (Mode.TRACK, Mode.STOPPING)

        def done():
            # inline, this runs on the loop's own thread after its step: the loop's attributes
            # are its state (no snapshot dict per cycle); threaded, the published snapshot
            if inline:
                mode, plan_seq, sub = loop.mode, loop.plan_seq, loop.submission_result
            else:
                snap = loop.snapshot()
                mode, plan_seq = Mode[snap["mode"]], snap["plan_seq"]
                sub = None if snap["submission_seq"] is None else (
                    snap["submission_seq"], snap["submission"] is None, snap["submission"])
            if mode is Mode.FAULT:
                if fault_at[0] is None:
                    fault_at[0] = engine.now
                return engine.now - fault_at[0] >= post_fault_s or not inline
            if plan_seq != ticket:
                if sub is not None and sub[0] == ticket and not sub[1]:
                    raise RpmctlError(f"the loop refused the plan: {sub[2]}")
                return mode not in motion  # disabled before it started
            return mode not in moving  # finished or stopped: HOLD (or disabled)

        ok = engine.wait(done, plan.duration + 60.0, progress=progress, stop=stop.event if stop else None,
                         on_stop=lambda now: _stop(loop, now, stop.message or "signal"))
        if not ok and loop.mode is not Mode.FAULT:
            raise RpmctlError(f"{plan.name}: the plan did not finish within {plan.duration + 60.0:.0f} s "
                              f"(mode {loop.mode.name})")
    finally:
        if listener is not None:
            engine.call(lambda lp, now: lp.listeners.remove(listener) if listener in lp.listeners else None)


def plan_for(engine: Engine, traj: Trajectory, start=None) -> tuple[Plan, Any]:
    """Plan and check a trajectory from ``start`` (default: the measured pose), off the loop."""
    profile = engine.profile
    g = profile.geometry.to_geometry()
    if start is None:
        est = engine.loop.last
        if est is None:
            raise RpmctlError("no measured pose yet")
        start = (est.x, est.y)
    plan = plan_trajectory(traj, start, g, profile.limits)
    chk = check_plan(plan, g, profile.limits, profile.control.torque_limit_nm, profile.limits.task_mass_estimate_kg,
                     source=str(traj.source or traj.name))
    return plan, chk


def _reset_stats(engine: Engine, plan: Plan, trace: bool) -> None:
    def reset(loop, now):
        if hasattr(loop, "reset_stats"):
            loop.reset_stats()
        else:
            loop.tracking = TrackingStats()
            loop.peak_torque = 0.0
            loop.saturated_cycles = 0
        if trace:
            from .loop import Trace

            loop.trace = Trace(int(plan.duration / engine.profile.period_s) + 100)
    engine.call(reset)


@dataclass
class TrackResult:
    summary: dict
    fault: Optional[SafetyFault]
    outcome: Outcome = field(default_factory=lambda: Outcome("completed"))
    trace: object = None
    log: Optional[Path] = None
    sim_history: Optional[list] = None  # per simulated drive: [(sim time, CiA 402 state), ...]


def track_job(engine: Engine, plan: Plan, chk, recorder: Recorder, *, progress=None,
              stop: Optional[StopFlag] = None, trace: bool = False,
              since_cycle: Optional[int] = None) -> tuple[Outcome, dict]:
    """The body of a track job on a running machine, with a planned and checked plan:
    follow it; the outcome and the summary's figures (the caller adds what it owns)."""
    loop = engine.loop
    recorder.event(engine.now, "info", f"plan checked: {plan.duration:.3f} s, max {chk.max_speed_m_s:.3f} m/s, "
                                       f"margin {chk.min_margin:.3f}")
    since = loop.cycle if since_cycle is None else since_cycle
    record_plan(recorder, plan)
    _reset_stats(engine, plan, trace)
    cycles0, missed0 = loop.cycle, loop.missed
    follow(engine, plan, progress=progress, stop=stop)
    outcome = _outcome(loop, stop, since)
    return outcome, figures(engine, plan, outcome, loop.cycle - cycles0, loop.missed - missed0)


def trajectory_from_text(text: str, name: str) -> Trajectory:
    """A trajectory sent as content (by a client to the daemon), validated like a file."""
    from . import config as C

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"{name}: not valid YAML: {getattr(err, 'problem', err)}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{name}: (top level): expected a mapping of keys")
    return C._validate(Trajectory, data, name).model_copy(update={"source": name})


def record_plan(recorder: Recorder, plan: Plan, name: str = "plan") -> None:
    """The plan's phases as a metadata record (plots shade them and align runs on the path)."""
    recorder.add_metadata(name, {
        "name": plan.name, "duration_s": f"{plan.duration:.6f}",
        "phases": ",".join(p.name for p in plan.phases),
        "phase_starts_s": ",".join(f"{p.t0:.6f}" for p in plan.phases),
        "path_phases": ",".join(str(i) for i, p in enumerate(plan.phases) if p.is_path)})
    if plan.duration > 0:  # the path the 3D scene draws: the plan's path phases, every 5 ms
        pts = []
        for ph in plan.phases:
            if ph.is_path and ph.segment is not None:
                n = max(2, int(ph.duration / 0.005))
                pts += [(r.x, r.y) for r in (plan.sample(ph.t0 + ph.duration * k / n) for k in range(n + 1))]
        if len(pts) > 4000:
            pts = pts[:: len(pts) // 4000 + 1]
        if pts:
            recorder.set_scene_path(pts)


def _mm(v) -> Optional[float]:
    return None if v is None else round(v * 1e3, 6)


def figures(engine: Engine, plan: Plan, outcome: Outcome, cycles: int, missed: int) -> dict:
    loop = engine.loop
    tr = loop.tracking
    have = tr.n > 0
    rms = tr.rms() if have else (None, None)
    out = {
        "trajectory": plan.name,
        "outcome": str(outcome),
        "duration_s": round(plan.duration, 4),  # planned: approach + settle + path + settle
        "path_start_s": round(plan.path_start, 4),  # plan time at which the path starts (path time 0)
        "path_s": round(plan.path_duration, 4),  # planned time in the path phases
        "path_cycles": tr.n,
        "max_error_mm": [_mm(tr.max_ex), _mm(tr.max_ey)] if have else None,
        "rms_error_mm": [_mm(rms[0]), _mm(rms[1])] if have else None,
        "max_torque_nm": round(loop.peak_torque, 4) if cycles else None,
        "saturated_cycles": loop.saturated_cycles,
        "cycles": cycles,
        "missed_cycles": missed,
        "mode": "lockstep simulator" if engine.rig.lockstep else ("simulator (real time)" if engine.rig.sim else "hardware"),
        "fault": None if loop.fault is None else {"reason": loop.fault.reason, "detail": loop.fault.detail,
                                                  "cycle": loop.fault_cycle},
    }
    warnings = []
    _missed_warning(warnings, cycles, missed)
    if loop.saturated_cycles:
        warnings.append(f"torque saturated in {loop.saturated_cycles} cycles")
    out["warnings"] = warnings
    if engine.rig.sim is not None:
        thave = tr.true_n > 0
        trms = tr.true_rms() if thave else (None, None)
        out["true_max_error_mm"] = [_mm(tr.true_max_ex), _mm(tr.true_max_ey)] if thave else None
        out["true_rms_error_mm"] = [_mm(trms[0]), _mm(trms[1])] if thave else None
    return out


def _missed_warning(warnings: list, cycles: int, missed: int) -> None:
    """The missed-cycle warning, over the same cycles as the figures printed beside it (replaces
    one made over another window)."""
    warnings[:] = [w for w in warnings if not w.startswith(_MISSED_WARNING_KEY)]
    if cycles + missed and 100.0 * missed / (cycles + missed) > MISSED_TARGET_PCT:
        warnings.insert(0, f"{_MISSED_WARNING_KEY}{missed} missed cycles ({100.0 * missed / (cycles + missed):.2f} %) "
                           f"is above the {MISSED_TARGET_PCT} % target")


_MISSED_WARNING_KEY = "the loop: "


# the time a run may take beyond its plan: the enable walk before it, a stop ramp and the
# disable after it (a fault scheduled later than this would never fire)
RUN_SLACK_S = 3.0


def check_fault_horizon(faults, engine: Engine, plan: Plan) -> None:
    """Refuse, before any motion, a ``--fault`` scheduled after the run's planned end: it would
    never fire, and the run would report a clean outcome for a test that did not happen."""
    if not faults:
        return
    period = engine.profile.period_s
    end_s = engine.now + plan.duration + RUN_SLACK_S
    for spec in faults:
        ev = FaultEvent.parse(spec)
        at_s = ev.at_time_s if ev.at_time_s is not None else ev.at_cycle * period
        if at_s > end_s:
            when = f"{ev.at_time_s:g} s" if ev.at_time_s is not None else f"cycle {ev.at_cycle}"
            raise ConfigError(f"--fault {spec!r}: {when} is after the run's planned end (about cycle "
                              f"{int(end_s / period)}, {end_s:.2f} s of loop time, with {RUN_SLACK_S:g} s for the "
                              f"enable and the stop): it would never fire; allowed up to {end_s:.2f}s or cycle "
                              f"{int(end_s / period)}", field="--fault")


def injected_faults(specs, script: Optional[FaultScript], summary: dict) -> list[dict]:
    """Each ``--fault`` with the cycle at which it fired (the simulator's SYNC count for the
    drives' faults, the loop's cycle for the host's); a warning (in the summary)
    for one that fired and tripped nothing (a completed run: the loop rode it out, which the
    user should know) and for one that never fired."""
    fired = {id(e): c for c, e in (script.fired if script is not None else ())}
    events = script.events if script is not None else ()
    out = []
    for spec, ev in zip(specs, events):
        cycle = fired.get(id(ev))  # host-side: the runner (loop_stall) and the master's HAL (send_error) mark theirs
        out.append({"spec": spec, "side": "host" if ev.host_side else "simulator", "fired_cycle": cycle})
        if cycle is None:
            summary["warnings"].append(f"injected fault {spec} never fired (the run ended first)")
        elif summary.get("outcome") == "completed":
            summary["warnings"].append(f"injected fault {spec} fired at cycle {cycle} and tripped nothing: "
                                       "the run completed")
    return out


def track(profile: RobotProfile, build: Optional[SimBuildModel], traj: Trajectory, *, output=None,
          lockstep: Optional[bool] = None, faults=(), progress: Optional[Callable] = None,
          stop: Optional[StopFlag] = None, live=None) -> TrackResult:
    """``rpmctl track`` standalone: a machine of its own for one job (``live``: a
    :class:`rpmctl.live.Live` server that gets the log's messages as they are written)."""
    s = open_standalone("track", profile, build, output=output, lockstep=lockstep, faults=faults, live=live,
                        attach=[("trajectory.yaml", traj.source)],
                        extra_metadata={"trajectory": {"name": traj.name, "source": str(traj.source)}})
    try:
        since = s.engine.loop.cycle
        plan, chk = plan_for(s.engine, traj)
        check_fault_horizon(faults, s.engine, plan)
        outcome, summary = track_job(s.engine, plan, chk, s.recorder, progress=progress, stop=stop, since_cycle=since)
    finally:
        s.close()
    stats = s.engine.runner.finish()
    summary.update(cycles=stats.cycles, missed_cycles=stats.missed, loop=stats.as_dict(),
                   recorder_dropped=s.recorder.dropped, log=str(s.recorder.path), drives_after=s.drives_after)
    summary["warnings"][:0] = [f"commissioning: {w}" for w in s.commissioning_warnings]
    _missed_warning(summary["warnings"], stats.cycles, stats.missed)  # the whole run's, as printed
    if s.recorder.dropped:
        summary["warnings"].append(f"the recorder dropped {s.recorder.dropped} records: the log has gaps")
    rig = s.engine.rig
    if faults:
        summary["injected_faults"] = injected_faults(faults, getattr(rig, "fault_script", None), summary)
    history = [list(d.history) for d in rig.sim.drives] if rig.sim is not None else None
    return TrackResult(summary, s.engine.loop.fault, outcome, s.engine.loop.trace, s.recorder.path, history)


# ------------------------------------------------------------------ enable test
def enable_test_job(engine: Engine, hold_s: float = 1.0) -> dict:
    """Enable through the loop (its checks on), hold the measured pose for ``hold_s``, disable."""
    loop = engine.loop
    steps = []
    since = loop.cycle
    stale = [0]

    def count(lp, now, js, est):
        stale[0] += 3 - sum(js.fresh)

    try:
        engine.enable()
        steps.append({"step": "enable", "states": [d.get("state") for d in drives_report(engine.rig.hardware)]})
        engine.call(lambda lp, now: lp.listeners.append(count))
        t0, c0 = engine.now, loop.cycle
        engine.wait(lambda: engine.now - t0 >= hold_s or loop.mode is Mode.FAULT, hold_s + 5.0)
        engine.call(lambda lp, now: lp.listeners.remove(count))
        n = loop.cycle - c0
        steps.append({"step": f"hold for {hold_s:g} s", "cycles": n, "stale_tpdos": stale[0],
                      "stale_pct": round(100.0 * stale[0] / max(3 * n, 1), 2),
                      "position_rad": list(loop.last_state.position) if loop.last_state else None})
        engine.disable()
    except SafetyFault:
        pass
    report = drives_report(engine.rig.hardware)
    steps.append({"step": "disable", "states": [d.get("state") for d in report]})
    outcome = _outcome(loop, None, since)
    warnings = []
    hold = next((st for st in steps if "stale_pct" in st), None)
    if hold is not None and hold["stale_pct"] > STALE_TARGET_PCT:
        warnings.append(f"{hold['stale_pct']} % of the TPDOs were stale (more than {STALE_TARGET_PCT} %): "
                        "check the bus load, the wiring and bus.tpdo_wait_fraction")
    ok = outcome.kind == "completed" and not warnings and all(d.get("state") == "SWITCH ON DISABLED" for d in report)
    return {"steps": steps, "outcome": str(outcome), "ok": ok, "warnings": warnings,
            "fault": None if loop.fault is None else {"reason": loop.fault.reason, "detail": loop.fault.detail}}


# ------------------------------------------------------------------ identification in a worker process
_cells = None  # in the worker: the parent's (wanted job, progress) cells
_job = 0  # in the worker: the identification running now (its job number)


IDENTIFY_NICE = 10  # the identification worker's niceness


class IdentificationCancelled(RuntimeError):
    """The parent abandoned the identification (the job that wanted it failed or was stopped,
    or a newer identification superseded it)."""


def _worker_init(cells, parent: int) -> None:
    """In the worker: keep the shared cells; exit when the parent process is gone (a daemon
    killed with SIGKILL must not leave its worker behind)."""
    global _cells
    _cells = cells
    # a Ctrl-C at the terminal reaches the whole process group: the parent turns it into a ramped
    # stop and closes this worker itself (killed if identification is running); SIGTERM (systemd)
    # and the parent's death still end it
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:  # background work: the optimiser yields the CPU to everything that serves the robot
        if os.sched_getscheduler(0) != os.SCHED_OTHER:  # spawned from a real-time thread: not here
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.nice(IDENTIFY_NICE)
    except OSError:
        pass

    def watch():  # the parent's pid is passed in: it may be gone before this runs
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _worker_progress(k, fun) -> None:
    """Each DE generation: the latest (generation, objective) for the parent to show (a cell,
    not a queue: the last generation is never dropped); an identification the parent no longer
    wants (cancelled, or superseded by a newer one) ends here."""
    wanted, cell = _cells
    if wanted.value != _job:
        raise IdentificationCancelled("identification abandoned by the job")
    seq = cell[0]  # a sequence number, odd while the cell is written (one writer: this process)
    cell[0] = seq + 1.0
    cell[1], cell[2], cell[3] = _job, k, fun
    cell[0] = seq + 2.0


def _de_in_worker(job: int, args: tuple, kwargs: dict):
    """(Identification, seconds, when it started by time.monotonic(): system-wide here)."""
    global _job
    from .calibration import run as R

    _job = job
    started = time.monotonic()
    try:
        if _cells is not None and _cells[0].value != job:  # abandoned while it was queued
            raise IdentificationCancelled("identification abandoned by the job")
        ident, seconds = R.run_de(*args, **kwargs, progress=_worker_progress)
        return ident, seconds, started
    finally:
        _job = 0


def _report_in_worker(args: tuple, kwargs: dict):
    from .calibration import run as R

    return R.build_report(*args, **kwargs)


def _warm() -> bool:
    import scipy.optimize  # noqa: F401  (identify() imports it when it runs)

    from .calibration import run  # noqa: F401

    return True


class IdentifyWorker:
    """A worker process for identification, with a progress cell and the number of the
    identification the parent wants (lock-free shared memory: a worker killed at any instant
    leaves no lock behind for the parent to block on).

    The daemon starts it before its loop runs (spawning later, with torque on, costs the
    loop a SYNC gap: measured 67 ms on the wire); a standalone job makes one for the job.
    One identification at a time (the worker has one process): a new one supersedes any
    earlier one still running, which stops at its next generation."""

    def __init__(self):
        self._ctx = multiprocessing.get_context("spawn")
        self._wanted = self._ctx.RawValue("q", 0)  # 0: none; an aligned 8-byte store, read whole
        self._cell = self._ctx.RawArray("d", [0.0, 0.0, -1.0, math.nan])  # sequence, job, generation, objective
        self._jobs = 0
        self._futures: list[cf.Future] = []  # what was submitted (close() ends an idle worker at once)
        self._lock = threading.Lock()  # submissions (the daemon's job and service threads) against close()
        self._closed = False
        self._ex = cf.ProcessPoolExecutor(max_workers=1, mp_context=self._ctx, initializer=_worker_init,
                                          initargs=((self._wanted, self._cell), os.getpid()))

    def start(self, wait: bool = True) -> "IdentifyWorker":
        """Start the process and have it import everything; ``wait=False`` returns at once
        (the imports run on the other core while the caller goes on; identify() queues behind them)."""
        fut = self._submit(_warm)
        if wait:
            fut.result(120)
        return self

    def identify(self, q_cal, profile, datum_spec, settings) -> "PendingIdentification":
        """Start the identification from the calibration readings; returns at once."""
        with self._lock:
            self._jobs += 1
            job = self._jobs
            self._wanted.value = job
            fut = self._submit_locked(_de_in_worker, job, (q_cal, profile, datum_spec, settings), {})
        return PendingIdentification(self, fut, job)

    def call(self, fn: Callable, *args) -> cf.Future:
        """Any other background job for the worker's process (a module-level ``fn``); it runs
        after what was queued before it, at the worker's niceness.  ``fn`` must leave nothing
        running in the worker when it returns (no thread still writing, no buffered file):
        close() terminates a worker the moment every job it was given is done."""
        return self._submit(fn, *args)

    def report(self, *args, stop=None, **kwargs) -> dict:
        """calibration.run.build_report in the worker (numpy work off the loop's process); a
        ``stop`` flag set meanwhile abandons it (IdentificationCancelled), as it does the
        identification: a stopped job writes no calibrated profile."""
        fut = self._submit(_report_in_worker, args, kwargs)
        # (on a stop: cancelled if still queued; a report that runs is short and harmless)
        return _wait_for(fut, "identification report", stop, on_stop=fut.cancel)

    def _submit(self, fn: Callable, *args) -> cf.Future:
        with self._lock:
            return self._submit_locked(fn, *args)

    def _submit_locked(self, fn: Callable, *args) -> cf.Future:
        if self._closed:
            raise RuntimeError("the identification worker is closed")
        fut = self._ex.submit(fn, *args)
        self._futures = [f for f in self._futures if not f.done()] + [fut]
        return fut

    def latest(self, job: Optional[int] = None) -> Optional[tuple[int, float]]:
        """The last (DE generation, objective) of identification ``job`` (default: the newest);
        None before its first generation."""
        job = self._jobs if job is None else job
        c = self._cell
        for _ in range(3):  # a read across a write is seen and retried: the sequence moved or is odd
            s0, j, k, fun, s1 = c[0], c[1], c[2], c[3], c[0]
            if s0 == s1 and not int(s0) & 1:
                return (int(k), fun) if j == job else None
        return None

    def _cancel(self, job: int) -> None:
        if self._wanted.value == job:
            self._wanted.value = 0

    def close(self, kill: bool = False) -> None:
        """Shut the worker down; ``kill``: terminate it first (an interrupted job does not wait
        for an identification it no longer wants: with the paper's settings that is minutes).
        A worker with nothing left to do is ended the same way: nothing of it is lost, and its
        orderly exit (the interpreter's teardown with scipy loaded) took 0.26 s here, after the
        report was out."""
        with self._lock:  # nothing is submitted after this: an idle worker stays idle until terminated
            self._closed = True
            idle = all(f.done() for f in self._futures)
        self._wanted.value = 0
        if kill or idle:
            for p in list((getattr(self._ex, "_processes", None) or {}).values()):
                try:
                    p.terminate()
                except (OSError, AttributeError):
                    pass
        self._ex.shutdown(wait=True, cancel_futures=True)


def _wait_for(fut: cf.Future, what: str, stop=None, *, on_poll: Optional[Callable[[], None]] = None,
              on_stop: Callable[[], None] = lambda: None):
    """``fut``'s result from the identification worker, polled every 0.1 s (``on_poll`` after
    each poll, the last included).  A ``stop`` flag set meanwhile abandons it (``on_stop()``,
    then IdentificationCancelled), and so does the worker's shutdown: a cancellation while
    queued, or the pool broken by close(kill=True) after the job's stop (the service going
    down); a pool broken otherwise is raised as it is."""
    while True:
        try:
            return fut.result(timeout=0.1)
        except cf.TimeoutError:
            pass
        except cf.CancelledError:  # cancelled while queued (cancel(), or the worker's shutdown)
            raise IdentificationCancelled(f"{what} abandoned before it started") from None
        except BrokenProcessPool as err:  # the worker was terminated: close(kill=True)
            if stop is not None and stop.is_set():
                raise IdentificationCancelled(f"{what} abandoned: the job was stopped and its worker closed") from err
            raise
        finally:
            if on_poll is not None:
                on_poll()
        if stop is not None and stop.is_set():
            on_stop()
            raise IdentificationCancelled(f"{what} abandoned: the job was stopped")


class PendingIdentification:
    """An identification running in the worker (started as soon as the calibration readings
    are in, while the validation path is driven: it needs only the former)."""

    def __init__(self, worker: IdentifyWorker, fut: cf.Future, job: int):
        self.worker = worker
        self.job = job
        self.started: Optional[float] = None  # time.monotonic() when the worker began it
        self._fut = fut

    def result(self, progress: Optional[Callable] = None, stop=None):
        """(Identification, seconds) once it is done, DE progress as it goes; a ``stop`` flag
        set meanwhile (``is_set()``) abandons it: IdentificationCancelled."""
        last = [None]

        def poll():
            now = self.worker.latest(self.job)
            if now is not None and now != last[0]:
                last[0] = now
                progress(*now)

        ident, seconds, self.started = _wait_for(self._fut, "identification", stop,
                                                 on_poll=poll if progress is not None else None,
                                                 on_stop=lambda: self.cancel(wait_s=0.0))
        return ident, seconds

    def cancel(self, wait_s: float = 10.0) -> None:
        """Abandon it: the worker stops at its next generation (its refinement, if running,
        finishes); wait up to ``wait_s`` for that.  A newer identification is never touched."""
        if self._fut.done():
            return
        self._fut.cancel()  # (only if still queued behind other work)
        self.worker._cancel(self.job)
        if wait_s > 0:
            try:
                self._fut.result(timeout=wait_s)
            except Exception:  # noqa: BLE001 - IdentificationCancelled, as asked; or whatever else ended it
                pass


def identify_in_worker(q_cal, q_val, profile, datum_spec, settings, *, progress: Optional[Callable] = None,
                       worker: Optional[IdentifyWorker] = None, pending: Optional[PendingIdentification] = None,
                       stop=None, build=None, data_sha: str = "", data_source: str = ""):
    """``calibration.run.run_identify`` in a worker process (the loop's process keeps one
    busy thread): the identification ``pending`` already started, or one started now; then
    its report against the validation readings."""
    own = None
    if pending is None:
        if worker is None:
            worker = own = IdentifyWorker()
        pending = worker.identify(q_cal, profile, datum_spec, settings)
    try:
        ident, seconds = pending.result(progress, stop)
        return ident, pending.worker.report(ident, profile, q_val, build, data_sha, data_source, seconds, stop=stop)
    finally:
        if own is not None:
            own.close()


# ------------------------------------------------------------------ calibration
@dataclass
class CalibrationCollected:
    cal: tuple  # Collector.readings() of each path: (q, sd, n, targets, index) of its sampled stations
    val: tuple
    outcome: Outcome
    warnings: list = field(default_factory=list)  # stations left out (not sampled)


# a calibration path whose stations cannot identify the 12 parameters is refused before motion
# (a 2e-6 degree circle: 1e53 after the fact); the paper's own circle is 7.8e5, the grid 160
REFUSED_CONDITION = 1e7


def stations_conditioning(engine: Engine, targets) -> float:
    """The identification's condition number for stations at ``targets`` (m), at the profile's
    nominal geometry and the default datum (inf for fewer than 12)."""
    import numpy as np

    from .calibration.identify import planned_conditioning
    from .calibration.params import parse_datum

    g = engine.profile.geometry.to_geometry()
    return planned_conditioning(np.array(targets, float).reshape(-1, 2), g, parse_datum("mean_length", g))


def check_identifiable(engine: Engine, recorder: Optional[Recorder], traj: Trajectory, plan: Plan) -> float:
    """The identification's condition number for the path's stations, at the nominal geometry
    (default datum), before any motion: over ``REFUSED_CONDITION`` a planning error; over the
    report's trusted bound a warning in the log (the result will be marked not trusted)."""
    from .calibration.identify import MAX_PLANNED_CONDITION

    targets = [w.target for w in plan.windows]
    cond = stations_conditioning(engine, targets)
    if not cond <= REFUSED_CONDITION:
        raise PlanningError(f"calibration path {traj.name}: its {len(targets)} stations cannot identify the 12 "
                            f"parameters (condition number {cond:.3g} at the nominal geometry; allowed <= "
                            f"{REFUSED_CONDITION:g}): spread the stations over the workspace (the grid path: ~160)", "path")
    if cond > MAX_PLANNED_CONDITION and recorder is not None:
        msg = (f"calibration path {traj.name}: condition number {cond:.3g} at the nominal geometry (trusted <= "
               f"{MAX_PLANNED_CONDITION:g}): the result will be marked not trusted; the grid path gives ~160")
        log.warning("%s", msg)
        recorder.event(engine.now, "warning", msg)
    return cond


def check_sampling(traj: Trajectory, rate_hz: float) -> None:
    """A sampling window shorter than the loop's period may hold no reading at all: refused
    before motion (``calibrate``) and by ``rpmctl check``."""
    period = 1.0 / rate_hz
    if traj.samples is not None and traj.samples.average_s < period - 1e-12:
        raise PlanningError(f"{traj.source or traj.name}: samples.average_s = {traj.samples.average_s:g} s is shorter "
                            f"than the loop's period ({period:g} s at control.rate_hz {rate_hz:g}): allowed "
                            f"{period:g} to 10 s", "samples.average_s")


def _unsampled_stations(engine: Engine, recorder: Optional[Recorder], plan: Plan, col, set_id: int) -> str:
    """Stations whose sampling window the loop jumped over (it missed cycles across it: in real
    time a stall of the host, or of this process, longer than the window) are left out, with a
    warning in the log and the journal, as long as the sampled ones still identify the
    parameters (the calibration path: at least 12 stations and the condition number the path
    itself is held to before motion) or validate them (half the validation path's stations);
    otherwise the calibration fails, naming them.  A station the loop did not jump over (no
    cycle missed across its window) fails it as well.  Returns the warning."""
    from .calibration.identify import MAX_PLANNED_CONDITION

    missed = col.unsampled
    wins = plan.windows
    what = f"calibration path {plan.name}" if set_id == 0 else f"validation path {plan.name}"

    def where(ks):
        return ", ".join(f"{k} ({wins[k].target[0] * 1e3:.1f}, {wins[k].target[1] * 1e3:.1f}) mm at "
                         f"{wins[k].t0:.3f}-{wins[k].t1:.3f} s" for k in ks[:5]) + (" ..." if len(ks) > 5 else "")

    jumped = set(col.stalled_over)
    unexplained = [k for k in missed if k not in jumped]
    if unexplained:  # no cycle missed there: not the host's; as before, the calibration fails
        raise RpmctlError(f"{what}: stopped before every station was sampled ({len(wins) - len(missed)} of "
                          f"{len(wins)}): station {where(unexplained)} had no cycle in its window")
    n_left = len(wins) - len(missed)
    jumps = sorted({int(col.skipped[k]) for k in missed})  # (one stall over several windows: one count)
    head = (f"{what}: {len(missed)} of {len(wins)} stations not sampled (the loop did not run across their "
            f"{wins[missed[0]].t1 - wins[missed[0]].t0:.3f} s windows: {', '.join(map(str, jumps))} cycles missed, "
            f"a stall of the host or of this process): station {where(missed)}")
    if set_id == 0:
        cond = stations_conditioning(engine, [w.target for k, w in enumerate(wins) if col.n[k] > 0])
        if not cond <= REFUSED_CONDITION:
            raise RpmctlError(f"{head}; the {n_left} sampled cannot identify the 12 parameters (condition number "
                              f"{cond:.3g}; allowed <= {REFUSED_CONDITION:g}, at least 12 stations)")
        msg = f"{head}; identified from the {n_left} sampled (condition number {cond:.3g})"
        if cond > MAX_PLANNED_CONDITION:
            msg += (f": above the trusted {MAX_PLANNED_CONDITION:g} at the nominal geometry, the result will be "
                    "marked not trusted")
    else:
        if n_left < max(1, (len(wins) + 1) // 2):  # the validation judges the result: half the circle at least
            raise RpmctlError(f"{head}; {n_left} left to validate with (at least half of them needed)")
        msg = f"{head}; validated on the {n_left} sampled"
    log.warning("%s", msg)
    if recorder is not None:
        recorder.event(engine.now, "warning", msg)
    return msg


def calibrate_collect_job(engine: Engine, traj: Trajectory, validation: Trajectory, recorder: Recorder, *,
                          progress=None, stop: Optional[StopFlag] = None,
                          on_calibration_readings: Optional[Callable[[tuple], None]] = None) -> CalibrationCollected:
    """Drive the calibration path and the validation path (both planned before the first
    moves: the second from the first's end) and collect the averaged readings.
    ``on_calibration_readings(readings)``: called with the calibration path's readings before
    the validation path starts (the identification needs only those)."""
    from .calibration.collect import Collector

    loop = engine.loop
    since = loop.cycle
    plan1, _ = plan_for(engine, traj)
    plan2, _ = plan_for(engine, validation, start=plan1.end)
    for t in (traj, validation):
        check_sampling(t, engine.profile.control.rate_hz)
    check_identifiable(engine, recorder, traj, plan1)
    readings = []
    warnings: list[str] = []
    for set_id, plan in ((0, plan1), (1, plan2)):
        col = Collector(plan, set_id, recorder)
        record_plan(recorder, plan, "plan" if set_id == 0 else "plan_validation")
        _reset_stats(engine, plan, False)
        follow(engine, plan, progress=progress, stop=stop, listener=col)
        col.finish_all(engine.now)
        outcome = _outcome(loop, stop, since)
        if outcome.kind != "completed":
            return CalibrationCollected((), (), outcome)
        if not col.complete:
            warnings.append(_unsampled_stations(engine, recorder, plan, col, set_id))
        readings.append(col.readings())
        if set_id == 0 and on_calibration_readings is not None:
            on_calibration_readings(readings[0])
    return CalibrationCollected(readings[0], readings[1], Outcome("completed"), warnings)


def calibration_output_checked(output: Path, profile: RobotProfile) -> Path:
    """Where the calibrated profile goes; never over the nominal profile."""
    output = Path(output)
    if profile.source and output.resolve() == Path(profile.source).resolve():
        raise ConfigError(f"--output {output}: refusing to overwrite the nominal profile; choose another file")
    # the folder, made if missing (as the write at the end does), must take files: found before any motion
    folder = output.resolve().parent
    existing = next((p for p in (folder, *folder.parents) if p.exists()), None)
    if existing is not None and (not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK)):
        what = "is not a folder" if not existing.is_dir() else "is not writable"
        raise ConfigError(f"--output {output}: {existing} {what}; the calibrated profile and its readings "
                          "could not be written after the paths", field="--output")
    if output.is_dir():
        raise ConfigError(f"--output {output}: is a folder; name the calibrated profile's file", field="--output")
    return output


def identify_and_write(collected: CalibrationCollected, profile: RobotProfile, build, datum: str, settings,
                       output: Path, recorder: Optional[Recorder], progress=None, *, seed=None,
                       worker: Optional[IdentifyWorker] = None,
                       pending: Optional[PendingIdentification] = None, stop=None) -> dict:
    """Readings CSV, identification in a worker process (``pending``: the one already started
    from the calibration readings), the calibrated profile; the report."""
    from .calibration import run as R
    from .calibration.collect import write_csv

    csv_path = output.with_suffix(".readings.csv")
    write_csv(csv_path, [(0, *collected.cal), (1, *collected.val)])
    ident, report = identify_in_worker(collected.cal[0], collected.val[0], profile, datum, settings,
                                       build=build if profile.bus.simulate else None,
                                       data_sha=R.sha256_of(csv_path), data_source=str(csv_path), progress=progress,
                                       worker=worker, pending=pending, stop=stop)
    if collected.warnings:  # stations left out: the report says so (the result stands on the rest)
        report["warnings"] = list(collected.warnings) + list(report.get("warnings", ()))
    if recorder is not None:
        recorder.add_metadata("calibration_result", {**report["parameters"], "datum": datum, "seed": seed,
                                                     "maxiter": settings.maxiter})
    R.write_profile(output, R.calibrated_profile(profile, ident, report, (collected.cal[0], collected.val[0])),
                    profile.source)
    report["readings_csv"] = str(csv_path)
    report["output"] = str(output)
    report["_identified_geometry"] = ident.geometry
    report["_de_history"] = list(ident.de_history)
    return report
