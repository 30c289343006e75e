"""Foxglove test helpers: the official JSON Schemas from node_modules/@foxglove/schemas, and a
small Foxglove WebSocket client (protocol foxglove.websocket.v1, written from the spec:
https://github.com/foxglove/ws-protocol/blob/main/docs/spec.md), independent of foxglove-sdk.

Subprotocol: foxglove-sdk's server (0.30) accepts only the protocol's new name
``foxglove.sdk.v1`` (the same messages as ``foxglove.websocket.v1``; Foxglove's own bridge 3.x
did the same rename). The client offers both, the new name first, as current Foxglove and
Lichtblick (>= PR #819) do, and checks the server picked one.

Client: text frames are JSON objects with an ``op`` (the server sends ``serverInfo`` then
``advertise`` with its channels, each with id, topic, encoding, schemaName, schema,
schemaEncoding); the client sends ``{"op": "subscribe", "subscriptions": [{"id",
"channelId"}]}``; the server sends binary Message Data frames: opcode 0x01, uint32
subscription id, uint64 receive timestamp (ns), payload, little-endian.
"""

from __future__ import annotations

import asyncio
import functools
import json
import shutil
import struct
import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jsonschema
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCHEMAS_PKG = ROOT / "node_modules" / "@foxglove" / "schemas"
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")


@functools.cache
def official_schemas() -> dict[str, dict[str, Any]]:
    """Every JSON Schema of @foxglove/schemas, by title (``foxglove.SceneUpdate``), read from
    node_modules with node (the package ships them as a JS module). Fails the test when
    node_modules is missing: `npm ci` first (.ci/run does)."""
    index = SCHEMAS_PKG / "dist" / "jsonschema" / "index.js"
    node = shutil.which("node")
    if not index.exists() or node is None:
        pytest.fail(f"{index} (and node) needed: run `npm ci` in {ROOT}")
    out = subprocess.run(
        [node, "-e", f"process.stdout.write(JSON.stringify(require({json.dumps(str(index))})))"],
        capture_output=True, text=True, check=True, timeout=60,
    )  # fmt: skip
    return {s["title"]: s for s in json.loads(out.stdout).values()}


def official_version() -> str:
    return str(json.loads((SCHEMAS_PKG / "package.json").read_text())["version"])


def validate(schema_name: str, obj: Any) -> None:
    """Validate ``obj`` against the official schema (jsonschema raises on the first error)."""
    schema = official_schemas()[schema_name]
    jsonschema.Draft202012Validator(schema).validate(obj)


def errors(schema_name: str, obj: Any) -> list[str]:
    """All validation errors of ``obj`` against the official schema (empty: valid)."""
    v = jsonschema.Draft202012Validator(official_schemas()[schema_name])
    return [f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in v.iter_errors(obj)]


@dataclass
class Received:
    """One Message Data frame."""

    topic: str
    timestamp_ns: int
    payload: bytes

    def json(self) -> Any:
        return json.loads(self.payload)


@dataclass
class FoxgloveClient:
    """What a client saw: serverInfo, advertised channels (id -> channel) and messages."""

    subprotocol: str = ""
    server_info: dict[str, Any] = field(default_factory=dict)
    channels: dict[int, dict[str, Any]] = field(default_factory=dict)
    messages: list[Received] = field(default_factory=list)

    def channel(self, topic: str) -> dict[str, Any] | None:
        return next((c for c in self.channels.values() if c["topic"] == topic), None)

    def on(self, topic: str) -> list[Received]:
        return [m for m in self.messages if m.topic == topic]


async def _session(
    url: str,
    topics: Callable[[FoxgloveClient], set[str]],
    done: Callable[[FoxgloveClient], bool],
    timeout_s: float,
) -> FoxgloveClient:
    import websockets

    client = FoxgloveClient()
    sub_topic: dict[int, str] = {}
    subscribed: set[int] = set()
    async with websockets.connect(url, subprotocols=list(SUBPROTOCOLS), open_timeout=timeout_s,
                                  max_size=None) as ws:  # fmt: skip
        assert ws.subprotocol in SUBPROTOCOLS
        client.subprotocol = ws.subprotocol
        async with asyncio.timeout(timeout_s):
            while not done(client):
                frame = await ws.recv()
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "serverInfo":
                        client.server_info = msg
                    elif msg["op"] == "advertise":
                        for ch in msg["channels"]:
                            client.channels[ch["id"]] = ch
                    elif msg["op"] == "unadvertise":
                        for cid in msg["channelIds"]:
                            client.channels.pop(cid, None)
                    wanted = [c for c in client.channels.values()
                              if c["topic"] in topics(client) and c["id"] not in subscribed]  # fmt: skip
                    if wanted:
                        subs = []
                        for ch in wanted:
                            sid = len(sub_topic) + 1
                            sub_topic[sid] = ch["topic"]
                            subscribed.add(ch["id"])
                            subs.append({"id": sid, "channelId": ch["id"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                else:
                    op, sid, ts = _HEADER.unpack_from(frame)
                    if op == MESSAGE_DATA:
                        payload = bytes(frame[_HEADER.size :])
                        client.messages.append(Received(sub_topic[sid], ts, payload))
    return client


def collect(
    url: str,
    topics: Callable[[FoxgloveClient], set[str]],
    done: Callable[[FoxgloveClient], bool],
    timeout_s: float = 30.0,
) -> FoxgloveClient:
    """Connect to ``url``, subscribe every advertised channel whose topic is in
    ``topics(client)`` and collect until ``done(client)`` (TimeoutError after timeout_s, a
    hang guard)."""
    return asyncio.run(_session(url, topics, done, timeout_s))
