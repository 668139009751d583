"""The live view over Foxglove's WebSocket protocol, checked with a real WebSocket client:
the server itself, and through a recorder (the server in its writer process)."""

import json
import struct
import time

import jsonschema
import pytest
from websockets.sync.client import connect

from rpmctl.live import Live, LiveError, LiveServer
from rpmctl.recorder import Recorder
from rpmctl.scene import frame_transform, schema


def _advertised(ws, topic, timeout=30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = ws.recv(timeout=timeout)
        if isinstance(m, str):
            d = json.loads(m)
            if d.get("op") == "advertise":
                for c in d["channels"]:
                    if c["topic"] == topic:
                        return c
    raise AssertionError(f"{topic} was never advertised")


def test_a_websocket_client_subscribes_and_receives():
    live = LiveServer(port=0)
    try:
        live.channel("/tf", "foxglove.FrameTransform", schema("FrameTransform"))
        live.publish("/tf", 1, b"{}")  # no client yet: dropped, costs nothing
        assert live.published == 0
        with connect(live.url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=30) as ws:
            ch = _advertised(ws, "/tf")
            assert ch["schemaName"] == "foxglove.FrameTransform" and ch["encoding"] == "json"
            jsonschema.Draft202012Validator.check_schema(json.loads(ch["schema"]))
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": ch["id"]}]}))
            msg = frame_transform(1_700_000_000_123_456_789)
            payload = json.dumps(msg).encode()
            got = None
            deadline = time.monotonic() + 30
            while got is None and time.monotonic() < deadline:
                live.publish("/tf", 1_700_000_000_123_456_789, payload)  # until the subscription is in
                try:
                    m = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(m, bytes) and m[0] == 0x01:
                    got = m
            assert got is not None, "no message data reached the client"
            sub, t_ns = struct.unpack_from("<IQ", got, 1)
            assert sub == 7 and t_ns == 1_700_000_000_123_456_789
            jsonschema.validate(json.loads(got[13:]), json.loads(schema("FrameTransform")))
    finally:
        live.close()


def test_a_port_in_use_is_a_clear_error():
    a = LiveServer(port=0)
    try:
        with pytest.raises(LiveError, match=str(a.port)):
            LiveServer(port=a.port)
        with pytest.raises(LiveError, match=f"cannot serve Foxglove WebSocket on 127.0.0.1:{a.port}"):
            Live(port=a.port)  # the handle: the writer process's bind error, raised here
    finally:
        a.close()


def test_the_recorders_messages_reach_a_client_through_the_writer_process(tmp_path):
    live = Live(port=0)
    rec = Recorder(tmp_path / "live.mcap", live=live, batch=1)
    try:
        rec.record("/loop", 0.0, (0, 1.0, 2.0, 0, 0))  # the writer process advertises the channel
        with connect(live.url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=30) as ws:
            ch = _advertised(ws, "/loop")
            assert ch["schemaName"] == "rpmctl.LoopStats" and ch["encoding"] == "json"
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 3, "channelId": ch["id"]}]}))
            got, k = None, 1
            deadline = time.monotonic() + 30
            while got is None and time.monotonic() < deadline:
                rec.record("/loop", k * 1e-3, (k, 1.0, 2.0, 0, 0))  # until the subscription is in
                k += 1
                try:
                    m = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(m, bytes) and m[0] == 0x01:
                    got = m
            assert got is not None, "no message data reached the client"
            sub, t_ns = struct.unpack_from("<IQ", got, 1)
            d = json.loads(got[13:])
            assert sub == 3 and t_ns == rec.start_ns + round(d["t"] * 1e9) and d["compute_us"] == 2.0
    finally:
        rec.close()
        live.close()


def test_the_live_view_comes_back_on_a_new_writer_process(tmp_path):
    """The daemon keeps one Live for all its jobs: when its writer process ended (died, or was
    killed as stuck), the next recorder starts the server again, on the same port, in the new one."""
    live = Live(port=0)
    port, old = live.port, live.service
    old.proc.kill()
    old.proc.wait(10)
    rec = Recorder(tmp_path / "again.mcap", live=live, batch=1)
    try:
        assert live.service is rec._svc is not old and live.port == port
        rec.record("/loop", 0.0, (0, 1.0, 2.0, 0, 0))  # the writer process advertises the channel
        with connect(live.url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=30) as ws:
            assert _advertised(ws, "/loop")["schemaName"] == "rpmctl.LoopStats"
    finally:
        rec.close()
        live.close()


def test_every_channel_is_advertised_when_the_live_view_starts():
    """A client that connects before anything is recorded already sees every topic a log can
    carry, with its schema: no channel is created while a client connects (a channel created
    then was advertised to it and its subscription refused as unknown)."""
    from rpmctl.recorder import live_schemas

    live = Live(port=0)
    try:
        with connect(live.url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=30) as ws:
            want = live_schemas()
            seen = {}
            deadline = time.monotonic() + 30
            while set(seen) != set(want) and time.monotonic() < deadline:
                try:
                    m = ws.recv(timeout=1.0)
                except TimeoutError:
                    continue
                if isinstance(m, str) and json.loads(m).get("op") == "advertise":
                    seen.update({c["topic"]: c for c in json.loads(m)["channels"]})
            assert set(seen) == set(want), sorted(set(want) - set(seen))
            assert {"/scene", "/command", "/joint_state", "/events", "/tf"} <= set(seen)
            for topic, (name, _) in want.items():
                assert seen[topic]["schemaName"] == name, topic
            ch = seen["/scene"]  # and a subscription to one is accepted
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ch["id"]}]}))
            with pytest.raises(TimeoutError):  # no status error comes back
                while True:
                    m = ws.recv(timeout=1.0)
                    if isinstance(m, str) and json.loads(m).get("op") == "status":
                        raise AssertionError(m)
    finally:
        live.close()
