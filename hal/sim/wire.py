"""The simulator's bus across processes in binary frames: a python-can interface of its own.

``rpmctl sim --wire PATH`` serves the simulated drives on a Unix socket; the master reaches
them with python-can's interface ``rpmctl-sim`` (registered through python-can's plugin
entry point, ``can.interface``) and ``channel: PATH``, so the master runs exactly as on any
other python-can interface.  Frames travel in SocketCAN's ``struct can_frame`` layout (16
bytes: the identifier with its EFF/RTR flags, the length, the data), in ``SOCK_SEQPACKET``
packets: one packet carries every frame one write produced (the simulator holds what one
incoming packet makes its drives send, a SYNC's TPDOs, for one write), and each arrives
whole.  Measured against the socketcand server of ``rpmctl sim --listen`` (text over TCP):
see the README's benchmarks.

It fails as SocketCAN does: a full send queue raises ``CanOperationError`` (SocketCAN's ENOBUFS)
unless room comes within send()'s ``timeout``; a receiver that does not read loses frames
at its own queue (the simulator counts them) and never holds the simulated drives; the far
end gone raises ``CanOperationError`` from send() and recv() (the interface down).  Classic
CAN only: a frame of more than 8 bytes or an FD frame is refused, as by a raw CAN socket
without CAN FD.  Remote frames are carried both ways, and the simulator's error frames
(``--fault bus_error``) reach the clients as SocketCAN's error frames (CAN_ERR_FLAG, the
error class in the identifier); a client cannot send one.  Several frames of one packet
carry its arrival time.  A batch is one packet at best: a frame another thread sends
meanwhile, or more than 64 frames, split it (never reorder it).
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
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
MAX_PACKET = 64 * FRAME.size  # frames per packet at most (a writer splits longer batches)
RECV_SIZE = 65536  # a reader takes whole packets of any length (and refuses a packet not whole frames)


def pack_frame(can_id: int, extended: bool, remote: bool, data: bytes, dlc: int, error: bool = False) -> bytes:
    """One ``struct can_frame``; ``dlc`` counts for a remote frame (which has no data); an
    error frame's identifier is its error class (linux/can/error.h)."""
    if len(data) > 8:
        raise can.CanOperationError(f"rpmctl-sim carries classic CAN frames: {len(data)} data bytes (at most 8)")
    if error:
        return FRAME.pack((can_id & CAN_EFF_MASK) | CAN_ERR_FLAG, len(data), data)
    can_id &= CAN_EFF_MASK if extended else 0x7FF
    if extended:
        can_id |= CAN_EFF_FLAG
    if remote:
        return FRAME.pack(can_id | CAN_RTR_FLAG, min(dlc, 8), b"")
    return FRAME.pack(can_id, len(data), data)


def pack(msg: can.Message) -> bytes:
    """A message a client sends: classic CAN data or remote frames only."""
    if msg.is_error_frame:
        raise can.CanOperationError("rpmctl-sim: an error frame cannot be sent (only a controller reports one)")
    if msg.is_fd:
        raise can.CanOperationError("rpmctl-sim: CAN FD frames are not carried (a classic CAN bus)")
    return pack_frame(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, bytes(msg.data), msg.dlc)


def unpack(packet: bytes):
    """(can_id, extended, remote, error, data, dlc) of each frame of one packet."""
    if len(packet) % FRAME.size:
        raise can.CanOperationError(f"a packet of {len(packet)} bytes is not whole {FRAME.size}-byte frames")
    for can_id, n, data in FRAME.iter_unpack(packet):
        n = min(n, 8)
        if can_id & CAN_ERR_FLAG:
            yield can_id & CAN_EFF_MASK, False, False, True, data[:n], n
            continue
        ext = bool(can_id & CAN_EFF_FLAG)
        rtr = bool(can_id & CAN_RTR_FLAG)
        yield (can_id & (CAN_EFF_MASK if ext else 0x7FF)), ext, rtr, False, (b"" if rtr else data[:n]), n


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

    # (no fileno(): frames of one packet wait in this bus's queue, where a selector would not see them)

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        """As python-can's socketcan: with a ``timeout``, wait that long for room in a full
        send queue; without, or when it passes, ``CanOperationError`` (ENOBUFS)."""
        frame = pack(msg)
        try:
            self._sock.send(frame)
            return
        except BlockingIOError:
            pass
        except OSError as err:
            raise can.CanOperationError(f"rpmctl-sim: send failed: {err.strerror or err}", err.errno) from err
        if timeout:
            try:
                if select.select((), (self._sock,), (), timeout)[1]:
                    self._sock.send(frame)
                    return
            except BlockingIOError:
                pass
            except (OSError, ValueError) as err:
                raise can.CanOperationError(f"rpmctl-sim: send failed: {err}") from err
        raise can.CanOperationError("rpmctl-sim: transmit buffer full", errno.ENOBUFS)

    def _packet(self, timeout: Optional[float]) -> Optional[bytes]:
        """The next packet, waiting at most ``timeout`` (None: none came)."""
        sock = self._sock
        try:
            try:
                return sock.recv(RECV_SIZE)
            except BlockingIOError:
                if not select.select((sock,), (), (), timeout)[0]:
                    return None
            try:
                return sock.recv(RECV_SIZE)
            except BlockingIOError:
                return None
        except (OSError, ValueError) as err:  # (ValueError: the socket closed by shutdown())
            raise can.CanOperationError(f"rpmctl-sim: receive failed: {getattr(err, 'strerror', None) or err}",
                                        getattr(err, "errno", None)) from err

    def _recv_internal(self, timeout: Optional[float]):
        q = self._queue
        if not q:
            packet = self._packet(timeout)
            if packet is None:
                return None, False
            if not packet:
                raise can.CanOperationError("rpmctl-sim: the simulator closed the bus (interface down)")
            now = time.time()
            ch = self.channel
            for can_id, ext, rtr, err, data, n in unpack(packet):
                q.append(can.Message(timestamp=now, arbitration_id=can_id, is_extended_id=ext, is_remote_frame=rtr,
                                     is_error_frame=err, dlc=n if rtr else len(data), data=data, channel=ch,
                                     is_rx=True))
        return q.popleft(), False

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self._sock.close()
        except OSError:
            pass
