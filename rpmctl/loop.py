"""The fixed-rate control loop: ``step(now)`` = read -> estimate -> reference -> control
-> write -> record, plus the group fault reaction.  Only the runner reads the clock.

Modes: IDLE (drives disabled, reading), HOLD (enabled, holding a pose), TRACK (following
a plan), STOPPING (a ramped stop to rest, then HOLD), FAULT (every drive quick-stopped;
needs an explicit reset).
"""

from __future__ import annotations

import enum
import logging
import math
import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from rpmctl_hal import cia402
from rpmctl_hal.base import Hardware
from rpmctl_hal.types import HalEventKind, JointCommand, JointState, Lifecycle

from .config import RobotProfile
from .control import Estimate, Estimator, TaskPD
from .errors import SafetyFault
from .kinematics import Geometry
from .trajectory import Plan

log = logging.getLogger(__name__)
WORKSPACE_TOLERANCE_M = 0.01


class Mode(enum.IntEnum):
    IDLE = 0
    HOLD = 1
    TRACK = 2
    STOPPING = 3
    FAULT = 4


class _Stop:
    """A ramped stop: decelerate along the current reference velocity to rest."""

    def __init__(self, t0, x, y, vx, vy, stop_time):
        v = math.hypot(vx, vy)
        self.t0, self.x, self.y = t0, x, y
        self.ux, self.uy = (vx / v, vy / v) if v > 1e-9 else (0.0, 0.0)
        self.v = v
        self.T = stop_time if v > 1e-9 else 0.0
        self.a = v / self.T if self.T > 0 else 0.0

    def sample(self, t):
        tau = min(max(t - self.t0, 0.0), self.T)
        s = self.v * tau - 0.5 * self.a * tau * tau
        sd = self.v - self.a * tau
        sdd = -self.a if tau < self.T else 0.0
        return (self.x + self.ux * s, self.y + self.uy * s, self.ux * sd, self.uy * sd,
                self.ux * sdd, self.uy * sdd, t - self.t0 >= self.T)


@dataclass
class TrackingStats:
    """Accumulated over the cycles of the path phases (not the approach)."""

    n: int = 0
    max_ex: float = 0.0
    max_ey: float = 0.0
    sq_ex: float = 0.0
    sq_ey: float = 0.0
    true_max_ex: float = 0.0
    true_max_ey: float = 0.0
    true_sq_ex: float = 0.0
    true_sq_ey: float = 0.0
    true_n: int = 0

    def add(self, ex, ey, tex=None, tey=None):
        self.n += 1
        ax, ay = abs(ex), abs(ey)
        if ax > self.max_ex:
            self.max_ex = ax
        if ay > self.max_ey:
            self.max_ey = ay
        self.sq_ex += ex * ex
        self.sq_ey += ey * ey
        if tex is not None:
            self.true_n += 1
            ax, ay = abs(tex), abs(tey)
            if ax > self.true_max_ex:
                self.true_max_ex = ax
            if ay > self.true_max_ey:
                self.true_max_ey = ay
            self.true_sq_ex += tex * tex
            self.true_sq_ey += tey * tey

    def rms(self):
        n = max(self.n, 1)
        return math.sqrt(self.sq_ex / n), math.sqrt(self.sq_ey / n)

    def true_rms(self):
        n = max(self.true_n, 1)
        return math.sqrt(self.true_sq_ex / n), math.sqrt(self.true_sq_ey / n)


class Trace:
    """Preallocated per-cycle arrays for plots and summaries (never grown in the loop)."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.n = 0
        self.data = np.full((capacity, 7), np.nan)  # t, ex, ey, true_ex, true_ey, phase, tau_max

    def add(self, t, ex, ey, tex, tey, phase, taumax):
        if self.n < self.capacity:
            row = self.data[self.n]
            row[0] = t
            row[1] = ex
            row[2] = ey
            row[3] = tex
            row[4] = tey
            row[5] = phase
            row[6] = taumax
            self.n += 1

    def view(self):
        return self.data[: self.n]


class ControlLoop:
    def __init__(self, hw: Hardware, profile: RobotProfile, geometry: Optional[Geometry] = None, *,
                 recorder=None, truth: Optional[Callable[[], tuple]] = None, trace_capacity: int = 0):
        self.hw = hw
        self.profile = profile
        self.geometry = geometry or profile.geometry.to_geometry()
        self.period = profile.period_s
        c, lim = profile.control, profile.limits
        self.est = Estimator(self.geometry, self.period, c.velocity_filter_hz)
        self.pd = TaskPD(c.kp_n_per_m, c.kv_n_s_per_m, c.torque_limit_nm)
        self.limits = lim
        self.recorder = recorder
        self.truth = truth
        self.mode = Mode.IDLE
        self.plan: Optional[Plan] = None
        self.plan_t0 = 0.0
        self.plan_done = False
        self.hold = (0.0, 0.0)
        self._stop: Optional[_Stop] = None
        self.fault: Optional[SafetyFault] = None
        self.fault_cycle: Optional[int] = None
        self.last: Optional[Estimate] = None
        self.last_state: Optional[JointState] = None
        self.last_ref = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.cycle = 0
        self.last_compute_s = 0.0  # the last step without the HAL's read() and write()
        self.missed = 0
        self.peak_torque = 0.0
        self.saturated_cycles = 0
        self.tracking = TrackingStats()
        self.trace = Trace(trace_capacity) if trace_capacity else None
        self.listeners: list[Callable] = []  # called with (loop, now, js, est) every cycle
        # safety state
        self._stale = [0, 0, 0]
        self._sat_since: Optional[float] = None
        self._late_streak = 0
        self._prev_q: Optional[tuple] = None
        self._prev_now: Optional[float] = None
        self._path_phase = [False]
        tol = WORKSPACE_TOLERANCE_M  # the box is checked before motion; in motion allow this much
        self._xlo, self._xhi = lim.workspace_x_mm[0] * 1e-3 - tol, lim.workspace_x_mm[1] * 1e-3 + tol
        self._ylo, self._yhi = lim.workspace_y_mm[0] * 1e-3 - tol, lim.workspace_y_mm[1] * 1e-3 + tol
        self._jump = lim.encoder_jump_factor * lim.max_joint_velocity_rad_s

    # ================================================================ commands
    def enable(self, now: float) -> None:
        """Activate the drives at zero torque and hold the measured pose (no jump)."""
        if self.mode is Mode.FAULT:
            raise SafetyFault("fault_active", "reset the fault before enabling")
        self.hw.activate()
        self._sat_since = None
        self.mode = Mode.HOLD
        self.hold = (self.last.x, self.last.y) if self.last is not None else self.hold
        self._event(now, "info", f"enabled, holding ({self.hold[0] * 1e3:.2f}, {self.hold[1] * 1e3:.2f}) mm")

    def disable(self, now: float) -> None:
        if self.hw.state in (Lifecycle.ACTIVE, Lifecycle.FAULT):
            self.hw.deactivate()
        if self.mode is not Mode.FAULT:
            self.mode = Mode.IDLE
        self._event(now, "info", "drives disabled")

    def start_plan(self, plan: Plan, now: float) -> None:
        if self.mode not in (Mode.HOLD,):
            raise SafetyFault("not_enabled", f"cannot start a plan in mode {self.mode.name}")
        self.plan = plan
        self.plan_t0 = None  # the plan starts at the next cycle, whenever it comes (no jump after a pause)
        self.plan_done = False
        self._path_phase = [p.name.startswith("path") for p in plan.phases]
        self.mode = Mode.TRACK
        self._event(now, "info", f"tracking {plan.name}: {plan.duration:.3f} s, {len(plan.phases)} phases")

    def request_stop(self, now: float, why: str = "stop requested") -> None:
        """A ramped stop from the current reference to rest, then hold."""
        if self.mode not in (Mode.TRACK, Mode.HOLD):
            return
        x, y, vx, vy, _, _ = self.last_ref
        self._stop = _Stop(now, x, y, vx, vy, self.limits.stop_time_s)
        self.mode = Mode.STOPPING
        self._event(now, "warning", f"ramped stop: {why}")

    def reset_fault(self, now: float) -> None:
        if self.hw.state is Lifecycle.FAULT:
            self.hw.reset()
        self.fault = None
        self.fault_cycle = None
        self.mode = Mode.IDLE
        self._stale = [0, 0, 0]
        self._prev_q = None
        self._event(now, "info", "fault reset")

    # ================================================================ the cycle
    def step(self, now: float, lateness: float = 0.0, missed: int = 0) -> None:
        t_start = t_start0 = time.perf_counter()
        self.cycle += 1
        if missed:
            self.missed += missed
            self._late_streak += 1
        else:
            self._late_streak = 0
        dt = self.period if self._prev_now is None else max(now - self._prev_now, 1e-6)
        self._prev_now = now
        js = self.hw.read(now)
        t_read = time.perf_counter()
        self.last_state = js
        est = self.est.update(js.position, dt)
        self.last = est
        moving = self.mode in (Mode.HOLD, Mode.TRACK, Mode.STOPPING)
        reason = self._check_readings(js, est, dt) if self.mode is not Mode.FAULT else None
        out = None
        phase = -1
        if reason is None and moving:
            rx, ry, rvx, rvy, rax, ray, phase = self._reference(now)
            out = self.pd.compute(est, rx, ry, rvx, rvy)
            reason = self._check_control(now, out, rvx, rvy)
            if reason is None:
                t_w = time.perf_counter()
                self.hw.write(JointCommand(out.tau))
                t_start += time.perf_counter() - t_w  # the write is I/O, not compute
        if reason is not None:
            self._group_fault(now, *reason)
        truth = self.truth() if self.truth is not None else None
        if out is not None:
            m = max(abs(out.tau[0]), abs(out.tau[1]), abs(out.tau[2]))
            if m > self.peak_torque:
                self.peak_torque = m
            if out.saturated:
                self.saturated_cycles += 1
            if self.mode is Mode.TRACK and phase >= 0 and self._path_phase[phase]:
                tex = tey = None
                if truth is not None:
                    tex, tey = self.last_ref[0] - truth[1], self.last_ref[1] - truth[2]
                self.tracking.add(out.ex, out.ey, tex, tey)
                if self.trace is not None:
                    self.trace.add(now - self.plan_t0, out.ex, out.ey, tex if tex is not None else math.nan,
                                   tey if tey is not None else math.nan, phase, m)
        for fn in self.listeners:
            fn(self, now, js, est)
        compute = time.perf_counter() - t_read - (t_start - t_start0)  # estimator, reference, control, checks
        self.last_compute_s = compute
        if self.recorder is not None:
            self._record(now, js, est, out, phase, truth, lateness, compute)

    def _reference(self, now):
        if self.mode is Mode.TRACK:
            if self.plan_t0 is None:
                self.plan_t0 = now
            t = now - self.plan_t0
            r = self.plan.sample(t)
            ref = (r.x, r.y, r.vx, r.vy, r.ax, r.ay)
            phase = r.phase
            if t >= self.plan.duration:
                self.plan_done = True
                self.hold = (r.x, r.y)
                self.mode = Mode.HOLD
                self._event(now, "info", f"plan {self.plan.name} finished")
        elif self.mode is Mode.STOPPING:
            x, y, vx, vy, ax, ay, done = self._stop.sample(now)
            ref = (x, y, vx, vy, ax, ay)
            phase = -1
            if done:
                self.hold = (x, y)
                self.mode = Mode.HOLD
                self._event(now, "info", f"stopped at ({x * 1e3:.2f}, {y * 1e3:.2f}) mm")
        else:
            ref = (self.hold[0], self.hold[1], 0.0, 0.0, 0.0, 0.0)
            phase = -1
        self.last_ref = ref
        return ref + (phase,)

    # ================================================================ safety
    def _check_readings(self, js: JointState, est: Estimate, dt: float):
        for ev in js.events:
            if ev.kind is HalEventKind.DRIVE_FAULT:
                return "drive_fault", f"node {ev.node}: 0x{ev.code:04X} {ev.message}"
            if ev.kind is HalEventKind.HEARTBEAT_LOST:
                return "heartbeat_lost", f"node {ev.node}: {ev.message}"
            if ev.kind is HalEventKind.BUS_ERROR:
                if "warning" in ev.message:
                    self._event(js.t, "warning", f"CAN {ev.message}")
                    continue
                return "bus_error", f"CAN {ev.message}"
        lim = self.limits
        torque_on = self.mode in (Mode.HOLD, Mode.TRACK, Mode.STOPPING)
        for i in range(3):
            if js.fresh[i]:
                self._stale[i] = 0
            else:
                self._stale[i] += 1
                if self._stale[i] >= self.profile.bus.stale_cycles_fault:
                    if torque_on:
                        return "stale_tpdo", f"drive {i + 1}: no TPDO for {self._stale[i]} cycles"
                    self._event(js.t, "warning", f"drive {i + 1}: no TPDO for {self._stale[i]} cycles (drives disabled)")
                    self._stale[i] = 0
        if self._late_streak >= lim.missed_cycle_streak:
            if torque_on:
                return "missed_cycles", f"{self._late_streak} late cycles in a row"
            self._event(js.t, "warning", f"{self._late_streak} late cycles in a row (drives disabled)")
            self._late_streak = 0
        prev = self._prev_q
        self._prev_q = js.position
        if prev is not None:
            bound = self._jump * dt
            for i in range(3):
                d = js.position[i] - prev[i]
                d -= 2 * math.pi * round(d / (2 * math.pi))
                if abs(d) > bound and js.fresh[i]:
                    return "encoder_jump", (f"joint {i + 1} moved {d:.4f} rad in {dt * 1e3:.2f} ms: faster than "
                                            f"{lim.encoder_jump_factor} x limits.max_joint_velocity_rad_s")
        if self.mode in (Mode.HOLD, Mode.TRACK, Mode.STOPPING):
            for i in range(3):
                st = cia402.decode_status(js.statusword[i])
                if st is not cia402.State.OPERATION_ENABLED and js.fresh[i]:
                    return "drive_disabled", f"drive {i + 1} left OPERATION ENABLED: {st.value}"
            if not (self._xlo <= est.x <= self._xhi and self._ylo <= est.y <= self._yhi) or not math.isfinite(est.x):
                return "workspace", f"O = ({est.x * 1e3:.1f}, {est.y * 1e3:.1f}) mm left the workspace"
            if est.margin < 0.5 * lim.min_singularity_margin:
                return "singularity", f"singularity margin {est.margin:.3f} below half of limits.min_singularity_margin"
        return None

    def _check_control(self, now, out, rvx, rvy):
        lim = self.limits
        e = math.hypot(out.ex, out.ey)
        bound = 1e-3 * (lim.following_error_mm + lim.following_error_per_m_s_mm * math.hypot(rvx, rvy))
        if e > bound:
            return "following_error", f"{e * 1e3:.2f} mm, allowed {bound * 1e3:.2f} mm at this speed"
        if out.saturated:
            if self._sat_since is None:
                self._sat_since = now
            elif now - self._sat_since > lim.saturation_time_s:
                return "torque_saturation", f"torque saturated for {now - self._sat_since:.3f} s (limit {lim.saturation_time_s} s)"
        else:
            self._sat_since = None
        return None

    def _group_fault(self, now: float, reason: str, detail: str) -> None:
        """Quick-stop all three drives now; record and remember why."""
        self.hw.mark_fault(reason)
        self.mode = Mode.FAULT
        self.fault = SafetyFault(reason, detail)
        self.fault_cycle = self.cycle
        log.error("FAULT %s: %s", reason, detail)
        self._event(now, "error", f"FAULT {reason}: {detail}")

    def external_fault(self, now: float, reason: str, detail: str) -> None:
        if self.mode is not Mode.FAULT:
            self._group_fault(now, reason, detail)

    # ================================================================ recording
    def _event(self, now, level, message):
        if self.recorder is not None:
            self.recorder.event(now, level, message)

    def _record(self, now, js, est, out, phase, truth, lateness, compute):
        rec = self.recorder.record
        q, c, tq, sw, f = js.position, js.counts, js.torque, js.statusword, js.fresh
        rec("/joint_state", now, (q[0], q[1], q[2], est.qd[0], est.qd[1], est.qd[2], c[0], c[1], c[2],
                                  tq[0], tq[1], tq[2], sw[0], sw[1], sw[2], f[0] | f[1] << 1 | f[2] << 2))
        rec("/task_state", now, (est.x, est.y, est.vx, est.vy, est.margin))
        if out is not None:
            r = self.last_ref
            rec("/reference", now, (r[0], r[1], r[2], r[3], r[4], r[5], phase, int(self.mode)))
            rec("/command", now, (out.tau[0], out.tau[1], out.tau[2], out.fx, out.fy, out.ex, out.ey, out.scale,
                                  int(out.saturated)))
        rec("/loop", now, (self.cycle, lateness * 1e6, compute * 1e6, self.missed, self.recorder.dropped))
        if truth is not None:
            rec("/sim/truth", now, (truth[1], truth[2], truth[3], truth[4]))
