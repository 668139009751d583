"""A backend that plays recorded joint states back: the replay tests and ``rpmctl replay``
run the real estimator and controller against it.  Commands written are kept (not sent
anywhere) so they can be compared with the recorded ones."""

from __future__ import annotations

import math
from typing import Sequence

from .base import TRANSITION_TARGET, Hardware
from .errors import HalOperationError
from .types import JointCommand, JointState, Lifecycle


class ReplayHardware(Hardware):
    def __init__(self, states: Sequence[JointState]):
        super().__init__()
        # logs older than sample_time: each cycle's time, filled in once here (not per read)
        self._states = [js if not math.isnan(js.sample_time) else js._replace(sample_time=js.t)
                        for js in states]
        self._i = 0
        self.commands: list[JointCommand] = []

    @property
    def remaining(self) -> int:
        return len(self._states) - self._i

    def _configure(self) -> None:
        self._i = 0

    def _cycle_until(self, done, limit_s: float, what: str) -> None:
        # recorded drives confirm at once: a transition consumes no recorded state
        if self._state in TRANSITION_TARGET:
            self._state = TRANSITION_TARGET[self._state]

    def _shutdown(self, confirmed_off: bool) -> None:
        pass

    def _read(self, now: float) -> JointState:
        if self._i >= len(self._states):
            raise HalOperationError(f"replay: no recorded state left at t = {now:.6f} s")
        js = self._states[self._i]
        self._i += 1
        return js

    def _write(self, command: JointCommand) -> None:
        self.commands.append(command)

    def _write_idle(self, state: Lifecycle) -> None:
        pass
