"""Read viser's websocket frames: what a browser was sent, for tests and benchmarks.

A server->client frame (viser 1.x, ``viser.infra._infra._message_producer``) is::

    [8 bytes] length of the msgpack payload (little-endian uint64)
    [8 bytes] length of its zstd-compressed form
    [N bytes] zstd-compressed msgpack {"messages": [...], "timestampSec",
              "binaryBufferLengths": [...]}
    then the numpy buffers, each 8-byte aligned, referenced from the messages by
    placeholders {"__binary_index": i, "dtype": ..., "shape": ...}

:func:`decode_frame` returns the messages as dicts (``type`` names the message class);
binary placeholders are replaced by their byte length and dtype (``{"nbytes": n,
"dtype": "<f4"}``) so that a reader sees sizes without copying point data.
"""

from __future__ import annotations

from typing import Any

import msgspec
import zstandard


def decode_frame(frame: bytes) -> list[dict[str, Any]]:
    """The messages of one server->client frame (see the module docstring)."""
    if len(frame) < 16:
        raise ValueError(f"not a viser frame: {len(frame)} bytes")
    size = int.from_bytes(frame[0:8], "little")
    compressed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + compressed], size)
    payload = msgspec.msgpack.decode(inner)
    lengths = payload.get("binaryBufferLengths", [])
    return [_placeholders(m, lengths) for m in payload["messages"]]


def _placeholders(obj: Any, lengths: list[int]) -> Any:
    if isinstance(obj, dict):
        if "__binary_index" in obj and "dtype" in obj:
            return {"nbytes": lengths[obj["__binary_index"]], "dtype": obj["dtype"]}
        return {k: _placeholders(v, lengths) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_placeholders(v, lengths) for v in obj]
    return obj


def node_names(messages: list[dict[str, Any]]) -> set[str]:
    """Names of the scene nodes that ``messages`` create or update."""
    return {m["name"] for m in messages if isinstance(m.get("name"), str) and "type" in m}


def buffer_sizes(
    messages: list[dict[str, Any]], prop: str = "points", prefix: str = "/"
) -> dict[str, int]:
    """Bytes of the ``prop`` buffer sent per node under ``prefix``, from a new node's props
    or an update (the latest per node)."""
    out: dict[str, int] = {}
    for m in messages:
        name = m.get("name")
        if not isinstance(name, str) or not name.startswith(prefix):
            continue
        buffer = (m.get("props") or m.get("updates") or {}).get(prop)
        if isinstance(buffer, dict) and "nbytes" in buffer:
            out[name] = buffer["nbytes"]
    return out


def point_counts(messages: list[dict[str, Any]], prefix: str = "/map/") -> dict[str, int]:
    """Point cloud sizes sent per node under ``prefix``: ``points`` is float32 xyz, 12 bytes
    a point."""
    return {name: n // 12 for name, n in buffer_sizes(messages, "points", prefix).items()}


def removed_names(messages: list[dict[str, Any]]) -> set[str]:
    """Names of the scene nodes that ``messages`` remove."""
    return {m["name"] for m in messages if m.get("type") == "RemoveSceneNodeMessage"}
