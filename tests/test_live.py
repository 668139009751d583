"""The live view over Foxglove's WebSocket protocol, checked with a real WebSocket client."""

import json
import struct
import time

import jsonschema
import pytest
from websockets.sync.client import connect

from rpmctl.live import Live
from rpmctl.scene import frame_transform, schema


def _advertised(ws, topic, timeout=5.0):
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
    live = Live(port=0)
    try:
        live.channel("/tf", "foxglove.FrameTransform", schema("FrameTransform"))
        live.publish("/tf", 1, b"{}")  # no client yet: dropped, costs nothing
        assert live.published == 0
        with connect(live.url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=5) as ws:
            ch = _advertised(ws, "/tf")
            assert ch["schemaName"] == "foxglove.FrameTransform" and ch["encoding"] == "json"
            jsonschema.Draft202012Validator.check_schema(json.loads(ch["schema"]))
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": ch["id"]}]}))
            msg = frame_transform(1_700_000_000_123_456_789)
            payload = json.dumps(msg).encode()
            got = None
            deadline = time.monotonic() + 5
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
    a = Live(port=0)
    try:
        from rpmctl.live import LiveError

        with pytest.raises(LiveError, match=str(a.port)):
            Live(port=a.port)
    finally:
        a.close()
