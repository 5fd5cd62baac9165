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
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from bess_msgs_py.errors import MalformedCdrError

CDR_LE_HEADER = b"\x00\x01\x00\x00"
TAG_LABEL = "mac:"  # a dimension label of an authentication tag (bess_msgs_py.auth)
TAG_VARIABLE = 32  # its last 32 characters (the tag's hex digits: 128 bits) change from message to message
_U32 = struct.Struct("<I")
_U32X2 = struct.Struct("<II")
_HEADER = len(CDR_LE_HEADER)


__all__ = ["ArrayView", "Dims", "MalformedCdrError", "Tag", "decode", "decode_tag", "decode_tags", "encode",
           "tagged_frame"]


Dims = tuple[tuple[str, int, int], ...]  # (label, size, stride) of each MultiArrayDimension


@dataclass(frozen=True)
class ArrayView:
    """A decoded ``Float64MultiArray``: its dimensions as (label, size, stride), data_offset and data."""

    dims: Dims
    data_offset: int
    data: np.ndarray


@dataclass(frozen=True)
class _Plan:
    """What one layout's prefix parsed to: reused for every message that starts with the same bytes (its
    ``segments``, outside the tags' digits)."""

    dims: Dims
    data_offset: int
    data_pos: int
    n_data: int
    # authentication tags (``mac:`` dims, :mod:`bess_msgs_py.auth`) differ in their last 64 label bytes
    # from message to message: (dim index, label without them, start, end of those bytes in the prefix)
    tags: tuple[tuple[int, str, int, int], ...] = ()
    data_dims: Dims = ()  # the dims before trailing tags (one tuple per plan: decoders may test it by identity)
    # the prefix's fixed pieces, (offset, bytes) between the tags' digits: a message of this layout has them all
    segments: tuple[tuple[int, bytes], ...] = field(default=(), compare=False)
    # label head of each trailing tag -> (start, end) of its digits (the first tag of a head, as decode_tags lists)
    tag_at: dict[str, tuple[int, int]] = field(default_factory=dict, compare=False, hash=False)


# message length -> the plans of the last few layouts of that length, newest first (a topic's layout
# rarely changes, and the length nearly identifies it: several topics of one length differ by their
# labels, e.g. their tags' receivers); a hit still compares the whole prefix byte for byte
_PLANS: dict[int, list[_Plan]] = {}
_MAX_PLANS = 256  # lengths
_PLANS_PER_LENGTH = 8


def _pad(pos: int, align: int) -> int:
    """Padding bytes that bring payload offset ``pos`` (after the header) to a multiple of ``align``."""
    return -pos % align


def _dim_chunk(label: str, size: int, stride: int) -> bytes:
    """One MultiArrayDimension: each starts 4-aligned and ends 4-aligned, so its bytes do not depend on
    where it sits in the message."""
    text = label.encode("utf-8") + b"\x00"
    return _U32.pack(len(text)) + text + b"\x00" * _pad(len(text), 4) + _U32X2.pack(size, stride)


@lru_cache(maxsize=256)
def _dim_chunks(dims: Dims) -> bytes:
    """The dimension list's bytes (cached: a topic's data layout rarely changes)."""
    return b"".join(_dim_chunk(*d) for d in dims)


def encode(dims: Dims, data: np.ndarray, data_offset: int = 0) -> bytes:
    """Serialise a Float64MultiArray with ``dims`` = ((label, size, stride), ...) and float64 ``data``.

    The dims' bytes are cached (a topic's layout rarely changes); authentication tags, new in every
    message, are joined into the fixed bytes of :func:`tagged_frame` instead (``Authenticator.sign``)."""
    return _assemble(len(dims), _dim_chunks(dims), data_offset, np.ascontiguousarray(data, dtype="<f8"))


def _assemble(n_dims: int, body: bytes, data_offset: int, values: np.ndarray) -> bytes:
    prefix = b"".join((CDR_LE_HEADER, _U32.pack(n_dims), body, _U32.pack(data_offset)))
    count = _U32.pack(len(values))
    pad = b"\x00" * _pad(len(prefix) - _HEADER + 4, 8) if len(values) else b""
    return b"".join((prefix, count, pad, values.tobytes()))


Tag = tuple[str, bytes]  # an authentication tag: its label head "mac:<receiver>:<run id>:" and its hex digits


@lru_cache(maxsize=1024)
def _tag_parts(head: str) -> tuple[bytes, bytes]:
    """The bytes of a tag dimension with label head ``head`` before and after its TAG_VARIABLE hex digits."""
    chunk = _dim_chunk(head + "0" * TAG_VARIABLE, 0, 0)
    start = 4 + len(head.encode("utf-8"))
    return chunk[:start], chunk[start + TAG_VARIABLE:]


@lru_cache(maxsize=256)
def tagged_frame(dims: Dims, heads: tuple[str, ...], n_values: int) -> tuple[bytes, ...]:
    """The fixed bytes of a message of ``dims`` (no tags among them) and ``n_values`` float64 values with one tag
    dimension per label head appended: ``len(heads) + 1`` pieces, which the tags' hex digits go between and
    the values' bytes after (cached: a topic's layout and receivers rarely change)."""
    if not heads:
        raise ValueError("tagged_frame: expected at least one tag")
    before, after = zip(*(_tag_parts(head) for head in heads), strict=True)
    prefix = b"".join((CDR_LE_HEADER, _U32.pack(len(dims) + len(heads)), _dim_chunks(dims), before[0]))
    middle = [a + b for a, b in zip(after[:-1], before[1:], strict=True)]
    tail = after[-1] + _U32.pack(0)  # data_offset
    size = len(prefix) + sum(len(m) for m in middle) + len(tail) + TAG_VARIABLE * len(heads) - _HEADER
    tail += _U32.pack(n_values) + (b"\x00" * _pad(size + 4, 8) if n_values else b"")
    return (prefix, *middle, tail)


def _plan_of(raw: bytes) -> _Plan | None:
    """The plan of an earlier message whose prefix ``raw`` repeats (outside the tags' digits), if any."""
    for plan in _PLANS.get(len(raw), ()):
        for pos, piece in plan.segments:
            if not raw.startswith(piece, pos):
                break
        else:
            return plan
    return None


def _view(plan: _Plan, raw: bytes, dims: Dims) -> ArrayView:
    """The data of ``raw``, a message of the plan's layout, as a view with ``dims``."""
    return ArrayView(dims, plan.data_offset, np.frombuffer(raw, dtype="<f8", count=plan.n_data, offset=plan.data_pos))


def _trailing_tags(plan: _Plan | None) -> bool:
    """Whether the plan's tags are all after its data dims (the layout every tagged message has)."""
    return plan is not None and bool(plan.tags) and plan.tags[0][0] == len(plan.dims) - len(plan.tags)


def decode_tags(raw: bytes | bytearray | memoryview) -> tuple[ArrayView, tuple[Tag, ...]]:
    """:func:`decode` with the trailing authentication tags split off: the view of the data dims only, and
    (label head, hex digit bytes) of each tag. MalformedCdrError if the bytes are not a Float64MultiArray."""
    raw = bytes(raw) if not isinstance(raw, bytes) else raw
    plan = _plan_of(raw)
    if _trailing_tags(plan):
        # the usual case: tags trailing, cut out of the bytes without decoding labels
        return (_view(plan, raw, plan.data_dims), tuple((head, raw[start:end]) for _, head, start, end in plan.tags))
    view = decode(raw)
    data_dims = without_tags(view.dims)
    tags = tuple((label[:-TAG_VARIABLE], label[-TAG_VARIABLE:].encode("utf-8"))
                 for label, _, _ in view.dims[len(data_dims):] if len(label) > TAG_VARIABLE)
    return ArrayView(data_dims, view.data_offset, view.data), tags


def decode_tag(raw: bytes | bytearray | memoryview, head: str) -> tuple[ArrayView, bytes | None, bytes]:
    """:func:`decode_tags`, but of the tags only the digits of the first one with label head ``head`` (None if
    the message has none), and the float64 data's bytes as the message holds them: what a receiver checks (the
    tag covers those bytes), without listing the tags of the others."""
    raw = bytes(raw) if not isinstance(raw, bytes) else raw
    plan = _plan_of(raw)
    if _trailing_tags(plan):
        at = plan.tag_at.get(head)
        return (_view(plan, raw, plan.data_dims), None if at is None else raw[at[0]:at[1]],
                raw[plan.data_pos:plan.data_pos + 8 * plan.n_data])
    view, tags = decode_tags(raw)
    return view, next((digits for h, digits in tags if h == head), None), view.data.tobytes()


def decode(raw: bytes | bytearray | memoryview) -> ArrayView:
    """Parse serialised Float64MultiArray bytes; raise :class:`MalformedCdrError` if they are not one."""
    raw = bytes(raw) if not isinstance(raw, bytes) else raw
    plan = _plan_of(raw)
    if plan is not None:
        dims = plan.dims
        if plan.tags:
            dims = list(dims)
            for index, head, start, end in plan.tags:
                dims[index] = (head + raw[start:end].decode("ascii", "replace"), 0, 0)
            dims = tuple(dims)
        return _view(plan, raw, dims)
    return _parse(raw)


def without_tags(dims: Dims) -> Dims:
    """The dims of the data blocks: the trailing authentication tags left out."""
    n = len(dims)
    while n and dims[n - 1][0].startswith(TAG_LABEL):
        n -= 1
    return dims if n == len(dims) else dims[:n]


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
        tags = []
        for _ in range(n_dims):
            (n_text,) = _U32.unpack_from(buf, pos)
            pos += 4
            if n_text < 1 or pos + n_text > len(buf) or buf[pos + n_text - 1] != 0:
                raise MalformedCdrError("a dimension label is not a terminated string inside the message")
            label = bytes(buf[pos:pos + n_text - 1]).decode("utf-8")
            if label.startswith(TAG_LABEL) and len(label) > TAG_VARIABLE:
                end = pos + n_text - 1
                tags.append((len(dims), label[:-TAG_VARIABLE], end - TAG_VARIABLE, end))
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
        plans = _PLANS.setdefault(len(raw), [])
        all_dims = tuple(dims)
        first_tag = tags[0][0] if tags else len(all_dims)
        prefix, segments, start = raw[:pos], [], 0
        for _, _, tag_start, tag_end in tags:  # the fixed pieces between the tags' digits
            segments.append((start, prefix[start:tag_start]))
            start = tag_end
        segments.append((start, prefix[start:]))
        tag_at: dict[str, tuple[int, int]] = {}
        for _, head, tag_start, tag_end in tags:
            tag_at.setdefault(head, (tag_start, tag_end))
        plans.insert(0, _Plan(all_dims, data_offset, pos, n_data, tuple(tags), all_dims[:first_tag], tuple(segments),
                              tag_at))
        del plans[_PLANS_PER_LENGTH:]
    return ArrayView(tuple(dims), data_offset, data)
