"""The lockstep loopback's direct delivery: canopen subscribers, plain listeners, joins and leaves."""

import can
import canopen

from rpmctl_hal.sim.loopback import LoopbackHub


class _Collect(can.Listener):
    def __init__(self):
        self.got = []

    def on_message_received(self, msg):
        self.got.append((msg.arbitration_id, bytes(msg.data)))


def _network(bus):
    net = canopen.Network(bus)
    net.NOTIFIER_CYCLE = 0.05
    net.connect()
    bus.attach(net.listeners)
    return net


def test_frames_reach_canopen_subscribers_and_plain_listeners_but_not_the_sender():
    hub = LoopbackHub()
    a, b, c = hub.bus(channel="a"), hub.bus(channel="b"), hub.bus(channel="c")
    na, nb = _network(a), _network(b)
    got_a, got_b = [], []
    na.subscribe(0x181, lambda i, d, t: got_a.append((i, bytes(d))))
    nb.subscribe(0x181, lambda i, d, t: got_b.append((i, bytes(d))))
    plain = _Collect()
    c.attach([plain])
    try:
        a.send(can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False))
        b.send(can.Message(arbitration_id=0x181, data=b"\x03", is_extended_id=False))
        assert got_a == [(0x181, b"\x03")] and got_b == [(0x181, b"\x01\x02")]
        assert plain.got == [(0x181, b"\x01\x02"), (0x181, b"\x03")]
        assert hub.frames == 2
        # a subscription made after attach() is seen (the table is read per frame)
        nb.subscribe(0x80, lambda i, d, t: got_b.append((i, bytes(d))))
        a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        assert got_b[-1] == (0x80, b"")
        # error frames are not for canopen; a bus that left receives nothing
        a.send(can.Message(arbitration_id=0x181, is_error_frame=True, data=bytes(8)))
        assert len(got_b) == 2 and len(plain.got) == 4
        c.shutdown()
        a.send(can.Message(arbitration_id=0x181, data=b"\x09", is_extended_id=False))
        assert len(plain.got) == 4 and got_b[-1] == (0x181, b"\x09")
    finally:
        na.disconnect()
        nb.disconnect()


def test_a_failing_callback_is_logged_and_delivery_goes_on(caplog):
    hub = LoopbackHub()
    a, b = hub.bus(channel="a"), hub.bus(channel="b")
    na, nb = _network(a), _network(b)
    seen = []

    def boom(i, d, t):
        raise ValueError("bad frame")

    nb.subscribe(0x201, boom)
    nb.subscribe(0x202, lambda i, d, t: seen.append(i))
    try:
        a.send(can.Message(arbitration_id=0x201, data=b"", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x202, data=b"", is_extended_id=False))
        assert seen == [0x202]
        assert "bad frame" in caplog.text
    finally:
        na.disconnect()
        nb.disconnect()


def test_attach_stops_the_notifier_thread_and_delivery_goes_on():
    """A loopback bus has nothing for canopen's Notifier to receive: attach() stops its thread
    (no wake-ups, a disconnect that does not wait for a receive timeout); frames still arrive."""
    hub = LoopbackHub()
    a, b = hub.bus(channel="a"), hub.bus(channel="b")
    nets = []
    reader = can.BufferedReader()  # a listener with a stop() of its own: it must go on receiving
    for bus in (a, b):
        net = canopen.Network(bus)
        net.NOTIFIER_CYCLE = 0.05
        if bus is b:
            net.listeners.append(reader)
        net.connect()
        bus.attach(net.listeners, net.notifier)
        nets.append(net)
    got = []
    nets[1].subscribe(0x181, lambda i, d, t: got.append(bytes(d)))
    try:
        for net in nets:
            for th in net.notifier._readers:
                th.join(2.0)
                assert not th.is_alive(), "the notifier's receive thread still runs after attach()"
        a.send(can.Message(arbitration_id=0x181, data=b"\x07", is_extended_id=False))
        assert got == [b"\x07"]
        msg = reader.get_message(0)
        assert msg is not None and bytes(msg.data) == b"\x07", "a listener was stopped with the notifier's thread"
    finally:
        for net in nets:
            net.disconnect()

