"""A small Foxglove WebSocket client for tests: advertised channels, subscriptions, message data.

It speaks the protocol the ``foxglove-sdk`` server speaks (subprotocol ``foxglove.sdk.v1``):
JSON text frames (``serverInfo``, ``advertise``, ``subscribe``) and binary message frames
(opcode 1, subscription id u32, log time u64, payload), on loopback only.
"""

from __future__ import annotations

import asyncio
import json
import struct
from collections.abc import Iterable
from types import TracebackType
from typing import Any, Self

import websockets

SUBPROTOCOL = "foxglove.sdk.v1"


def decoder(schema_name: str, schema: bytes) -> Any:
    """The protobuf message class of a well-known schema, from the channel's descriptor set."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class FoxgloveClient:
    def __init__(self, url: str) -> None:
        self.url = url
        self.channels: dict[str, dict[str, Any]] = {}  # topic -> advertised channel
        self.server_info: dict[str, Any] = {}
        self._ws: Any = None
        self._subs: dict[int, str] = {}
        self._next = 1
        self._resent = 0

    async def __aenter__(self) -> Self:
        self._ws = await websockets.connect(self.url, subprotocols=[SUBPROTOCOL], max_size=None)  # type: ignore[list-item]
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self._ws.close()

    async def subscribe(self, topics: Iterable[str]) -> None:
        subs = []
        for topic in topics:
            sid, self._next = self._next, self._next + 1
            self._subs[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        await self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def _subscribe_again(self, status: dict[str, Any]) -> None:
        """The server sends a channel's advertisement before it takes subscriptions to it (its
        client's channel table is filled after the send): a subscription in between is refused
        with "Unknown channel ID: N". Subscribe again (a few times at most)."""
        message = str(status.get("message", ""))
        prefix = "Unknown channel ID: "
        if not message.startswith(prefix) or self._resent >= 5:
            return
        cid = int(message[len(prefix) :])
        topic = next((t for t, c in self.channels.items() if c["id"] == cid), None)
        if topic is None:  # not advertised (any more): the refusal stands
            return
        self._resent += 1
        sid = next(i for i, t in self._subs.items() if t == topic)
        await asyncio.sleep(0.05)
        await self._ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sid, "channelId": cid}]}))

    async def until_advertised(self, topics: Iterable[str], timeout_s: float) -> None:
        wanted = set(topics)
        async with asyncio.timeout(timeout_s):
            while not wanted <= set(self.channels):
                await self.next_frame()

    async def next_frame(self) -> tuple[str, int, bytes] | None:
        """Read one frame: a message (topic, log time, payload), or None for a JSON one."""
        frame = await self._ws.recv()
        if isinstance(frame, str):
            doc = json.loads(frame)
            if doc.get("op") == "advertise":
                for c in doc["channels"]:
                    self.channels[c["topic"]] = c
            elif doc.get("op") == "serverInfo":
                self.server_info = doc
            elif doc.get("op") == "status":
                await self._subscribe_again(doc)
            elif doc.get("op") == "unadvertise":
                ids = set(doc["channelIds"])
                self.channels = {t: c for t, c in self.channels.items() if c["id"] not in ids}
            self.last_json = doc
            return None
        if frame[0] != 1:
            return None
        sid, log_time = struct.unpack_from("<IQ", frame, 1)
        return self._subs.get(sid, "?"), log_time, bytes(frame[13:])

    async def next_message(self, timeout_s: float) -> tuple[str, int, bytes]:
        async with asyncio.timeout(timeout_s):
            while True:
                m = await self.next_frame()
                if m is not None:
                    return m

    def decode(self, topic: str, payload: bytes) -> Any:
        c = self.channels[topic]
        if c["encoding"] == "json":
            return json.loads(payload)
        import base64

        cls = decoder(c["schemaName"], base64.b64decode(c["schema"]))
        return cls.FromString(payload)
