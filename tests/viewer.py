"""A minimal Foxglove WebSocket viewer: subscribe to one topic and hand over its messages.

What the Foxglove app and Lichtblick do first, and all that robotd's tests and benchmarks
need of a viewer: connect with the ``foxglove.sdk.v1`` subprotocol, wait for the channel to
be advertised, subscribe, and pass each binary message-data frame on with its log time.
"""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import threading
from collections.abc import Callable
from typing import Any

import websockets

SUBPROTOCOL = "foxglove.sdk.v1"
_MESSAGE_DATA = 0x01


def protobuf_decoder(schema_b64: str, name: str) -> Any:
    """The protobuf message class for an advertised schema (a base64 FileDescriptorSet)."""
    return protobuf_class(base64.b64decode(schema_b64), name)


def protobuf_class(schema: bytes, name: str) -> Any:
    """The protobuf message class ``name`` of a serialised FileDescriptorSet (an advertised
    schema, decoded, or an MCAP file's recorded one)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    files = descriptor_pb2.FileDescriptorSet.FromString(schema)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


async def view(
    port: int,
    topic: str,
    on_message: Callable[[int, bytes, dict[str, Any]], None],
    stop: threading.Event,
    subscribed: threading.Event | None = None,
) -> None:
    """Until ``stop`` is set: ``on_message(log_time_ns, payload, channel)`` for each message."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL]) as ws:  # type: ignore[list-item]
        channel: dict[str, Any] = {}
        while not stop.is_set():
            try:
                raw = await asyncio.wait_for(ws.recv(), 0.2)
            except TimeoutError:
                continue
            except websockets.ConnectionClosed:
                break
            if isinstance(raw, str):
                message = json.loads(raw)
                if message.get("op") == "advertise" and not channel:
                    for advertised in message["channels"]:
                        if advertised["topic"] == topic:
                            channel = advertised
                            request = {
                                "op": "subscribe",
                                "subscriptions": [{"id": 1, "channelId": advertised["id"]}],
                            }
                            await ws.send(json.dumps(request))
                            if subscribed is not None:
                                subscribed.set()
                continue
            if raw[0] == _MESSAGE_DATA and channel:
                (log_time,) = struct.unpack_from("<Q", raw, 5)  # opcode, subscription id, time
                on_message(log_time, raw[13:], channel)
