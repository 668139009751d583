"""The simulator's socketcand server: in-process nodes sit on the hub itself (local_bus)."""

import threading
import time

import can

from rpmctl_hal.sim.socketcand import SocketcandHub


class _Got(can.Listener):
    def __init__(self):
        self.msgs = []
        self.event = threading.Event()

    def on_message_received(self, msg):
        self.msgs.append(msg)
        self.event.set()


def test_a_local_node_and_a_tcp_client_exchange_frames_both_ways():
    hub = SocketcandHub(("127.0.0.1", 0)).start()
    local = hub.local_bus()
    got = _Got()
    local.attach([got])
    client = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=hub.port, tcp_tune=True)
    try:
        # the hub holds frames for a client back until it has surely read its "< ok >" (a timer
        # there): wait for that, however late the timer runs on a loaded machine
        deadline = time.monotonic() + 10
        while not (hub._clients and all(c.raw for c in hub._clients)) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert hub._clients and all(c.raw for c in hub._clients)
        client.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))  # SYNC
        client.send(can.Message(arbitration_id=0x201, data=bytes([0x0F, 0, 0x10, 0x00]), is_extended_id=False))
        deadline = time.time() + 10
        while len(got.msgs) < 2 and time.time() < deadline:
            got.event.wait(0.1)
        assert [(m.arbitration_id, bytes(m.data)) for m in got.msgs] == [(0x080, b""), (0x201, b"\x0f\x00\x10\x00")]
        local.send(can.Message(arbitration_id=0x181, data=bytes([0x37, 0x02, 1, 2, 3, 4]), is_extended_id=False))
        # error frames are not carried by socketcand's rawmode frames
        local.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))
        local.send(can.Message(arbitration_id=0x182, data=b"\x01", is_extended_id=False))
        rx = [client.recv(10.0), client.recv(10.0)]
        assert [(m.arbitration_id, bytes(m.data)) for m in rx] == [(0x181, b"\x37\x02\x01\x02\x03\x04"), (0x182, b"\x01")]
    finally:
        client.shutdown()
        local.shutdown()
        hub.stop()
