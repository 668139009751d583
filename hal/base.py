"""The one swap point: a Hardware ABC with a lifecycle, public wrappers and private hooks.

    UNCONFIGURED --configure()--> INACTIVE --begin_enable()--> ENABLING --(confirmed)--> ACTIVE
                                     ^  <--(confirmed)-- DISABLING <--begin_disable()----+
                                     +--(confirmed)-- RESETTING <--begin_reset()-- FAULT  (on any fault)
    shutdown() from any state --> FINALIZED (safe to call twice)

Transitions are driven by the cycle: every cycle the loop calls ``read(now)`` then
``write(command)``.  ``read()`` sends SYNC (and the master heartbeat when due) and
collects the drives' feedback; ``write()`` sends the command.  In ACTIVE the command's
torques go out; in every other configured state the torque must be zero and the backend
puts into the command the next step toward the target of the current transition.  When
the drives confirm the target, ``read()`` moves the lifecycle on; a transition that does
not complete within the backend's state timeout faults (``fault_reason`` says why).

``activate()``, ``deactivate()`` and ``reset()`` are blocking conveniences for code without
a loop (tests, shutdown): they run the cycles themselves at the configured period.
Backends are picked by name from :data:`BACKENDS` and imported lazily.
"""

from __future__ import annotations

import abc
import importlib
import logging
import math
import threading
import time
from typing import Any, Optional, Union

from .errors import HalConfigError, HalError, HalOperationError, HalTimeoutError, LifecycleError
from .types import ZERO_COMMAND, JointCommand, JointState, Lifecycle

log = logging.getLogger(__name__)


def mid_period_delay(now: float, anchor: float, period: float, at_least: float) -> float:
    """Seconds from ``now`` to the first middle of a period of the grid ``anchor + k * period``
    that is at least ``at_least`` ahead (so at most a period more): where a thread that polls
    beside a cyclic one keeps out of its cycle's work (the master's loop, the simulated
    drives' SYNC handling)."""
    k = math.ceil((now + at_least - anchor) / period - 0.5)
    return max(at_least, anchor + (k + 0.5) * period - now)


# backend name -> (module, class)
BACKENDS: dict[str, tuple[str, str]] = {
    "canopen": ("rpmctl_hal.canopen.hardware", "CanopenHardware"),
    "replay": ("rpmctl_hal.replay", "ReplayHardware"),  # recorded joint states, for replay
}

L = Lifecycle
CONFIGURED = frozenset({L.INACTIVE, L.ENABLING, L.ACTIVE, L.DISABLING, L.RESETTING, L.FAULT})
# transitional state -> the state it ends in when the drives confirm
TRANSITION_TARGET = {L.ENABLING: L.ACTIVE, L.DISABLING: L.INACTIVE, L.RESETTING: L.INACTIVE}


def create(backend: str, **kwargs: Any) -> "Hardware":
    """Build a backend by name; the module is imported only now."""
    try:
        module_name, class_name = BACKENDS[backend]
    except KeyError:
        raise HalConfigError(f"unknown hardware backend {backend!r}; known: {', '.join(sorted(BACKENDS))}") from None
    cls = getattr(importlib.import_module(module_name), class_name)
    return cls(**kwargs)


class Hardware(abc.ABC):
    """Three actuated joints behind a lifecycle."""

    def __init__(self) -> None:
        self._state = L.UNCONFIGURED
        self._lock = threading.RLock()
        self.fault_reason: Optional[str] = None
        self._transition_t0: Optional[float] = None
        self._last_now: Optional[float] = None
        self._last_mono: Optional[float] = None  # time.monotonic() at the last read()

    # ---------------------------------------------------------------- lifecycle
    @property
    def state(self) -> Lifecycle:
        return self._state

    def configure(self) -> None:
        """Bring up communication and configure the drives; no torque."""
        with self._lock:
            self._require(L.UNCONFIGURED, "configure")
            try:
                self._configure()
            except BaseException:
                self._safe_cleanup()
                raise
            self._state = L.INACTIVE

    # non-blocking transitions: the cycle does the work
    def begin_enable(self) -> None:
        """INACTIVE -> ENABLING; the next cycles walk every drive to OPERATION ENABLED."""
        with self._lock:
            self._require(L.INACTIVE, "begin_enable")
            self._enter(L.ENABLING)

    def begin_disable(self) -> None:
        """ACTIVE or ENABLING -> DISABLING; the next cycles walk every drive to SWITCH ON DISABLED."""
        with self._lock:
            self._require((L.ACTIVE, L.ENABLING), "begin_disable")
            self._enter(L.DISABLING)

    def begin_reset(self) -> None:
        """FAULT -> RESETTING: fault reset (rising edge of bit 7) until every drive is SWITCH ON DISABLED."""
        with self._lock:
            self._require(L.FAULT, "begin_reset")
            self._enter(L.RESETTING)

    def _enter(self, state: Lifecycle) -> None:
        self._state = state
        self._transition_t0 = None  # set by the first read() of the transition, on the loop's clock
        self._on_transition(state)

    # blocking conveniences: they cycle themselves
    def activate(self) -> None:
        """Enable the drives at zero torque (cycling until they confirm); then write() takes torques."""
        with self._lock:
            self._require(L.INACTIVE, "activate")
            self.begin_enable()
            self._run_transition("activate")

    def deactivate(self) -> None:
        """Zero torque and disable the drives (cycling until they confirm), back to INACTIVE.
        In FAULT: cycle (quick stop) until no drive is enabled; the state stays FAULT."""
        with self._lock:
            if self._state is L.INACTIVE:
                return
            self._require((L.ACTIVE, L.ENABLING, L.DISABLING, L.FAULT), "deactivate")
            if self._state is L.FAULT:
                self._cycle_until(lambda: not self._any_enabled(), self._state_timeout_s(), "deactivate")
                return
            if self._state is not L.DISABLING:
                self.begin_disable()
            self._run_transition("deactivate")

    def reset(self) -> None:
        """Clear a FAULT: fault reset on the drives (rising edge of bit 7), to INACTIVE."""
        with self._lock:
            self._require((L.FAULT, L.RESETTING), "reset")
            if self._state is L.FAULT:
                self.begin_reset()
            self._run_transition("reset")

    def _run_transition(self, what: str) -> None:
        start = self._state
        target = TRANSITION_TARGET[start]
        try:
            self._cycle_until(lambda: self._state not in TRANSITION_TARGET, 4 * self._transition_timeout_s(start) + 1.0,
                              what)
        except HalOperationError as err:  # the bus failed mid-transition: the group fault reaction
            self.mark_fault(f"{what}: {err}")
            raise
        if self._state is target:
            return
        if self._state is L.FAULT:
            raise HalOperationError(f"{what}: {self.fault_reason}")
        raise HalTimeoutError(f"{what}: still {self._state.value}")

    def _cycle_until(self, done, limit_s: float, what: str) -> None:
        """Run read()+write() at the configured period until ``done()``; in lockstep on a
        clock continued from the loop's last ``now``, in real time on time.monotonic()."""
        period, lockstep = self._cycle_period()
        now = self._last_now if self._last_now is not None else 0.0
        # real time: continue the loop's clock (whatever its origin) by the wall time elapsed
        offset = (now - self._last_mono) if self._last_mono is not None else 0.0
        if not lockstep:
            now = time.monotonic() + offset
        t_end = now + limit_s
        wall_end = time.monotonic() + limit_s + 2.0  # a guard whatever the clock
        while not done():
            if lockstep:
                now = now + period
            else:
                now = time.monotonic() + offset
            if now > t_end or time.monotonic() > wall_end:
                return
            self.read(now)
            self.write(ZERO_COMMAND)
            if not lockstep:
                time.sleep(max(0.0, now - offset + period - time.monotonic()))

    def shutdown(self) -> None:
        """Stop everything and release the bus; safe to call twice, from any state.

        The safe order: disable every drive and confirm it by statusword first; only when
        every drive is confirmed off does the backend remove its supervision (e.g. the
        heartbeat consumers).  When confirmation fails, supervision stays on (the drives
        stop by their own reaction once the master falls silent) and that is logged."""
        with self._lock:
            if self._state is L.FINALIZED:
                return
            confirmed = True
            try:
                if self._state in CONFIGURED:
                    try:
                        confirmed = self._disable_for_shutdown()
                    except Exception as err:  # never let the goodbye raise
                        confirmed = False
                        log.error("disabling the drives during shutdown failed: %s", err)
                    if not confirmed:
                        log.error("SHUTDOWN: the drives did not confirm SWITCH ON DISABLED or FAULT; "
                                  "their supervision (heartbeat consumer) is left ON so that they stop by themselves")
                self._shutdown(confirmed)
            finally:
                self._state = L.FINALIZED

    def mark_fault(self, reason: str) -> None:
        """The group fault reaction, through every path still available; never raises.

        The state becomes FAULT whatever happens; the backend stops the drives (quick stop
        by the cyclic frames, else by SDO, else by NMT)."""
        try:
            with self._lock:
                if self._state in (L.UNCONFIGURED, L.FINALIZED):
                    return
                if self._state is not L.FAULT or self.fault_reason is None:
                    self.fault_reason = reason
                self._state = L.FAULT
                self._transition_t0 = None
                try:
                    self._fault_reaction(reason)
                except Exception as err:  # the reaction is best effort by every path; never raise
                    log.error("fault reaction (%s) failed: %s", reason, err)
        except Exception as err:  # pragma: no cover - e.g. a broken lock
            log.error("mark_fault(%s) failed: %s", reason, err)

    # ---------------------------------------------------------------- cyclic
    def read(self, now: float) -> JointState:
        """This cycle's joint state; ``now`` is the loop's clock (s).  Moves the lifecycle
        on when the drives confirm the target of the current transition."""
        # identity tests first: the states are Enums, whose hash (for the frozenset and the
        # dict) is Python code; the outcome is the same as the membership tests
        st = self._state
        if st is not L.ACTIVE and st is not L.INACTIVE and st not in CONFIGURED:
            raise LifecycleError(f"read() in state {st.value}; configure() first")
        self._last_now = now
        self._last_mono = time.monotonic()
        js = self._read(now)
        st = self._state
        if st is L.ACTIVE or st is L.INACTIVE:
            return js
        if st in TRANSITION_TARGET:
            self._progress(st, now)
        elif st is L.FAULT:
            self._fault_watch(now)
        return js

    def _progress(self, st: Lifecycle, now: float) -> None:
        if self._transition_t0 is None:
            self._transition_t0 = now
        verdict = self._transition_check(st)
        if verdict is True:
            with self._lock:
                if self._state is st:
                    self._state = TRANSITION_TARGET[st]
                    self._transition_t0 = None
                    self._on_transition(self._state)
        elif isinstance(verdict, str):
            self.mark_fault(f"{st.value}: {verdict}")
        elif now - self._transition_t0 > self._transition_timeout_s(st):
            self.mark_fault(f"{st.value} did not complete within {self._transition_timeout_s(st):g} s: "
                            f"{self._transition_detail(st)}")

    def write(self, command: JointCommand) -> None:
        """Joint torques for the next cycle.  Non-zero torques only in ACTIVE; in the other
        configured states the command must be zero (the backend sends the transition's
        next step, or DISABLE VOLTAGE in INACTIVE, QUICK STOP in FAULT)."""
        st = self._state
        if st is L.ACTIVE:
            self._write(command)
            return
        if st not in CONFIGURED:
            raise LifecycleError(f"write() in state {st.value}; configure() first")
        t = command.torque
        if t[0] != 0.0 or t[1] != 0.0 or t[2] != 0.0:  # NaN is non-zero too
            raise LifecycleError(f"write() of a non-zero torque {tuple(t)} in state {st.value}; "
                                 "torque is only allowed in active")
        self._write_idle(st)

    # ---------------------------------------------------------------- helpers
    def _require(self, allowed: Union[Lifecycle, tuple], what: str) -> None:
        allowed = allowed if isinstance(allowed, tuple) else (allowed,)
        if self._state not in allowed:
            raise LifecycleError(
                f"{what}() in state {self._state.value}; allowed in {', '.join(s.value for s in allowed)}"
            )

    def _safe_cleanup(self) -> None:
        try:
            self._shutdown(True)
        except Exception as err:  # the original error matters more
            log.debug("cleanup after failed configure: %s", err)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.shutdown()

    # ---------------------------------------------------------------- hooks
    @abc.abstractmethod
    def _configure(self) -> None: ...

    @abc.abstractmethod
    def _shutdown(self, confirmed_off: bool) -> None:
        """Release everything; remove the drives' supervision only when ``confirmed_off``."""

    @abc.abstractmethod
    def _read(self, now: float) -> JointState: ...

    @abc.abstractmethod
    def _write(self, command: JointCommand) -> None:
        """ACTIVE: the torques with ENABLE OPERATION."""

    def _write_idle(self, state: Lifecycle) -> None:
        """Any configured state but ACTIVE: zero torque and the controlword for ``state``."""

    def _transition_check(self, state: Lifecycle):
        """True when every drive confirms the target of ``state``; a string (the reason)
        when the transition cannot complete; None while pending."""
        return True

    def _transition_detail(self, state: Lifecycle) -> str:
        return "the drives did not confirm"

    def _on_transition(self, state: Lifecycle) -> None:
        """Called on entering a state by a transition (begin_* or a confirmation)."""

    def _fault_reaction(self, reason: str) -> None:
        """Stop every drive now, by every path still available (must not block long)."""

    def _fault_watch(self, now: float) -> None:
        """Each read() in FAULT: escalate when a drive does not confirm the stop."""

    def _any_enabled(self) -> bool:
        return False

    def _disable_for_shutdown(self) -> bool:
        """Disable every drive and confirm it; True when confirmed."""
        return True

    def _cycle_period(self) -> tuple[float, bool]:
        """(period in s, lockstep) for the blocking conveniences."""
        return 1e-3, True

    def _state_timeout_s(self) -> float:
        return 0.5

    def _transition_timeout_s(self, state: Lifecycle) -> float:
        """How long ``state`` (ENABLING, DISABLING, RESETTING) may take before it faults."""
        return self._state_timeout_s()

    # optional information for commissioning
    def describe(self) -> list[dict]:
        return []

    def drives_report(self) -> list[dict]:
        return []

    def commissioning_report(self) -> list[dict]:
        return []

    def keepalive_between_runs(self, enabled: bool = True) -> None:
        """Optionally keep the drives' heartbeat consumers fed while INACTIVE (no loop)."""

    # the idle rate (every drive disabled, nothing requested: the runner may cycle slowly)
    def max_idle_period_s(self) -> Optional[float]:
        """The longest cycle period the drives tolerate while disabled; None: no idle rate."""
        return None

    def enter_idle_rate(self) -> bool:
        """Blocking, between cycles, INACTIVE: prepare the drives for cycles at the idle rate
        (e.g. stop their SYNC supervision); True when the loop may slow down."""
        return False

    def leave_idle_rate(self) -> None:
        """Blocking, between cycles: back to what the full rate needs (before any enable).
        Raises HalOperationError when the drives could not be restored."""


__all__ = ["Hardware", "create", "BACKENDS", "HalError", "CONFIGURED", "TRANSITION_TARGET"]
