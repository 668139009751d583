"""A python-can bus whose frames are delivered in the sender's thread.

For lockstep simulation in one process: when the master sends SYNC, the simulated
drives handle it, step the physics and send their TPDOs before ``send()`` returns, so a
cycle costs no thread hand-offs and is deterministic.  It is a real ``can.BusABC``: the
master and the simulator use it exactly as any other python-can bus (canopen's Notifier
threads still run; they simply find nothing to receive).  Owners hand their listeners to
:meth:`LoopbackBus.attach` after connecting (both HAL network owners do so when the bus
has that method).  Bit timing and arbitration are not simulated (nor are they by
python-can's ``virtual``): bus load is computed, see :func:`rpmctl_hal.canopen.pdo.bus_load`.
"""

from __future__ import annotations

import threading
import time
from typing import Optional

import can


class LoopbackHub:
    """One wire.  ``hub.bus()`` plugs in a node."""

    def __init__(self) -> None:
        self._buses: list["LoopbackBus"] = []
        self._lock = threading.Lock()
        self.frames = 0

    def bus(self, **kwargs) -> "LoopbackBus":
        b = LoopbackBus(self, **kwargs)
        with self._lock:
            self._buses = self._buses + [b]
        return b

    def _remove(self, b: "LoopbackBus") -> None:
        with self._lock:
            self._buses = [x for x in self._buses if x is not b]

    def _deliver(self, sender: "LoopbackBus", msg: can.Message) -> None:
        self.frames += 1
        msg.timestamp = time.time()
        for b in self._buses:  # a snapshot: the list is replaced, never mutated
            if b is not sender:
                for listener in b._listeners:
                    listener.on_message_received(msg)


class LoopbackBus(can.BusABC):
    def __init__(self, hub: LoopbackHub, channel: str = "loopback", **kwargs) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"lockstep loopback {channel}"
        self._hub = hub
        self._listeners: list = []
        self._closed = threading.Event()

    def attach(self, listeners) -> None:
        """Deliver this node's frames synchronously to these python-can listeners."""
        self._listeners = list(listeners)

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        if self._closed.is_set():
            raise can.CanOperationError("lockstep loopback bus is shut down")
        self._hub._deliver(self, msg)

    def recv(self, timeout: Optional[float] = None):
        """Nothing is ever queued (frames arrive through attach()); returns None soon, so
        that a Notifier stopping its thread is not kept waiting for its full timeout."""
        self._closed.wait(min(timeout, 0.05) if timeout is not None else 0.05)
        return None

    def _recv_internal(self, timeout: Optional[float]):
        # nothing is ever queued: frames arrive through attach()
        self._closed.wait(min(timeout, 0.05) if timeout is not None else 0.05)  # short: shutdown joins this
        return None, False

    def shutdown(self) -> None:
        if not self._closed.is_set():
            self._closed.set()
            self._hub._remove(self)
        super().shutdown()
