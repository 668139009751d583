"""A python-can bus whose frames are delivered in the sender's thread.

For lockstep simulation in one process: when the master sends SYNC, the simulated
drives handle it, step the physics and send their TPDOs before ``send()`` returns, so a
cycle costs no thread hand-offs and is deterministic.  It is a real ``can.BusABC``: the
master and the simulator use it exactly as any other python-can bus.  Owners hand their
listeners, and canopen's Notifier (which would find nothing to receive: its thread is
stopped), to :meth:`LoopbackBus.attach` after connecting (both HAL network owners do so
when the bus has that method).  Bit timing and arbitration are not simulated (nor are they by
python-can's ``virtual``): bus load is computed, see :func:`rpmctl_hal.canopen.pdo.bus_load`.

Delivery is one call per receiving listener: the hub keeps, per sending bus, the flat list
of the other buses' receivers (rebuilt when a bus joins, leaves or attaches listeners,
never per frame).  A canopen ``MessageListener`` is recognised and replaced by the same
dispatch done directly on its network's subscriber table (what ``Network.notify`` does,
without the two extra calls per frame); exceptions in a callback are logged and dropped,
as canopen does.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable, Optional

import can

log = logging.getLogger(__name__)
_wall = time.time


def _receiver(listener) -> Callable[[can.Message], None]:
    """The function that hands one frame to ``listener``."""
    from canopen.network import MessageListener

    if type(listener) is not MessageListener:  # a subclass may do more: leave it alone
        return listener.on_message_received
    subs = listener.network.subscribers  # mutated in place by subscribe()/unsubscribe(), never replaced
    scanner = listener.network.scanner
    seen = scanner.on_message_received  # adds a new node id of a scanned service (reset() replaces the list)

    def deliver(msg: can.Message) -> None:  # canopen.network.MessageListener + Network.notify
        if msg.is_error_frame or msg.is_remote_frame:
            return
        can_id = msg.arbitration_id
        callbacks = subs.get(can_id)
        if callbacks:
            data, ts = msg.data, msg.timestamp
            try:
                for callback in callbacks:
                    callback(can_id, data, ts)
            except Exception as err:  # noqa: BLE001 - as canopen's listener: CAN processing goes on
                log.error("%s", err)
        nid = can_id & 0x7F
        if nid and nid not in scanner.nodes and can_id & 0x780 in scanner.SERVICES:
            seen(can_id)  # (its own test, made here: it does nothing for the other frames)

    return deliver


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
            self._route()
        return b

    def _remove(self, b: "LoopbackBus") -> None:
        with self._lock:
            self._buses = [x for x in self._buses if x is not b]
            self._route()
        b._peers = ()

    def _route(self) -> None:
        """Each bus's receivers: the other buses' listeners (a new tuple, swapped in whole)."""
        for b in self._buses:
            b._peers = tuple(r for o in self._buses if o is not b for r in o._receivers)



class LoopbackBus(can.BusABC):
    def __init__(self, hub: LoopbackHub, channel: str = "loopback", **kwargs) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"lockstep loopback {channel}"
        self._hub = hub
        self._listeners: list = []
        self._receivers: tuple = ()
        self._peers: tuple = ()  # the hub's receivers of this bus's frames
        self._closed = threading.Event()
        self._is_shut = False  # _closed.is_set(), without the call per frame

    def attach(self, listeners, notifier: Optional[can.Notifier] = None) -> None:
        """Deliver the other nodes' frames synchronously to these python-can listeners.

        ``notifier``: the python-can Notifier that reads this bus for them (canopen's
        network.notifier).  It has nothing to receive here, so its thread is stopped now:
        no wake-ups while the simulation runs, and a disconnect that does not wait up to a
        receive timeout (50 ms measured in each simulated drives' stop)."""
        self._listeners = list(listeners)
        with self._hub._lock:
            self._receivers = tuple(_receiver(x) for x in self._listeners)
            if not self._closed.is_set():
                self._hub._route()
        if notifier is not None:
            # only its thread: Notifier.stop() also stops every listener, and these go on
            # receiving (a can.Logger would be closed); they are stopped once, at disconnect
            listening, notifier.listeners = notifier.listeners, []
            try:
                notifier.stop(timeout=0)  # (the thread ends at its current recv(); nobody waits for it)
            finally:
                notifier.listeners = listening

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        if self._is_shut:
            raise can.CanOperationError("lockstep loopback bus is shut down")
        self._hub.frames += 1
        msg.timestamp = _wall()
        for deliver in self._peers:  # a snapshot: the tuple is replaced, never mutated
            deliver(msg)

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
            self._is_shut = True
            self._closed.set()
            self._hub._remove(self)
        super().shutdown()
