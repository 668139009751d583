"""Jobs: a whole run from profiles to a finished log and a summary.

Used by the CLI standalone and by the daemon.  Every job: build the rig, open the
recorder, configure the hardware, read the measured pose, plan and check the whole
motion before any torque, enable, run, stop, disable; the log is finished and the
hardware released in ``finally``, whatever happened.
"""

from __future__ import annotations

import datetime as _dt
import logging
import platform
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import yaml

from rpmctl_hal.sim.faults import FaultEvent, FaultScript

from . import __version__
from .config import RobotProfile, SimBuildModel, Trajectory
from .errors import ConfigError, SafetyFault
from .loop import ControlLoop, Mode
from .recorder import Recorder
from .rig import Rig, build_rig
from .runner import Runner
from .trajectory import Plan, check_plan, plan_trajectory

log = logging.getLogger(__name__)


def default_log_path(kind: str) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{kind}-{stamp}.mcap"


def _file_bytes(path) -> bytes:
    try:
        return Path(path).read_bytes()
    except (OSError, TypeError):
        return b""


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
    """The profiles used, attached to the log as they were read."""
    out = [("profile.yaml", yaml.safe_dump(profile.model_dump(mode="json", exclude_none=True), sort_keys=False).encode(),
            "application/yaml")]
    if build is not None:
        out.append(("sim_build.yaml", yaml.safe_dump(build.model_dump(mode="json"), sort_keys=False).encode(),
                    "application/yaml"))
    for name, path in others:
        data = _file_bytes(path)
        if data:
            out.append((name, data, "application/yaml"))
    return out


@dataclass
class Session:
    """An open rig with a loop, a recorder and a runner: the pieces every job shares."""

    profile: RobotProfile
    rig: Rig
    loop: ControlLoop
    runner: Runner
    recorder: Recorder

    def cycles(self, n: int) -> None:
        k = [0]

        def until():
            k[0] += 1
            return k[0] >= n

        self.runner.run(until)

    def release(self) -> None:
        """Disable the drives and release the bus (the log stays open).  Idempotent."""
        try:
            if self.rig.hardware.state.value in ("active", "fault"):
                self.loop.disable(self.runner.now)
        except Exception as err:  # still release the bus and finish the log
            log.error("disabling the drives failed: %s", err)
        finally:
            self.rig.close()

    def close(self) -> None:
        try:
            self.release()
        finally:
            self.recorder.close()


def open_session(kind: str, profile: RobotProfile, build: Optional[SimBuildModel], *, output: Optional[Path],
                 lockstep: Optional[bool] = None, faults: tuple[str, ...] = (), trace_capacity: int = 0,
                 extra_metadata: dict | None = None, attach=()) -> Session:
    try:
        script = FaultScript(FaultEvent.parse(s) for s in faults)
    except ValueError as err:
        raise ConfigError(f"--fault: {err}") from None
    if faults and not profile.bus.simulate:
        raise ConfigError("--fault: fault injection needs the simulator (bus.simulate: true)")
    rig = build_rig(profile, build, lockstep=lockstep, faults=script)
    path = Path(output) if output else default_log_path(kind)
    try:
        rec = Recorder(path, metadata=run_metadata(kind, profile, build, extra_metadata),
                       attachments=attachments_for(profile, build, *attach),
                       queue_size=50_000 if rig.lockstep else 200_000, backpressure=rig.lockstep)
    except BaseException:
        rig.close()
        raise
    loop = ControlLoop(rig.hardware, profile, recorder=rec, truth=(lambda: rig.sim.truth) if rig.sim else None,
                       trace_capacity=trace_capacity)
    runner = Runner(loop, lockstep=rig.lockstep, realtime_setup=profile.control.realtime,
                    rt_priority=profile.control.rt_priority, spin_us=profile.control.spin_us)
    s = Session(profile, rig, loop, runner, rec)
    try:
        rig.hardware.configure()
        rec.event(0.0, "info", f"hardware configured ({'lockstep simulator' if rig.lockstep else 'real time'})")
        s.cycles(5)  # a measured pose and warm joint-rate filter before anything moves
    except BaseException:
        s.close()
        raise
    return s


@dataclass
class TrackResult:
    summary: dict
    fault: Optional[SafetyFault]
    trace: object = None
    log: Optional[Path] = None
    sim_history: Optional[list] = None  # per simulated drive: [(sim time, CiA 402 state), ...]


def run_plan(session: Session, plan: Plan, *, progress=None, stop: Optional[threading.Event] = None,
             post_fault_s: float = 0.3) -> None:
    """Enable, follow the plan, hold, stop on request; a fault ends it (after logging the stop)."""
    loop, runner = session.loop, session.runner
    loop.enable(runner.now)
    loop.start_plan(plan, runner.now)
    fault_at = [None]

    def until():
        if loop.mode is Mode.FAULT:
            if fault_at[0] is None:
                fault_at[0] = runner.now
            return runner.now - fault_at[0] >= post_fault_s
        return loop.mode is Mode.HOLD and (loop.plan_done or loop._stop is not None)

    runner.run(until, max_s=plan.duration + 60.0, progress=progress, stop=stop,
               on_stop=lambda now: loop.request_stop(now, "signal"))


def track(profile: RobotProfile, build: Optional[SimBuildModel], traj: Trajectory, *, output=None,
          lockstep: Optional[bool] = None, faults=(), progress: Optional[Callable] = None,
          stop: Optional[threading.Event] = None) -> TrackResult:
    geometry = profile.geometry.to_geometry()
    session = open_session("track", profile, build, output=output, lockstep=lockstep, faults=faults,
                           trace_capacity=0, attach=[("trajectory.yaml", traj.source)],
                           extra_metadata={"trajectory": {"name": traj.name, "source": str(traj.source)}})
    fault = None
    try:
        est = session.loop.last
        plan = plan_trajectory(traj, (est.x, est.y))
        check = check_plan(plan, geometry, profile.limits, profile.control.torque_limit_nm,
                           profile.limits.task_mass_estimate_kg, source=str(traj.source or traj.name))
        from .loop import Trace

        session.loop.trace = Trace(int(plan.duration / profile.period_s) + 100)
        session.recorder.event(session.runner.now, "info", f"plan checked: {plan.duration:.3f} s, "
                               f"max {check.max_speed_m_s:.3f} m/s, margin {check.min_margin:.3f}")
        run_plan(session, plan, progress=progress, stop=stop)
        fault = session.loop.fault
    finally:
        session.close()
    stats = session.runner.finish()
    history = [list(d.history) for d in session.rig.sim.drives] if session.rig.sim is not None else None
    return TrackResult(summarise(session, stats, plan), fault, session.loop.trace, session.recorder.path, history)


def summarise(session: Session, stats, plan: Plan) -> dict:
    loop = session.loop
    tr = loop.tracking
    rms = tr.rms()
    out = {
        "trajectory": plan.name,
        "duration_s": round(plan.duration, 4),
        "path_cycles": tr.n,
        "max_error_mm": [round(tr.max_ex * 1e3, 6), round(tr.max_ey * 1e3, 6)],
        "rms_error_mm": [round(rms[0] * 1e3, 6), round(rms[1] * 1e3, 6)],
        "max_torque_nm": round(loop.peak_torque, 4),
        "saturated_cycles": loop.saturated_cycles,
        "cycles": stats.cycles,
        "missed_cycles": stats.missed,
        "loop": stats.as_dict(),
        "recorder_dropped": session.recorder.dropped,
        "log": str(session.recorder.path),
        "mode": "lockstep simulator" if session.rig.lockstep else ("simulator (real time)" if session.rig.sim else "hardware"),
        "fault": None if loop.fault is None else {"reason": loop.fault.reason, "detail": loop.fault.detail,
                                                  "cycle": loop.fault_cycle},
    }
    if session.rig.sim is not None:
        trms = tr.true_rms()
        out["true_max_error_mm"] = [round(tr.true_max_ex * 1e3, 6), round(tr.true_max_ey * 1e3, 6)]
        out["true_rms_error_mm"] = [round(trms[0] * 1e3, 6), round(trms[1] * 1e3, 6)]
    return out
