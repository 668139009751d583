"""The simulator's bus across processes (rpmctl_hal.sim.socketcand.SocketcandHub): in-process
nodes on the hub itself (local_bus), socketcand clients over TCP, and python-can's interface
``rpmctl-sim`` on a Unix socket in binary frames (rpmctl_hal.sim.wire, serve_wire), which fails
as SocketCAN does."""

import errno
import socket
import threading
import time

import can
import pytest

from rpmctl_hal.sim import wire
from rpmctl_hal.sim.socketcand import SocketcandHub


class _Got(can.Listener):
    def __init__(self):
        self.msgs = []
        self.event = threading.Event()

    def on_message_received(self, msg):
        self.msgs.append(msg)
        self.event.set()

    def wait_for(self, n, timeout=10.0):
        deadline = time.monotonic() + timeout
        while len(self.msgs) < n and time.monotonic() < deadline:
            self.event.wait(0.05)
            self.event.clear()
        return self.msgs


def frames(msgs):
    return [(m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, bytes(m.data)) for m in msgs]


def _connected(hub, n):
    """Wait (at most 10 s) until ``n`` clients are connected and take frames."""
    deadline = time.monotonic() + 10
    while len([c for c in hub._clients if c.opened and getattr(c, "raw", True)]) < n and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(hub._clients) >= n


@pytest.fixture
def hub(tmp_path):
    h = SocketcandHub(("127.0.0.1", 0)).start().serve_wire(str(tmp_path / "sim.sock"))
    yield h
    h.stop()


def test_frames_keep_their_identifier_kind_length_and_data():
    msgs = [can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),
            can.Message(arbitration_id=0x7FF, data=bytes(range(8)), is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDE12, data=b"\x01\x02\x03", is_extended_id=True),
            can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False)]
    packet = b"".join(wire.pack(m) for m in msgs)
    assert len(packet) == 16 * len(msgs)  # linux/can.h struct can_frame
    back = [(i, e, r, n, d) for i, e, r, err, d, n in wire.unpack(packet) if not err]
    assert back == frames(msgs)
    with pytest.raises(can.CanOperationError, match="not whole 16-byte frames"):
        list(wire.unpack(packet[:-3]))
    # a controller's error frame: CAN_ERR_FLAG, the error class in the identifier (bus off: 0x040)
    (i, e, r, err, d, n), = wire.unpack(wire.pack_frame(0x040, False, False, bytes(8), 8, error=True))
    assert (i, err, d) == (0x040, True, bytes(8))
    for bad, why in ((can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)), "error frame cannot be sent"),
                     (can.Message(arbitration_id=0x181, is_fd=True, data=bytes(12)), "CAN FD"),
                     (can.Message(arbitration_id=0x181, data=bytes(9), check=False), "at most 8")):
        with pytest.raises(can.CanOperationError, match=why):
            wire.pack(bad)


def test_a_local_node_and_two_clients_exchange_frames_in_order(hub):
    local = hub.local_bus()
    got = _Got()
    local.attach([got])
    a = can.Bus(interface="rpmctl-sim", channel=hub.wire_path)  # through python-can's plugin entry point
    b = can.Bus(interface="rpmctl-sim", channel=hub.wire_path)
    try:
        _connected(hub, 2)
        a.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x201, data=bytes([0x0F, 0, 0x10, 0]), is_extended_id=False))
        assert frames(got.wait_for(2)) == [(0x080, False, False, 0, b""), (0x201, False, False, 4, b"\x0f\x00\x10\x00")]
        # the other client hears a's frames too (one wire), and neither hears its own
        rx = [b.recv(10.0), b.recv(10.0)]
        assert frames(rx) == frames(got.msgs)
        # what the local node sends while a client's packet is handled leaves in one packet per
        # client, in the order it was sent (the drives' TPDOs after a SYNC)
        def answer(msg):
            if msg.arbitration_id == 0x080:
                for k in (1, 2, 3):
                    local.send(can.Message(arbitration_id=0x280 + k, data=bytes([k] * 6), is_extended_id=False))
        local.attach([got, type("L", (can.Listener,), {"on_message_received": lambda self, m: answer(m)})()])
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        raw.connect(hub.wire_path)
        raw.settimeout(10)
        _connected(hub, 3)
        a.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        packet = raw.recv(4096)  # a's SYNC and the three answers it caused, in one packet
        assert [i for i, *_ in wire.unpack(packet)] == [0x080, 0x281, 0x282, 0x283]
        rx = [a.recv(10.0) for _ in range(3)]
        assert [m.arbitration_id for m in rx] == [0x281, 0x282, 0x283] and all(m.is_rx for m in rx)
        raw.close()
    finally:
        a.shutdown()
        b.shutdown()
        local.shutdown()


def test_a_client_that_does_not_read_loses_frames_and_holds_no_one(hub):
    local = hub.local_bus()
    idle = can.Bus(interface="rpmctl-sim", channel=hub.wire_path)  # never reads
    live = can.Bus(interface="rpmctl-sim", channel=hub.wire_path)
    try:
        _connected(hub, 2)
        heard = []

        def send_all():
            for k in range(20000):  # far beyond a socket's queue
                local.send(can.Message(arbitration_id=0x181, data=k.to_bytes(4, "little"), is_extended_id=False))
                if k % 100 == 99:  # the live client keeps up
                    m = live.recv(0)
                    while m is not None:
                        heard.append(m)
                        m = live.recv(0)

        sender = threading.Thread(target=send_all, daemon=True)
        sender.start()
        sender.join(60.0)
        assert not sender.is_alive(), "the sender blocked on a client that does not read"
        dropped = sorted(c.dropped for c in hub._clients)
        assert dropped[0] == 0 and dropped[1] > 0, dropped  # lost at the idle client's queue only
        while len(heard) < 20000:
            m = live.recv(5.0)
            assert m is not None, len(heard)
            heard.append(m)
        assert [int.from_bytes(m.data, "little") for m in heard] == list(range(20000))  # all, in order
    finally:
        idle.shutdown()
        live.shutdown()
        local.shutdown()


def test_the_far_end_gone_fails_send_and_recv_as_an_interface_down(tmp_path):
    h = SocketcandHub(("127.0.0.1", 0)).start().serve_wire(str(tmp_path / "sim.sock"))
    bus = can.Bus(interface="rpmctl-sim", channel=h.wire_path)
    try:
        _connected(h, 1)
        h.stop()
        with pytest.raises(can.CanOperationError, match="closed the bus"):
            bus.recv(5.0)
        with pytest.raises(can.CanOperationError, match="send failed"):
            for _ in range(3):  # (the first may still be queued locally)
                bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    finally:
        bus.shutdown()
    with pytest.raises(can.CanInitializationError, match=r"cannot connect to .*sim.sock.*rpmctl sim --wire"):
        can.Bus(interface="rpmctl-sim", channel=str(tmp_path / "sim.sock"))


def test_a_stale_socket_file_is_replaced_and_a_live_one_refused(tmp_path):
    path = str(tmp_path / "sim.sock")
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    dead.bind(path)
    dead.close()  # the file stays, nobody accepts: a simulator that died
    h = SocketcandHub(("127.0.0.1", 0)).start().serve_wire(path)
    try:
        h2 = SocketcandHub(("127.0.0.1", 0)).start()
        try:
            with pytest.raises(OSError, match="another simulator serves it"):
                h2.serve_wire(path)
        finally:
            h2.stop()
        bus = can.Bus(interface="rpmctl-sim", channel=path)
        bus.shutdown()
    finally:
        h.stop()


def test_socketcand_and_rpmctl_sim_clients_share_one_wire(hub):
    local = hub.local_bus()
    tcp = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=hub.port, tcp_tune=True)
    uds = can.Bus(interface="rpmctl-sim", channel=hub.wire_path)
    try:
        _connected(hub, 2)
        uds.send(can.Message(arbitration_id=0x601, data=bytes([0x40, 0x41, 0x60, 0, 0, 0, 0, 0]), is_extended_id=False))
        m = tcp.recv(10.0)
        assert (m.arbitration_id, bytes(m.data)) == (0x601, bytes([0x40, 0x41, 0x60, 0, 0, 0, 0, 0]))
        tcp.send(can.Message(arbitration_id=0x000, data=bytes([0x01, 0x00]), is_extended_id=False))
        m = uds.recv(10.0)
        assert (m.arbitration_id, bytes(m.data)) == (0x000, b"\x01\x00")
        # an error frame of an in-process node (the simulator's bus_error fault) reaches the
        # rpmctl-sim client as SocketCAN's error frame; socketcand's rawmode cannot carry it
        local.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes([0, 0, 0, 0, 0, 0, 0, 0])))
        local.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
        got = [uds.recv(10.0), uds.recv(10.0)]
        assert [(m.arbitration_id, m.is_error_frame) for m in got] == [(0x040, True), (0x701, False)]
        m = tcp.recv(10.0)
        assert (m.arbitration_id, m.is_error_frame) == (0x701, False)
    finally:
        tcp.shutdown()
        uds.shutdown()
        local.shutdown()


def test_a_batch_is_split_never_reordered(hub):
    """More than 64 frames, and a frame another thread sends while a batch is held."""
    local = hub.local_bus()
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    raw.connect(hub.wire_path)
    raw.settimeout(10)
    try:
        _connected(hub, 1)
        other = threading.Thread(target=lambda: local.send(
            can.Message(arbitration_id=0x7FF, data=b"\xff", is_extended_id=False)))
        with hub.holding():
            for k in range(100):
                local.send(can.Message(arbitration_id=0x181, data=k.to_bytes(2, "little"), is_extended_id=False))
                if k == 49:  # not held: it goes out after the 50 held before it
                    other.start()
                    other.join(10)
        ids = []
        sizes = []
        while len(ids) < 101:
            packet = raw.recv(65536)
            sizes.append(len(packet) // 16)
            ids += [(i, bytes(d)) for i, _, _, _, d, _ in wire.unpack(packet)]
        assert ids == ([(0x181, k.to_bytes(2, "little")) for k in range(50)] + [(0x7FF, b"\xff")]
                       + [(0x181, k.to_bytes(2, "little")) for k in range(50, 100)])
        assert sizes == [51, 50] and max(sizes) <= 64, sizes
        with hub.holding():
            for k in range(100):
                local.send(can.Message(arbitration_id=0x182, data=b"", is_extended_id=False))
        sizes = [len(raw.recv(65536)) // 16, len(raw.recv(65536)) // 16]
        assert sizes == [64, 36], sizes  # at most 64 frames a packet
    finally:
        raw.close()
        local.shutdown()


def test_a_full_send_queue_raises_as_enobufs_and_waits_its_timeout(tmp_path):
    path = str(tmp_path / "deaf.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    srv.bind(path)
    srv.listen(1)
    bus = can.Bus(interface="rpmctl-sim", channel=path)
    conn, _ = srv.accept()  # accepts, never reads
    try:
        msg = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
        with pytest.raises(can.CanOperationError, match="transmit buffer full") as exc:
            for _ in range(100000):
                bus.send(msg)
        assert exc.value.error_code == errno.ENOBUFS
        t0 = time.monotonic()
        with pytest.raises(can.CanOperationError, match="transmit buffer full"):
            bus.send(msg, timeout=0.2)  # waits for room that does not come
        assert time.monotonic() - t0 >= 0.19
        conn.recv(65536)  # room again
        bus.send(msg, timeout=1.0)
    finally:
        bus.shutdown()
        conn.close()
        srv.close()


def test_a_path_that_is_not_a_socket_is_left_alone(tmp_path):
    f = tmp_path / "robot.yaml"
    f.write_text("precious: true\n")
    h = SocketcandHub()
    try:
        with pytest.raises(OSError, match="exists and is not a socket"):
            h.serve_wire(str(f))
    finally:
        h.stop()
    assert f.read_text() == "precious: true\n"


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
