"""The one swap point: a Hardware ABC with a lifecycle, public wrappers and private hooks.

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE
          ^                          ^  <--deactivate()--    |
          |                          +---- reset() ----- FAULT  (on a drive/bus fault)
    shutdown() from any state --> FINALIZED (safe to call twice)

``read(now)`` works in INACTIVE, ACTIVE and FAULT; ``write(command)`` only in ACTIVE.
Backends are picked by name from :data:`BACKENDS` and imported lazily.
"""

from __future__ import annotations

import abc
import importlib
import logging
import threading
from typing import Any

from .errors import HalConfigError, HalError, LifecycleError
from .types import JointCommand, JointState, Lifecycle

log = logging.getLogger(__name__)

# backend name -> (module, class)
BACKENDS: dict[str, tuple[str, str]] = {
    "canopen": ("rpmctl_hal.canopen.hardware", "CanopenHardware"),
    "replay": ("rpmctl_hal.replay", "ReplayHardware"),  # recorded joint states, for replay
}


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
        self._state = Lifecycle.UNCONFIGURED
        self._lock = threading.RLock()
        self.fault_reason: str | None = None

    # ---------------------------------------------------------------- lifecycle
    @property
    def state(self) -> Lifecycle:
        return self._state

    def configure(self) -> None:
        """Bring up communication and configure the drives; no torque."""
        with self._lock:
            self._require(Lifecycle.UNCONFIGURED, "configure")
            try:
                self._configure()
            except BaseException:
                self._safe_cleanup()
                raise
            self._state = Lifecycle.INACTIVE

    def activate(self) -> None:
        """Enable the drives at zero torque; afterwards write() is accepted."""
        with self._lock:
            self._require(Lifecycle.INACTIVE, "activate")
            self._activate()
            self._state = Lifecycle.ACTIVE

    def deactivate(self) -> None:
        """Zero torque and disable the drives (back to INACTIVE)."""
        with self._lock:
            if self._state in (Lifecycle.INACTIVE,):
                return
            self._require((Lifecycle.ACTIVE, Lifecycle.FAULT), "deactivate")
            self._deactivate()
            if self._state is Lifecycle.ACTIVE:
                self._state = Lifecycle.INACTIVE

    def reset(self) -> None:
        """Clear a FAULT: fault reset on the drives (rising edge of bit 7), to INACTIVE."""
        with self._lock:
            self._require(Lifecycle.FAULT, "reset")
            self._reset()
            self.fault_reason = None
            self._state = Lifecycle.INACTIVE

    def shutdown(self) -> None:
        """Stop everything and release the bus; safe to call twice, from any state."""
        with self._lock:
            if self._state is Lifecycle.FINALIZED:
                return
            try:
                if self._state in (Lifecycle.ACTIVE, Lifecycle.FAULT):
                    try:
                        self._deactivate()
                    except HalError as err:
                        log.warning("disabling the drives during shutdown failed: %s", err)
                self._shutdown()
            finally:
                self._state = Lifecycle.FINALIZED

    def mark_fault(self, reason: str) -> None:
        """The loop's group fault reaction: quick-stop every drive now, then FAULT."""
        with self._lock:
            if self._state in (Lifecycle.UNCONFIGURED, Lifecycle.FINALIZED):
                return
            self.fault_reason = reason
            if self._state is Lifecycle.ACTIVE:
                self._quick_stop()
            self._state = Lifecycle.FAULT

    # ---------------------------------------------------------------- cyclic
    def read(self, now: float) -> JointState:
        """This cycle's joint state; ``now`` is the loop's clock (s)."""
        if self._state not in (Lifecycle.INACTIVE, Lifecycle.ACTIVE, Lifecycle.FAULT):
            raise LifecycleError(f"read() in state {self._state.value}; configure() first")
        return self._read(now)

    def write(self, command: JointCommand) -> None:
        """Joint torques for the next cycle; only in ACTIVE."""
        if self._state is not Lifecycle.ACTIVE:
            raise LifecycleError(f"write() in state {self._state.value}; only allowed in active")
        self._write(command)

    # ---------------------------------------------------------------- helpers
    def _require(self, allowed, what: str) -> None:
        allowed = allowed if isinstance(allowed, tuple) else (allowed,)
        if self._state not in allowed:
            raise LifecycleError(
                f"{what}() in state {self._state.value}; allowed in {', '.join(s.value for s in allowed)}"
            )

    def _safe_cleanup(self) -> None:
        try:
            self._shutdown()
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
    def _activate(self) -> None: ...

    @abc.abstractmethod
    def _deactivate(self) -> None: ...

    @abc.abstractmethod
    def _quick_stop(self) -> None:
        """Non-blocking: command quick stop on every drive at once."""

    @abc.abstractmethod
    def _reset(self) -> None: ...

    @abc.abstractmethod
    def _shutdown(self) -> None: ...

    @abc.abstractmethod
    def _read(self, now: float) -> JointState: ...

    @abc.abstractmethod
    def _write(self, command: JointCommand) -> None: ...

    # optional information for commissioning
    def describe(self) -> list[dict]:
        return []
