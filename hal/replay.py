"""A backend that plays recorded joint states back: the replay tests and ``rpmctl replay``
run the real estimator and controller against it.  Commands written are kept (not sent
anywhere) so they can be compared with the recorded ones."""

from __future__ import annotations

from typing import Sequence

from .base import Hardware
from .errors import HalOperationError
from .types import JointCommand, JointState


class ReplayHardware(Hardware):
    def __init__(self, states: Sequence[JointState]):
        super().__init__()
        self._states = list(states)
        self._i = 0
        self.commands: list[JointCommand] = []

    @property
    def remaining(self) -> int:
        return len(self._states) - self._i

    def _configure(self) -> None:
        self._i = 0

    def _activate(self) -> None:
        pass

    def _deactivate(self) -> None:
        pass

    def _quick_stop(self) -> None:
        pass

    def _reset(self) -> None:
        pass

    def _shutdown(self) -> None:
        pass

    def _read(self, now: float) -> JointState:
        if self._i >= len(self._states):
            raise HalOperationError(f"replay: no recorded state left at t = {now:.6f} s")
        js = self._states[self._i]
        self._i += 1
        return js

    def _write(self, command: JointCommand) -> None:
        self.commands.append(command)
