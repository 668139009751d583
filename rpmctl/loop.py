"""The fixed-rate control loop, the one owner of the cycle.

``step(now)`` = take requests -> read -> estimate -> follow the hardware's lifecycle ->
checks -> reference -> control -> write -> record.  Only the runner reads the clock; a
step never raises (a failure of any kind is the group fault reaction and a FAULT event).

Modes::

    IDLE --request_enable--> ENABLING --(HAL ACTIVE)--> HOLD <--> TRACK (submit(plan))
      ^                                                  |  \\--> STOPPING --> HOLD
      +---------------- DISABLING <--request_disable-----+  (a ramped stop first if moving)
    any --(a check fails, a HAL error, a stall)--> FAULT --request_reset--> RESETTING --> IDLE

IDLE: drives disabled, reading.  ENABLING / DISABLING / RESETTING: the HAL walks the
drives' CiA 402 state machines one transition per cycle (the controlword in the RPDO)
while SYNC and heartbeat keep going; the loop follows ``hw.state``.  HOLD holds the pose
measured in the cycle the drives became enabled.  FAULT: every drive quick-stopped; only
``request_reset`` leaves it.

Other threads use only :meth:`ControlLoop.submit`, :meth:`request_stop`, the other
``request_*`` calls and :meth:`snapshot`: requests are flags and a one-slot mailbox that the
loop takes at the start of its next cycle, without blocking.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from rpmctl_hal import cia402
from rpmctl_hal.base import Hardware
from rpmctl_hal.types import HalEventKind, JointCommand, JointState, Lifecycle, ZERO_COMMAND

from .config import RobotProfile
from .control import Estimate, Estimator, TaskPD
from .errors import SafetyFault
from .kinematics import Geometry
from .trajectory import Plan

log = logging.getLogger(__name__)
WORKSPACE_TOLERANCE_M = 0.01
EVENT_RATE_LIMIT_S = 1.0  # repeated warnings of one kind: at most one event per second
FRESH_CYCLES_TO_ENABLE = 2  # consecutive cycles with a TPDO from every drive before enabling


_state_of = cia402.state_of  # the HAL's memoised decode: one dict lookup per statusword per cycle


_STATE_NAMES: dict = {}  # statusword -> the CiA 402 state's name (snapshot(), from other threads)


def _state_name(sw: int) -> str:
    name = _STATE_NAMES.get(sw)
    if name is None:
        name = _STATE_NAMES[sw] = _state_of(sw).value
    return name


# the faults _check_control raises (on the computed command, after the reference is sampled):
# a live cycle that faulted so records no reference, which replay needs to recompute the check
CONTROL_CHECK_FAULTS = ("following_error", "torque_saturation")


class Mode(enum.IntEnum):
    # the first five values are recorded in logs (/reference.mode): never renumber them
    IDLE = 0
    HOLD = 1
    TRACK = 2
    STOPPING = 3
    FAULT = 4
    ENABLING = 5
    DISABLING = 6
    RESETTING = 7


MOVING = (Mode.HOLD, Mode.TRACK, Mode.STOPPING)  # the drives are enabled and the loop commands torque
TORQUE_MODES = MOVING + (Mode.ENABLING, Mode.DISABLING)  # the drives may produce torque
_TORQUE_STATES = (cia402.State.OPERATION_ENABLED, cia402.State.QUICK_STOP_ACTIVE, cia402.State.FAULT_REACTION_ACTIVE)
_MODE_NAME = {m: m.name for m in Mode}  # snapshot() per cycle: no enum property lookups
_IN_MODE = {m: f"the loop is in {m.name}" for m in Mode}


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
        self._kin = self.est.kin
        self.pd = TaskPD(c.kp_n_per_m, c.kv_n_s_per_m, c.torque_limit_nm)
        self.limits = lim
        self.recorder = recorder  # may be swapped between jobs from another thread: read once per cycle
        self.record_cycles = True  # False: the recorder gets the events only (replay keeps its own figures)
        self.last_out = None  # the last cycle's ControlOutput (None: no torque was computed)
        self._rec_seen = self._rec_many = None  # the recorder whose record_many was looked up
        self.truth = truth
        self.mode = Mode.IDLE
        self.plan: Optional[Plan] = None
        self.plan_t0: Optional[float] = 0.0
        self.plan_done = False
        self.plan_seq = 0  # the ticket of the plan that started last
        self.plan_done_seq = 0  # the ticket of the plan that finished last
        self.hold: Optional[tuple[float, float]] = None  # set from the measured pose when the drives enable
        self._stop: Optional[_Stop] = None
        self.stop_reason: Optional[str] = None  # why the last ramped stop was made
        self.fault: Optional[SafetyFault] = None
        self.fault_cycle: Optional[int] = None
        self.last: Optional[Estimate] = None
        self.last_state: Optional[JointState] = None
        self.last_closure: Optional[tuple[float, float, float]] = None  # m, per chain (closure_residuals)
        self.last_ref = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.cycle = 0
        self.last_compute_s = 0.0  # the last step without the HAL's read() and write()
        self.missed = 0
        self.max_gap_s = 0.0  # the longest time between two completed cycles while torque was possible
        self.hal_errors = 0  # HAL exceptions seen (the first one faults)
        self.bus_errors = 0  # error frames of severity "info" (counted, not faults)
        self.peak_torque = 0.0
        self.saturated_cycles = 0
        self.tracking = TrackingStats()
        self.trace = Trace(trace_capacity) if trace_capacity else None
        self.listeners: list[Callable] = []  # called with (loop, now, js, est) every cycle with a reading
        self.not_ready: Optional[str] = "no reading from the drives yet"  # why request_enable would refuse
        self.request_result: Optional[str] = None  # why the last request was refused at cycle time
        self.submission_result: Optional[tuple[int, bool, str]] = None  # (ticket, accepted, message)
        # requests from other threads: flags and a one-slot mailbox, taken at the next cycle
        self._req_enable = False
        self._req_disable = False
        self._req_reset = False
        self._req_stop: Optional[str] = None
        self._mailbox: deque = deque(maxlen=1)
        self._submit_lock = threading.Lock()  # between submitters only; the loop never takes it
        self._ticket = 0
        self._disable_after_stop = False
        self._driver = None  # a Runner registers itself: the blocking wrappers (enable(), ...) cycle through it
        self._waker: Optional[Callable[[], None]] = None  # set by a Runner: wakes it from an idle-rate sleep
        self._enable_after = -1  # a pending enable is taken only by a cycle after this one (pause_ended())
        self._snap: tuple = ()
        # safety state
        self._stale = [0, 0, 0]
        self._sw_enabled: tuple = ()  # statuswords that decoded to OPERATION ENABLED x3 (skip decoding them again)
        self._fresh_streak = 0
        self._sat_since: Optional[float] = None
        self._late_streak = 0
        self._prev_q: Optional[tuple] = None
        self._stale_dt = [0.0, 0.0, 0.0]  # each joint's time since its last fresh reading (to the last cycle)
        self._prev_sample: Optional[float] = None
        self._last_done: Optional[float] = None  # `now` of the last completed cycle
        self._read_failed: Optional[str] = None
        self._path_phase = [False]
        self._rate: dict = {}
        tol = WORKSPACE_TOLERANCE_M  # the box is checked before motion; in motion allow this much
        self._xlo, self._xhi = lim.workspace_x_mm[0] * 1e-3 - tol, lim.workspace_x_mm[1] * 1e-3 + tol
        self._ylo, self._yhi = lim.workspace_y_mm[0] * 1e-3 - tol, lim.workspace_y_mm[1] * 1e-3 + tol
        self._jump = lim.encoder_jump_factor * lim.max_joint_velocity_rad_s
        self._closure_tol = lim.closure_tolerance_mm * 1e-3
        self._max_stall = lim.max_stall_s
        self._publish(None)

    # ================================================================ requests (any thread)
    def request_enable(self, now: Optional[float] = None) -> None:
        """Enable the drives and hold the measured pose.

        Refused at once with ``SafetyFault("not_ready", why)`` unless the last cycle's
        estimate comes from fresh readings of all three drives, is recent, inside the
        workspace and passes the closure check; ``"fault_active"`` in FAULT.  Otherwise
        the next cycle starts the HAL's cycle-driven enable (ENABLING); HOLD follows when
        the HAL reports ACTIVE.  A no-op when already enabling or enabled.
        """
        mode = self.mode
        if mode is Mode.FAULT or mode is Mode.RESETTING:
            why = self.fault.detail if self.fault is not None else "the hardware is in fault"
            raise SafetyFault("fault_active", f"reset the fault before enabling ({why})")
        if mode in (Mode.ENABLING,) + MOVING:
            return
        if mode is Mode.DISABLING:
            raise SafetyFault("not_ready", "the drives are being disabled; enable again when the loop is IDLE")
        why = self._readiness(now)
        if why is not None:
            raise SafetyFault("not_ready", why)
        self.request_result = None
        self._req_disable = False
        self._req_enable = True
        self.wake()

    def request_disable(self, now: Optional[float] = None) -> None:
        """Disable the drives: a ramped stop first if moving, then the HAL's cycle-driven disable."""
        self._req_enable = False
        self._req_disable = True
        self.wake()

    def request_reset(self, now: Optional[float] = None) -> None:
        """Leave FAULT: the HAL's fault reset (rising edge of bit 7), then IDLE."""
        self._req_reset = True
        self.wake()

    def request_stop(self, why="stop requested", *legacy) -> None:
        """A ramped stop from the current reference to rest, then HOLD (thread safe).

        ``request_stop(now, why)`` (the old signature) is accepted while callers migrate.
        """
        if isinstance(why, (int, float)) and not isinstance(why, bool):
            why = legacy[0] if legacy else "stop requested"
        self._req_stop = str(why)
        self.wake()

    def submit(self, plan: Plan) -> int:
        """Hand the loop a ready plan (thread safe, one slot, never blocks the loop).

        Returns a ticket.  The loop takes it at its next cycle: it starts if the loop is in
        HOLD, otherwise it is rejected; ``submission_result`` = (ticket, accepted, message)
        and :meth:`snapshot` (``plan_seq``, ``plan_done_seq``, ``submission``) tell which.
        Raises ``SafetyFault("busy")`` when a plan is already waiting, ``"not_holding"``
        when the loop is not in HOLD now.
        """
        with self._submit_lock:
            if self._mailbox:
                raise SafetyFault("busy", "a plan is already waiting to start")
            if self.mode is not Mode.HOLD:
                raise SafetyFault("not_holding", f"a plan starts only in HOLD; the loop is in {self.mode.name}")
            self._ticket += 1
            ticket = self._ticket
            self._mailbox.append((ticket, plan))
        self.wake()
        return ticket

    def pause_ended(self) -> None:
        """The loop's thread did blocking work between two cycles (the runner's idle-rate restore,
        SDOs for up to a few hundred ms): the last reading is that old, so a pending enable waits
        for the next cycle's fresh one (taken a cycle later, not refused as 'not cycling').  Loop
        thread."""
        self._enable_after = self.cycle + 1

    def wake(self) -> None:
        """Any thread: a runner sleeping through an idle-rate period runs its next cycle now (after
        a request, or for work handed to a listener, e.g. a call posted for the loop's thread).
        Harmless otherwise."""
        w = self._waker
        if w is not None:
            w()

    def snapshot(self) -> dict:
        """A small dict for other threads: the state at the end of the last cycle (consistent:
        the loop publishes one immutable tuple per cycle; the dict is built here, by the caller)."""
        (mode, now, cycle, missed, est, clo, f, not_ready, plan_seq, plan_done_seq, sub, stop, request, sw,
         hw_state, max_gap) = self._snap
        dec = _state_name
        return {
            "mode": _MODE_NAME[mode],
            "now": now,
            "cycle": cycle,
            "missed": missed,
            "pose_m": None if est is None else (est.x, est.y),
            "closure_mm": None if clo is None else min(clo) * 1e3,
            "fault": None if f is None else {"reason": f.reason, "detail": f.detail},
            "ready": mode is Mode.IDLE and not_ready is None,
            "not_ready": not_ready if mode is Mode.IDLE else _IN_MODE[mode],
            "plan_seq": plan_seq,
            "plan_done_seq": plan_done_seq,
            "submission": None if sub is None or sub[1] else sub[2],
            "submission_seq": None if sub is None else sub[0],
            "stop": stop,
            "request": request,
            "drives": None if sw is None else (dec(sw[0]), dec(sw[1]), dec(sw[2])),
            "hardware": hw_state._value_,  # (= .value, without the enum property's Python code)
            "max_gap_s": max_gap,
        }

    def reset_stats(self) -> None:
        """Start a job's statistics afresh (tracking errors, peak torque, saturation, longest gap);
        call on the loop's thread (a listener) or while it does not cycle."""
        self.tracking = TrackingStats()
        self.peak_torque = 0.0
        self.saturated_cycles = 0
        self.max_gap_s = 0.0

    @property
    def enable_pending(self) -> bool:
        """An accepted request_enable that the loop has not taken yet."""
        return self._req_enable

    @property
    def ready(self) -> bool:
        return self.not_ready is None and self.mode is Mode.IDLE

    def torque_possible(self) -> bool:
        """Whether any drive may be producing torque (mode, or the last statuswords)."""
        if self.mode in TORQUE_MODES:
            return True
        js = self.last_state
        if js is None:
            return False
        dec = _state_of
        sw = js.statusword
        return dec(sw[0]) in _TORQUE_STATES or dec(sw[1]) in _TORQUE_STATES or dec(sw[2]) in _TORQUE_STATES

    def quiescent(self) -> bool:
        """Nothing can move and nothing is asked (the runner's idle rate): IDLE, the hardware
        INACTIVE, no request or plan waiting, the last reading fresh from all three drives and
        none of them in a state that may produce torque.  Loop thread."""
        if self.mode is not Mode.IDLE or self._req_enable or self._req_reset or self._req_disable \
                or self._req_stop is not None or self._mailbox:
            return False
        js = self.last_state
        if js is None or not (js.fresh[0] and js.fresh[1] and js.fresh[2]) or self._read_failed is not None:
            return False
        return self.hw.state is Lifecycle.INACTIVE and not self.torque_possible()

    def event(self, now: float, level: str, message: str) -> None:
        """An event in the log (the runner's injected faults, the job's notes)."""
        self._event(now, level, message)

    # ================================================================ blocking wrappers
    # For callers between runs, on the loop's own thread (jobs, tests): each posts the
    # request and cycles the loop through the Runner that registered itself until done.
    def _drive(self, until: Callable[[], bool], max_s: float) -> None:
        if self._driver is not None and not until():
            self._driver.run(until, max_s=max_s)

    def _transition_s(self) -> float:
        return 4.0 * float(self.hw._state_timeout_s()) + 1.0

    def enable(self, now: float) -> None:
        """request_enable, then cycle until HOLD; raises the fault if enabling failed."""
        self.request_enable(now)
        self._drive(lambda: self.mode in (Mode.HOLD, Mode.FAULT) or (self.mode is Mode.IDLE and not self._req_enable),
                    self._transition_s())
        if self.mode is Mode.FAULT and self.fault is not None:
            raise self.fault
        if self.mode is Mode.IDLE and self.request_result:
            raise SafetyFault("not_ready", self.request_result)

    def disable(self, now: float) -> None:
        """request_disable, then cycle until IDLE (or FAULT)."""
        if self.mode is Mode.IDLE:
            return
        if self.mode in (Mode.FAULT, Mode.RESETTING):  # the quick stop runs out; the state stays FAULT
            self._drive(lambda: not self.torque_possible(), self._transition_s())
            return
        self.request_disable(now)
        self._drive(lambda: self.mode in (Mode.IDLE, Mode.FAULT), self.limits.stop_time_s + self._transition_s())

    def start_plan(self, plan: Plan, now: float) -> None:
        """submit(plan) for callers on the loop thread; it starts at the next cycle."""
        try:
            self.submit(plan)
        except SafetyFault as err:
            raise SafetyFault("not_enabled", err.detail) from None
        self.plan_done = False
        self._stop = None

    def reset_fault(self, now: float) -> None:
        """request_reset, then cycle until IDLE."""
        self.request_reset(now)
        self._drive(lambda: self.mode is not Mode.RESETTING and not self._req_reset, self._transition_s())
        if self.mode is Mode.FAULT:
            raise self.fault or SafetyFault("reset_failed", "the fault reset did not complete")

    # ================================================================ the cycle
    def step(self, now: float, lateness: float = 0.0, missed: int = 0) -> None:
        """One cycle; never raises (a failure is the group fault reaction)."""
        try:
            self._step(now, lateness, missed)
        except Exception as err:  # a bug, or a hardware call that failed outside read/write
            log.exception("cycle %d failed", self.cycle)
            self._fault_from_exception(now, "the cycle", err, "internal_error")
            self._last_done = now
            self._publish(now)

    def _step(self, now: float, lateness: float, missed: int) -> None:
        t_start = t_start0 = time.perf_counter()
        self.cycle += 1
        rec = self.recorder
        torque = self.mode in TORQUE_MODES or self.torque_possible()
        if missed:
            self.missed += missed
            self._late_streak += 1
        else:
            self._late_streak = 0
        # a stall is measured in time, whether it came as one long cycle or many late ones
        if self._last_done is not None:
            gap = now - self._last_done
            if torque:
                if gap > self.max_gap_s:
                    self.max_gap_s = gap
                if gap > self._max_stall and self.mode is not Mode.FAULT:
                    self._group_fault(now, "stall", f"{gap:.3f} s since the last completed cycle "
                                      f"({missed} cycles missed; limits.max_stall_s = {self._max_stall:g} s)")
        if self._req_stop is not None or self._req_reset or self._req_disable or self._req_enable or self._mailbox:
            try:
                self._take_requests(now)
            except Exception as err:  # begin_enable() and friends
                self._fault_from_exception(now, "a lifecycle request", err)
        hw = self.hw
        try:
            js = hw.read(now)
        except Exception as err:
            self._read_failed = f"{type(err).__name__}: {err}"
            self.not_ready = f"the last read failed: {self._read_failed}"
            self._fault_from_exception(now, "read()", err)
            self._last_done = now
            self._publish(now)
            return
        self._read_failed = None
        t_read = time.perf_counter()
        self.last_state = js
        fresh = js.fresh
        if fresh[0] and fresh[1] and fresh[2]:
            self._fresh_streak += 1
        else:
            self._fresh_streak = 0
        st = js.sample_time  # when this cycle's SYNC went out: the encoders' sampling instant
        if st != st:  # NaN: a reading that does not say (a hand-made JointState)
            st = now
        prev = self._prev_sample
        dt = st - prev if prev is not None else self.period
        if not dt > 0.0:
            dt = self.period
        self._prev_sample = st
        q = js.position
        est = self.est.update(q, dt)
        self.last = est
        clo = self._kin.closure(q[0], q[1], q[2], est.x, est.y)
        self.last_closure = clo
        s = hw.state
        mode = self.mode
        # _follow_hw does nothing while moving with the hardware ACTIVE, nor in IDLE unless it faulted
        if not ((mode in MOVING and s is Lifecycle.ACTIVE) or (mode is Mode.IDLE and s is not Lifecycle.FAULT)):
            self._follow_hw(now, est)
            mode = self.mode
        # in FAULT and while the fault reset runs, the drives show FAULT by design: no checks
        reason = self._check_readings(js, est, dt, clo) if mode is not Mode.FAULT and mode is not Mode.RESETTING else None
        if mode is Mode.IDLE:
            self.not_ready = self._readiness(None)
        out = None
        phase = -1
        command = ZERO_COMMAND
        if reason is None and self.mode in MOVING:
            rx, ry, rvx, rvy, rax, ray, phase = self._reference(now)
            out = self.pd.compute(est, rx, ry, rvx, rvy)
            reason = self._check_control(now, out, rvx, rvy)
            if reason is None and self.mode in MOVING:  # (a stop that ends in a disable writes zero)
                command = JointCommand(out.tau)
        if reason is not None:
            self._group_fault(now, *reason)
            out = None
            command = ZERO_COMMAND
        t_w = time.perf_counter()
        try:
            hw.write(command)  # in every configured state: outside ACTIVE the HAL sends the transition's step
        except Exception as err:
            self._fault_from_exception(now, "write()", err)
        t_start += time.perf_counter() - t_w  # the write is I/O, not compute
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
        self.last_out = out
        if rec is not None and self.record_cycles:
            self._record(rec, now, js, est, out, phase, truth, lateness, compute)
        self._last_done = now
        self._publish(now)

    # ================================================================ requests and lifecycle
    def _take_requests(self, now: float) -> None:
        if self._req_stop is not None:
            why, self._req_stop = self._req_stop, None
            if self.mode in (Mode.TRACK, Mode.HOLD):
                self._begin_stop(now, why)
        if self._req_reset:
            self._req_reset = False
            if self.mode is Mode.FAULT:
                self._begin_reset(now)
        if self._req_disable:
            self._req_disable = False
            self._req_enable = False
            self._mailbox.clear()
            if self.mode in (Mode.TRACK, Mode.HOLD, Mode.STOPPING):
                self._disable_after_stop = True
                if self.mode is not Mode.STOPPING:
                    self._begin_stop(now, "disable")
            elif self.mode is Mode.ENABLING:
                self._begin_disable(now)
        if self._req_enable and not (self.mode is Mode.IDLE and (self.cycle <= self._enable_after
                                                                  or getattr(self.hw, "at_idle_rate", False))):
            # (at the idle rate the request stays pending: the runner restores the drives' SYNC
            # supervision first, leave_idle_rate(), and a cycle after that takes it; never in lockstep)
            self._req_enable = False
            if self.mode is Mode.IDLE:
                why = self._readiness(now)
                if why is not None:
                    self.request_result = why
                    self._event(now, "warning", f"enable refused: {why}")
                else:
                    self._begin_enable(now)
        if self._mailbox:
            ticket, plan = self._mailbox.popleft()
            if self.mode is Mode.HOLD and not self._disable_after_stop:
                self._start(now, ticket, plan)
            else:
                msg = f"plan {plan.name} rejected: the loop is in {self.mode.name}, not HOLD"
                self.submission_result = (ticket, False, msg)
                self._event(now, "warning", msg)

    def _begin_enable(self, now: float) -> None:
        self.request_result = None
        self._stale = [0, 0, 0]  # stale counting restarts at enable
        self._late_streak = 0
        self._sat_since = None
        self._stop = None
        self._disable_after_stop = False
        self.mode = Mode.ENABLING
        self._event(now, "info", "enabling the drives")
        self.hw.begin_enable()

    def _begin_disable(self, now: float) -> None:
        self._disable_after_stop = False
        self.mode = Mode.DISABLING
        self._event(now, "info", "disabling the drives")
        self.hw.begin_disable()

    def _begin_reset(self, now: float) -> None:
        self.mode = Mode.RESETTING
        self._event(now, "info", "fault reset")
        if self.hw.state is Lifecycle.FAULT:
            self.hw.begin_reset()

    def _begin_stop(self, now: float, why: str) -> None:
        x, y, vx, vy, _, _ = self.last_ref
        if self.mode is Mode.HOLD:
            x, y, vx, vy = self.hold[0], self.hold[1], 0.0, 0.0
        self._stop = _Stop(now, x, y, vx, vy, self.limits.stop_time_s)
        self.stop_reason = why
        self.mode = Mode.STOPPING
        self._event(now, "warning", f"ramped stop: {why}")

    def _start(self, now: float, ticket: int, plan: Plan) -> None:
        self.plan = plan
        self.plan_t0 = None  # the plan starts at this cycle's reference
        self.plan_done = False
        self.plan_seq = ticket
        self._stop = None
        self._path_phase = [p.is_path for p in plan.phases]
        self.mode = Mode.TRACK
        msg = f"tracking {plan.name}: {plan.duration:.3f} s, {len(plan.phases)} phases"
        self.submission_result = (ticket, True, msg)
        self._event(now, "info", msg)

    def _follow_hw(self, now: float, est: Estimate) -> None:
        """Follow the HAL's lifecycle: the transitions it completes by itself."""
        s = self.hw.state
        mode = self.mode
        if mode is Mode.ENABLING:
            if s is Lifecycle.ACTIVE:
                self.hold = (est.x, est.y)  # the measured pose of this very cycle: no jump
                self.last_ref = (est.x, est.y, 0.0, 0.0, 0.0, 0.0)
                self._stale = [0, 0, 0]
                self._sat_since = None
                self.mode = Mode.HOLD
                self._event(now, "info", f"enabled, holding ({est.x * 1e3:.2f}, {est.y * 1e3:.2f}) mm")
            elif s is Lifecycle.FAULT:
                self._group_fault(now, "enable_failed", self.hw.fault_reason or "the drives did not enable")
            elif s is Lifecycle.INACTIVE:
                self.mode = Mode.IDLE
                self._event(now, "warning", "enabling ended with the drives disabled")
        elif mode is Mode.DISABLING:
            if s is Lifecycle.INACTIVE:
                self.mode = Mode.IDLE
                self._prev_q = None
                self._stale_dt = [0.0, 0.0, 0.0]
                self._event(now, "info", "drives disabled")
            elif s is Lifecycle.FAULT:
                self._group_fault(now, "disable_failed", self.hw.fault_reason or "the drives did not disable")
        elif mode is Mode.RESETTING:
            if s is Lifecycle.INACTIVE:
                self.fault = None
                self.fault_cycle = None
                self.mode = Mode.IDLE
                self._stale = [0, 0, 0]
                self._prev_q = None
                self._stale_dt = [0.0, 0.0, 0.0]
                self._event(now, "info", "fault cleared")
            elif s is Lifecycle.FAULT:
                self.mode = Mode.FAULT
                self.request_result = f"fault reset failed: {self.hw.fault_reason or 'the drives stay in FAULT'}"
                self._event(now, "error", self.request_result)
        elif mode in MOVING:
            if s is not Lifecycle.ACTIVE:
                self._group_fault(now, "hardware_state", f"the hardware left active: {s.value}"
                                  + (f" ({self.hw.fault_reason})" if self.hw.fault_reason else ""))
        elif mode is Mode.IDLE and s is Lifecycle.FAULT:
            self._group_fault(now, "hardware_fault", self.hw.fault_reason or "the hardware reports a fault")

    def _readiness(self, now: Optional[float]) -> Optional[str]:
        """None when an enable may start now, else why not (the same test everywhere)."""
        js, est = self.last_state, self.last
        if self._read_failed is not None:
            return f"the last read failed: {self._read_failed}"
        if js is None or est is None:
            return "no reading from the drives yet"
        if self._fresh_streak < FRESH_CYCLES_TO_ENABLE:
            missing = [str(i + 1) for i in range(3) if not js.fresh[i]]
            return (f"no fresh reading from drive {', '.join(missing)} in the last cycle" if missing else
                    "waiting for fresh readings of all three drives")
        if now is not None and self._last_done is not None and now - self._last_done > self._max_stall:
            return f"the last reading is {now - self._last_done:.3f} s old: the loop is not cycling"
        if self.hw.state is not Lifecycle.INACTIVE:
            return f"the hardware is {self.hw.state.value}, not inactive"
        for i in range(3):
            st = _state_of(js.statusword[i])
            if st is cia402.State.FAULT or st is cia402.State.FAULT_REACTION_ACTIVE:
                return f"drive {i + 1} shows {st.value}: reset it first"
        c = self.last_closure
        if c is not None and not min(c) <= self._closure_tol:
            return "closure check failed: " + self._closure_text(est, c)
        if not (self._xlo <= est.x <= self._xhi and self._ylo <= est.y <= self._yhi) or not math.isfinite(est.x):
            return f"the measured pose O = ({est.x * 1e3:.1f}, {est.y * 1e3:.1f}) mm is outside the workspace"
        if est.margin < 0.5 * self.limits.min_singularity_margin:
            return f"the measured pose is near a singularity (margin {est.margin:.3f})"
        return None

    def _closure_text(self, est: Estimate, c) -> str:
        worst = min(c)
        worst_text = f"{worst * 1e3:.2f} mm" if math.isfinite(worst) else "more than any chain can reach"
        others = ("2 and 3", "1 and 3", "1 and 2")
        chains = "; ".join(f"chain {i + 1} misses the point of chains {others[i]} by {c[i] * 1e3:.2f} mm"
                           if math.isfinite(c[i]) else
                           f"chain {i + 1}: the circles of chains {others[i]} do not meet" for i in range(3))
        return (f"the three encoders disagree on the end-effector point by {worst_text} at "
                f"O = ({est.x * 1e3:.1f}, {est.y * 1e3:.1f}) mm (limits.closure_tolerance_mm = "
                f"{self._closure_tol * 1e3:g}): {chains}; check each joint's zero_offset_counts, gear_ratio "
                f"and direction in drives.yaml")

    # ================================================================ reference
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
                self.plan_done_seq = self.plan_seq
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
                if self._disable_after_stop:
                    self._begin_disable(now)
        else:
            ref = (self.hold[0], self.hold[1], 0.0, 0.0, 0.0, 0.0)
            phase = -1
        self.last_ref = ref
        return ref + (phase,)

    # ================================================================ safety
    def _rate_limited(self, key, now) -> bool:
        last = self._rate.get(key)
        if last is not None and now - last < EVENT_RATE_LIMIT_S:
            return True
        self._rate[key] = now
        return False

    def _check_readings(self, js: JointState, est: Estimate, dt: float, clo):
        for ev in js.events:  # (usually none)
            if ev.kind is HalEventKind.DRIVE_FAULT:
                return "drive_fault", f"node {ev.node}: 0x{ev.code:04X} {ev.message}"
            if ev.kind is HalEventKind.HEARTBEAT_LOST:
                return "heartbeat_lost", f"node {ev.node}: {ev.message}"
            if ev.kind is HalEventKind.DRIVE_WARNING:  # an EMCY without a fault: logged, the robot keeps going
                if not self._rate_limited(("drive_warning", ev.node, ev.code), js.t):
                    self._event(js.t, "warning", f"drive node {ev.node}: EMCY 0x{ev.code:04X} {ev.message} "
                                                 "(a warning: the drive did not fault)")
                continue
            if ev.kind is HalEventKind.BUS_ERROR:
                sev = ev.severity
                if sev == "fault":
                    return "bus_error", f"CAN {ev.message}"
                if sev == "warning":
                    if not self._rate_limited("bus_warning", js.t):
                        self._event(js.t, "warning", f"CAN {ev.message}")
                else:
                    self.bus_errors += 1
                    if not self._rate_limited("bus_info", js.t):
                        self._event(js.t, "info", f"CAN {ev.message} ({self.bus_errors} error frames so far)")
        lim = self.limits
        mode = self.mode
        torque_on = mode in TORQUE_MODES
        fresh = js.fresh
        stale = self._stale
        # each joint's time since its last fresh reading, up to the previous cycle: a joint whose
        # TPDOs were lost moved over all that time when its next one arrives (the jump check's span)
        sdt = self._stale_dt
        span = None
        if fresh[0] and fresh[1] and fresh[2]:  # the common cycle: what the loop below does then
            if sdt[0] or sdt[1] or sdt[2]:
                span = (sdt[0] + dt, sdt[1] + dt, sdt[2] + dt)
                sdt[0] = sdt[1] = sdt[2] = 0.0
            stale[0] = stale[1] = stale[2] = 0
        else:
            span = (sdt[0] + dt, sdt[1] + dt, sdt[2] + dt)
            pq = self._prev_q
            q = js.position
            for i in range(3):
                if fresh[i]:
                    stale[i] = 0
                    sdt[i] = 0.0
                else:
                    # a value that changed is a late TPDO (of the previous cycle, stored after read() stopped
                    # waiting): the span restarts from it
                    sdt[i] = dt if pq is not None and q[i] != pq[i] else sdt[i] + dt
                    stale[i] += 1
                    if stale[i] >= self.profile.bus.stale_cycles_fault:
                        if torque_on:
                            return "stale_tpdo", f"drive {i + 1}: no TPDO for {stale[i]} cycles"
                        if not self._rate_limited(("stale", i), js.t):
                            self._event(js.t, "warning", f"drive {i + 1}: no TPDO for {stale[i]} cycles (drives disabled)")
                        stale[i] = 0
        if self._late_streak >= lim.missed_cycle_streak:
            if torque_on:
                return "missed_cycles", f"{self._late_streak} late cycles in a row"
            self._event(js.t, "warning", f"{self._late_streak} late cycles in a row (drives disabled)")
            self._late_streak = 0
        prev = self._prev_q
        q = self._prev_q = js.position
        if prev is not None:
            # over at least one period: two SYNCs that went out close together (a late cycle, then one
            # on the grid) may be sampled a whole period apart by drives that sample on receipt; a joint
            # back after lost TPDOs over the whole time since its last fresh reading
            period = self.period
            bound = self._jump * (dt if dt > period else period)
            # the common case first: every joint within the bound, no wrap to take out (what the
            # loop's first test finds for each joint)
            if not (bound < math.pi and -bound <= q[0] - prev[0] <= bound and -bound <= q[1] - prev[1] <= bound
                    and -bound <= q[2] - prev[2] <= bound):
                for i in range(3):
                    d = q[i] - prev[i]
                    over = dt
                    b = bound
                    if span is not None and span[i] > dt:
                        over = span[i]
                        b = self._jump * (over if over > period else period)
                    if -b <= d <= b and b < math.pi:
                        continue
                    d -= 2 * math.pi * round(d / (2 * math.pi))
                    if abs(d) > b and fresh[i]:
                        return "encoder_jump", (f"joint {i + 1} moved {d:.4f} rad in {over * 1e3:.2f} ms: faster than "
                                                f"{lim.encoder_jump_factor} x limits.max_joint_velocity_rad_s")
        # only on readings of all three drives from this cycle: a missed TPDO leaves one joint a cycle
        # behind the others while moving (the stale count above watches the missing drive)
        if torque_on and fresh[0] and fresh[1] and fresh[2] and not min(clo) <= self._closure_tol:
            return "closure", self._closure_text(est, clo)
        if mode in MOVING:
            sw = js.statusword
            if sw != self._sw_enabled:  # else: the same words as a cycle that passed this test
                for i in range(3):
                    st = _state_of(sw[i])
                    if st is not cia402.State.OPERATION_ENABLED and fresh[i]:
                        return "drive_disabled", f"drive {i + 1} left OPERATION ENABLED: {st.value}"
                if _state_of(sw[0]) is _state_of(sw[1]) is _state_of(sw[2]) is cia402.State.OPERATION_ENABLED:
                    self._sw_enabled = sw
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
        """Quick-stop all three drives now (every path the HAL has); record and remember why."""
        try:
            self.hw.mark_fault(f"{reason}: {detail}")
        except Exception as err:  # mark_fault must not raise; if it does, the fault stands anyway
            log.error("mark_fault raised: %s", err)
            detail += f" (and the fault reaction raised {type(err).__name__}: {err})"
        self.mode = Mode.FAULT
        self._stop = None
        self._disable_after_stop = False
        self._mailbox.clear()
        self.fault = SafetyFault(reason, detail)
        self.fault_cycle = self.cycle
        log.error("FAULT %s: %s", reason, detail)
        self._event(now, "error", f"FAULT {reason}: {detail}")

    def _fault_from_exception(self, now: float, where: str, err: BaseException, reason: str = "hal_error") -> None:
        self.hal_errors += 1
        text = f"{where} raised {type(err).__name__}: {err}"
        if self.mode is not Mode.FAULT:
            self._group_fault(now, reason, text)
        elif self.hal_errors <= 3 or not self._rate_limited("hal_error", now):
            self._event(now, "error", f"in FAULT: {text} ({self.hal_errors} HAL errors)")

    def take_up_after_gap(self, qd=None) -> None:
        """The next cycle follows cycles this loop did not see (replay across a gap in a log,
        the live loop having cycled through them): no stall is measured across the gap, and
        with ``qd`` (the live estimator's rates at that next cycle) the estimator takes up from
        them instead of filtering across the gap (Estimator.resume)."""
        self._last_done = None
        if qd is not None:
            self.est.resume(qd)

    def external_fault(self, now: float, reason: str, detail: str) -> None:
        """A fault from outside the cycle (estop), on the loop's thread."""
        if self.mode is not Mode.FAULT:
            self._group_fault(now, reason, detail)

    def _publish(self, now) -> None:
        """One immutable tuple per cycle (an atomic reference swap); snapshot() builds the dict."""
        js = self.last_state
        self._snap = (self.mode, now, self.cycle, self.missed, self.last, self.last_closure, self.fault,
                      self.not_ready, self.plan_seq, self.plan_done_seq, self.submission_result, self.stop_reason,
                      self.request_result, None if js is None else js.statusword, self.hw.state, self.max_gap_s)

    # ================================================================ recording
    def _event(self, now, level, message):
        if self.recorder is not None:
            self.recorder.event(now, level, message)

    def _record(self, recorder, now, js, est, out, phase, truth, lateness, compute):
        q, c, tq, sw, f, qd = js.position, js.counts, js.torque, js.statusword, js.fresh, est.qd
        joint = ("/joint_state", (q[0], q[1], q[2], qd[0], qd[1], qd[2], c[0], c[1], c[2],
                                  tq[0], tq[1], tq[2], sw[0], sw[1], sw[2], f[0] | f[1] << 1 | f[2] << 2,
                                  js.sample_time))
        task = ("/task_state", (est.x, est.y, est.vx, est.vy, est.margin))
        # (the drop count as before this cycle's records: the same unless the queue overflows now)
        loop = ("/loop", (self.cycle, lateness * 1e6, compute * 1e6, self.missed, recorder.dropped))
        if out is not None:
            r, tau = self.last_ref, out.tau
            items = (joint, task, ("/reference", (r[0], r[1], r[2], r[3], r[4], r[5], phase, int(self.mode))),
                     ("/command", (tau[0], tau[1], tau[2], out.fx, out.fy, out.ex, out.ey, out.scale,
                                   int(out.saturated))), loop)
        else:
            items = (joint, task, loop)
        if truth is not None:
            items += (("/sim/truth", (truth[1], truth[2], truth[3], truth[4])),)
        if recorder is not self._rec_seen:  # a recorder swapped in between jobs: look its methods up once
            self._rec_seen = recorder
            self._rec_many = getattr(recorder, "record_many", None)
        many = self._rec_many
        if many is not None:
            many(now, items)  # one append: the same records as record() of each, in this order
        else:
            rec = recorder.record
            for topic, values in items:
                rec(topic, now, values)
