"""The simulator's bus across processes in binary frames: a python-can interface of its own.

``rpmctl sim --wire PATH`` serves the simulated drives on a Unix socket; the master reaches
them with python-can's interface ``rpmctl-sim`` (registered through python-can's plugin
entry point, ``can.interface``) and ``channel: PATH``, so the master runs exactly as on any
other python-can interface.  Frames travel in SocketCAN's ``struct can_frame`` layout (16
bytes: the identifier with its EFF/RTR flags, the length, the data), in ``SOCK_SEQPACKET``
packets: one packet carries every frame one write produced (the simulator writes all the
TPDOs one SYNC makes in one packet), and each arrives whole.  Measured here against the
socketcand server of ``rpmctl sim --listen`` (text over TCP, one write and one parse per
frame on both sides): see the README's benchmarks.

It fails as SocketCAN does: a full send queue raises ``CanOperationError`` (SocketCAN's
ENOBUFS), never blocks the sender; a receiver that does not read loses frames at its own
queue (the simulator counts them) and never holds the simulated drives; the far end gone
raises ``CanOperationError`` from send() and recv() (the interface down).  Error frames are
not carried (as socketcand's rawmode frames); remote frames are.
"""

from __future__ import annotations

import collections
import errno
import select
import socket
import struct
import time
from typing import Optional

import can

FRAME = struct.Struct("=IB3x8s")  # linux/can.h struct can_frame: can_id (with flags), len, pad/res, data[8]
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_EFF_MASK = 0x1FFFFFFF
MAX_PACKET = 64 * FRAME.size  # frames per packet at most (a writer splits longer batches)


def pack_frame(can_id: int, extended: bool, remote: bool, data: bytes, dlc: int) -> bytes:
    """One ``struct can_frame``; ``dlc`` counts for a remote frame (which has no data)."""
    can_id &= CAN_EFF_MASK if extended else 0x7FF
    if extended:
        can_id |= CAN_EFF_FLAG
    if remote:
        return FRAME.pack(can_id | CAN_RTR_FLAG, dlc, b"")
    return FRAME.pack(can_id, len(data), data)


def pack(msg: can.Message) -> bytes:
    return pack_frame(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, bytes(msg.data), msg.dlc)


def unpack(packet: bytes):
    """(can_id, extended, remote, data, dlc) of each frame of one packet."""
    if len(packet) % FRAME.size:
        raise can.CanOperationError(f"a packet of {len(packet)} bytes is not whole {FRAME.size}-byte frames")
    for can_id, n, data in FRAME.iter_unpack(packet):
        ext = bool(can_id & CAN_EFF_FLAG)
        rtr = bool(can_id & CAN_RTR_FLAG)
        yield (can_id & (CAN_EFF_MASK if ext else 0x7FF)), ext, rtr, (b"" if rtr else data[:min(n, 8)]), n


class SimWireBus(can.BusABC):
    """python-can interface ``rpmctl-sim``: ``can.Bus(interface="rpmctl-sim", channel=PATH)``."""

    def __init__(self, channel: str, can_filters=None, **kwargs) -> None:
        path = str(channel)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            sock.connect(path)
        except OSError as err:
            sock.close()
            raise can.CanInitializationError(f"rpmctl-sim: cannot connect to {path}: {err.strerror} "
                                             f"(is `rpmctl sim --wire {path}` running?)") from err
        sock.setblocking(False)
        self._sock = sock
        self._queue: collections.deque = collections.deque()
        self.channel = path
        self.channel_info = f"rpmctl-sim on {path}"
        super().__init__(channel=path, can_filters=can_filters, **kwargs)

    def fileno(self) -> int:
        return self._sock.fileno()

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        try:
            self._sock.send(pack(msg))
        except BlockingIOError:
            raise can.CanOperationError("rpmctl-sim: transmit buffer full", errno.ENOBUFS) from None
        except OSError as err:
            raise can.CanOperationError(f"rpmctl-sim: send failed: {err.strerror or err}", err.errno) from err

    def _recv_internal(self, timeout: Optional[float]):
        q = self._queue
        if not q:
            try:
                packet = self._sock.recv(MAX_PACKET)
            except BlockingIOError:
                try:
                    ready, _, _ = select.select((self._sock,), (), (), timeout)
                except (OSError, ValueError) as err:
                    raise can.CanOperationError(f"rpmctl-sim: receive failed: {err}") from err
                if not ready:
                    return None, False
                try:
                    packet = self._sock.recv(MAX_PACKET)
                except BlockingIOError:
                    return None, False
                except OSError as err:
                    raise can.CanOperationError(f"rpmctl-sim: receive failed: {err.strerror or err}", err.errno) from err
            except OSError as err:
                raise can.CanOperationError(f"rpmctl-sim: receive failed: {err.strerror or err}", err.errno) from err
            if not packet:
                raise can.CanOperationError("rpmctl-sim: the simulator closed the bus (interface down)")
            now = time.time()
            ch = self.channel
            for can_id, ext, rtr, data, n in unpack(packet):
                q.append(can.Message(timestamp=now, arbitration_id=can_id, is_extended_id=ext, is_remote_frame=rtr,
                                     dlc=n if rtr else len(data), data=data, channel=ch, is_rx=True))
        return q.popleft(), False

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self._sock.close()
        except OSError:
            pass
