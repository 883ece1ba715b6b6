"""``trirod serve --foxglove-port``: the recording's topics live through foxglove-sdk's WebSocket."""

from __future__ import annotations

import asyncio
import json
import struct

import pytest

from app.recording import topics as T

from .._dashboard import client_for, free_port_in, make_settings

websockets = pytest.importorskip("websockets")


FOXGLOVE_PORTS = range(8290, 8300)
"""This suite's range for Foxglove live servers."""


async def _first_servo_message(port: int) -> tuple[set[str], dict, dict]:
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
        channels: dict[str, dict] = {}
        server_info = None
        while not {T.SERVOS, T.SCENE, T.TF, T.EVENTS, T.image_topic("left")} <= set(channels):
            msg = json.loads(await asyncio.wait_for(ws.recv(), 20))
            if msg["op"] == "serverInfo":
                server_info = msg
            elif msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        assert server_info is not None and server_info["name"] == "trirod"
        servo = channels[T.SERVOS]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": servo["id"]}]}))
        while True:
            frame = await asyncio.wait_for(ws.recv(), 20)
            if isinstance(frame, bytes) and frame[0] == 1:  # message data: op, subscription, log time, payload
                sub, = struct.unpack_from("<I", frame, 1)
                assert sub == 7
                return set(channels), servo, json.loads(frame[13:])


def test_the_live_stream_advertises_the_recordings_topics_and_sends_servo_readings(tmp_path):
    port = free_port_in(FOXGLOVE_PORTS)
    for _client in client_for(make_settings(tmp_path, foxglove_port=port)):
        topics, servo, reading = asyncio.run(_first_servo_message(port))
    assert set(T.topics_of(["left", "right"])) <= topics
    assert servo["schemaName"] == "trirod.ServoReading" and servo["encoding"] == "json"
    assert len(reading["positions_rad"]) == 3 and reading["stopped"] is False
