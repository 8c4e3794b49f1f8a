"""A minimal Foxglove WebSocket client for the tests: the SDK's own protocol, decoded as Foxglove would.

The SDK's server (foxglove-sdk 0.30) speaks the subprotocol ``foxglove.sdk.v1`` (the successor of
``foxglove.websocket.v1``: the same JSON control messages and binary frames): ``serverInfo``, then
``advertise`` with each channel's schema; the client ``subscribe``s, and every message comes as a
binary frame ``0x01, subscription id (u32 LE), log time (u64 LE), payload``. Protobuf payloads are
decoded with the protobuf runtime from the FileDescriptorSet the channel advertised (what the
Foxglove app does), JSON ones with ``json``: nothing of the view's own code is used to read them.
"""

from __future__ import annotations

import asyncio
import base64
import json
import struct

import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

SUBPROTOCOL = "foxglove.sdk.v1"


def _decoder(channel: dict):
    if channel["encoding"] == "json":
        return lambda payload: json.loads(payload)
    assert channel["encoding"] == "protobuf", channel
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))
    return cls.FromString


class Client:
    """One connection: ``channels`` by topic once advertised; ``subscribe`` then ``next_message``."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.channels: dict[str, dict] = {}
        self._by_sub: dict[int, tuple[str, object]] = {}
        self.server_info: dict | None = None

    @classmethod
    async def connect(cls, url: str) -> Client:
        ws = await websockets.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=5)
        return cls(ws)

    async def wait_channels(self, topics, timeout_s: float = 5.0) -> None:
        async def until():
            while not set(topics) <= set(self.channels):
                msg = json.loads(await self.ws.recv())
                if msg["op"] == "serverInfo":
                    self.server_info = msg
                elif msg["op"] == "advertise":
                    for c in msg["channels"]:
                        self.channels[c["topic"]] = c
        await asyncio.wait_for(until(), timeout_s)

    async def subscribe(self, topics) -> None:
        subs = []
        for topic in topics:
            sub_id = len(self._by_sub) + 1
            channel = self.channels[topic]
            self._by_sub[sub_id] = (topic, _decoder(channel))
            subs.append({"id": sub_id, "channelId": channel["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def next_message(self, timeout_s: float = 5.0) -> tuple[str, int, object]:
        """(topic, log time ns, decoded message) of the next message frame (control messages skipped)."""
        async def until():
            while True:
                data = await self.ws.recv()
                if isinstance(data, bytes) and data[0] == 0x01:
                    sub_id, log_time = struct.unpack_from("<IQ", data, 1)
                    topic, decode = self._by_sub[sub_id]
                    return topic, log_time, decode(data[13:])
        return await asyncio.wait_for(until(), timeout_s)

    async def close(self) -> None:
        await self.ws.close()
