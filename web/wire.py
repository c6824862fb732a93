"""Read viser's websocket frames: what a browser was sent, for tests and benchmarks.

A server->client frame (viser 1.x, ``viser.infra._infra._message_producer``) is::

    [8 bytes] length of the msgpack payload (little-endian uint64)
    [8 bytes] length of its zstd-compressed form
    [N bytes] zstd-compressed msgpack {"messages": [...], "timestampSec",
              "binaryBufferLengths": [...]}
    then the numpy buffers, each 8-byte aligned, referenced from the messages by
    placeholders {"__binary_index": i, "dtype": ..., "shape": ...}

:func:`decode_frame` returns the messages as dicts (``type`` names the message class);
binary placeholders are replaced by their byte length (``{"nbytes": n, "shape": ...}``)
so that a reader sees sizes without copying point data, or, with ``arrays=True``, by the
numpy arrays themselves (buffer i starts at the next multiple of 8 bytes after buffer
i - 1, the first after the compressed payload).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import msgspec
import numpy as np
import zstandard


def decode_frame(frame: bytes, arrays: bool = False) -> list[dict[str, Any]]:
    """The messages of one server->client frame (see the module docstring)."""
    if len(frame) < 16:
        raise ValueError(f"not a viser frame: {len(frame)} bytes")
    size = int.from_bytes(frame[0:8], "little")
    compressed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + compressed], size)
    payload = msgspec.msgpack.decode(inner)
    lengths = payload.get("binaryBufferLengths", [])
    buffers = None
    if arrays:
        buffers, offset = [], 16 + compressed
        for n in lengths:
            offset += -offset % 8
            buffers.append(frame[offset : offset + n])
            offset += n
    return [_placeholders(m, lengths, buffers) for m in payload["messages"]]


def _placeholders(obj: Any, lengths: list[int], buffers: list[bytes] | None) -> Any:
    if isinstance(obj, dict):
        if "__binary_index" in obj and "dtype" in obj:
            i = obj["__binary_index"]
            if buffers is not None:
                return np.frombuffer(buffers[i], dtype=obj["dtype"]).reshape(obj.get("shape"))
            return {"nbytes": lengths[i], "shape": obj.get("shape")}
        return {k: _placeholders(v, lengths, buffers) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_placeholders(v, lengths, buffers) for v in obj]
    return obj


def node_names(messages: list[dict[str, Any]]) -> set[str]:
    """Names of the scene nodes that ``messages`` create or update."""
    return {m["name"] for m in messages if isinstance(m.get("name"), str) and "type" in m}


def _cloud_points(messages: list[dict[str, Any]], prefix: str) -> Iterator[tuple[str, Any]]:
    """(name, ``points`` value) of each point cloud message under ``prefix``: a new
    cloud's props or an update's."""
    for m in messages:
        name = m.get("name")
        if isinstance(name, str) and name.startswith(prefix):
            points = (m.get("props") or m.get("updates") or {}).get("points")
            if points is not None:
                yield name, points


def point_counts(messages: list[dict[str, Any]], prefix: str = "/map/") -> dict[str, int]:
    """Point cloud sizes sent per node under ``prefix`` (float32 xyz, 12 bytes a point)."""
    return {
        name: points["nbytes"] // 12
        for name, points in _cloud_points(messages, prefix)
        if isinstance(points, dict) and "nbytes" in points
    }


def point_clouds(messages: list[dict[str, Any]], prefix: str = "/map/") -> dict[str, np.ndarray]:
    """The positions (N, 3) sent per point cloud node under ``prefix``, from messages
    decoded with ``arrays=True``."""
    return {
        name: points.reshape(-1, 3)
        for name, points in _cloud_points(messages, prefix)
        if isinstance(points, np.ndarray)
    }


def buffer_sizes(messages: list[dict[str, Any]], prefix: str = "/") -> dict[str, int]:
    """Bytes of the ``points`` buffer sent per node under ``prefix`` (point clouds, line
    segments: float32 (N, 2, 3), 24 bytes a segment), the latest per node."""
    return {
        name: points["nbytes"]
        for name, points in _cloud_points(messages, prefix)
        if isinstance(points, dict) and "nbytes" in points
    }


def removed_names(messages: list[dict[str, Any]]) -> set[str]:
    """Names of the scene nodes that ``messages`` remove."""
    return {m["name"] for m in messages if m.get("type") == "RemoveSceneNodeMessage"}
