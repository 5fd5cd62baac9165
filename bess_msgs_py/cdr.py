"""CDR wire form of ``std_msgs/msg/Float64MultiArray`` with numpy (pure Python, no ROS).

The round topics carry many small labelled arrays per iteration. Building an rclpy message object and
letting the type support convert and serialise it costs about as much CPU as the DDS transfer itself,
so the nodes publish the serialised bytes (``Publisher.publish(bytes)``) and subscribe with
``raw=True``. The bytes are exactly what rclpy/rosbags serialise (a test checks both), so any ROS 2
tool still sees an ordinary ``Float64MultiArray``.

Layout (XCDR1, little endian, alignment relative to the byte after the 4-byte encapsulation header)::

    00 01 00 00                                     encapsulation: CDR_LE
    uint32 n_dims
      n_dims x { uint32 len(label)+1, label, NUL, pad to 4, uint32 size, uint32 stride }
    uint32 data_offset
    uint32 n_data, pad to 8, n_data x float64
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from bess_msgs_py.errors import MalformedCdrError

CDR_LE_HEADER = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_U32X2 = struct.Struct("<II")
_HEADER = len(CDR_LE_HEADER)


__all__ = ["ArrayView", "Dims", "MalformedCdrError", "decode", "encode"]


Dims = tuple[tuple[str, int, int], ...]  # (label, size, stride) of each MultiArrayDimension


@dataclass(frozen=True)
class ArrayView:
    """A decoded ``Float64MultiArray``: its dimensions as (label, size, stride), data_offset and data."""

    dims: Dims
    data_offset: int
    data: np.ndarray


@dataclass(frozen=True)
class _Plan:
    """What one layout's prefix parsed to: reused for every message that starts with the same bytes."""

    prefix: bytes
    dims: Dims
    data_offset: int
    data_pos: int
    n_data: int


# message length -> the plan of the last message of that length (a topic's layout rarely changes, and
# the length nearly identifies it); a hit still compares the whole prefix byte for byte
_PLANS: dict[int, _Plan] = {}
_MAX_PLANS = 256


def _pad(pos: int, align: int) -> int:
    """Padding bytes that bring payload offset ``pos`` (after the header) to a multiple of ``align``."""
    return -pos % align


@lru_cache(maxsize=256)
def _prefix(dims: Dims, data_offset: int) -> bytes:
    """Header + layout bytes for one dimension list (cached: a topic's layout rarely changes)."""
    out = bytearray(CDR_LE_HEADER)
    out += _U32.pack(len(dims))
    for label, size, stride in dims:
        text = label.encode("utf-8") + b"\x00"
        out += _U32.pack(len(text)) + text
        out += b"\x00" * _pad(len(out) - _HEADER, 4)
        out += _U32X2.pack(size, stride)
    out += _U32.pack(data_offset)
    return bytes(out)


def encode(dims: Dims, data: np.ndarray, data_offset: int = 0) -> bytes:
    """Serialise a Float64MultiArray with ``dims`` = ((label, size, stride), ...) and float64 ``data``."""
    prefix = _prefix(dims, data_offset)
    values = np.ascontiguousarray(data, dtype="<f8")
    count = _U32.pack(len(values))
    pad = b"\x00" * _pad(len(prefix) - _HEADER + 4, 8) if len(values) else b""
    return b"".join((prefix, count, pad, values.tobytes()))


def decode(raw: bytes | bytearray | memoryview) -> ArrayView:
    """Parse serialised Float64MultiArray bytes; raise :class:`MalformedCdrError` if they are not one."""
    raw = bytes(raw) if not isinstance(raw, bytes) else raw
    plan = _PLANS.get(len(raw))
    if plan is not None and raw.startswith(plan.prefix):
        return ArrayView(plan.dims, plan.data_offset,
                         np.frombuffer(raw, dtype="<f8", count=plan.n_data, offset=plan.data_pos))
    return _parse(raw)


def _parse(raw: bytes) -> ArrayView:
    buf = memoryview(raw)
    if len(buf) < _HEADER + 12:
        raise MalformedCdrError(f"{len(buf)} bytes is too short for a Float64MultiArray")
    if bytes(buf[:2]) != CDR_LE_HEADER[:2]:
        raise MalformedCdrError(f"encapsulation {bytes(buf[:2]).hex()} is not CDR little endian (0001)")
    try:
        pos = _HEADER
        (n_dims,) = _U32.unpack_from(buf, pos)
        pos += 4
        if n_dims > (len(buf) - pos) // 12:
            raise MalformedCdrError(f"{n_dims} dimensions do not fit in {len(buf)} bytes")
        dims = []
        for _ in range(n_dims):
            (n_text,) = _U32.unpack_from(buf, pos)
            pos += 4
            if n_text < 1 or pos + n_text > len(buf) or buf[pos + n_text - 1] != 0:
                raise MalformedCdrError("a dimension label is not a terminated string inside the message")
            label = bytes(buf[pos:pos + n_text - 1]).decode("utf-8")
            pos += n_text
            pos += _pad(pos - _HEADER, 4)
            size, stride = _U32X2.unpack_from(buf, pos)
            pos += 8
            dims.append((label, size, stride))
        (data_offset,) = _U32.unpack_from(buf, pos)
        (n_data,) = _U32.unpack_from(buf, pos + 4)
        pos += 8
        if n_data:
            pos += _pad(pos - _HEADER, 8)
        if pos + 8 * n_data > len(buf):
            raise MalformedCdrError(f"{n_data} values do not fit in {len(buf)} bytes")
        data = np.frombuffer(raw, dtype="<f8", count=n_data, offset=pos)
    except (struct.error, UnicodeDecodeError) as err:
        raise MalformedCdrError(str(err)) from err
    if pos + 8 * n_data == len(raw):
        if len(_PLANS) >= _MAX_PLANS:  # bounded whatever lengths arrive
            _PLANS.clear()
        _PLANS[len(raw)] = _Plan(raw[:pos], tuple(dims), data_offset, pos, n_data)
    return ArrayView(tuple(dims), data_offset, data)
