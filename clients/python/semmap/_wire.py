"""Packed repeated fields encoded straight from numpy arrays.

Filling a repeated field element by element costs about a microsecond a value in Python; a
2-million-point scan would spend seconds there. These helpers write the protobuf wire format of
one packed field (tag, length, payload) with numpy, and the caller merges the bytes into a
message with ``MergeFromString``, which parses them in C. Little-endian byte order is the wire
format's, so fixed-width payloads are ``astype('<f4')`` / ``astype('<f8')`` bytes; varint fields
(uint32, sint32) are encoded with vectorised shifts.
"""

import numpy as np

_LENGTH_DELIMITED = 2


def _varint(value: int) -> bytes:
    """One varint (non-negative Python int)."""
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _varints(values: np.ndarray) -> bytes:
    """The concatenated varints of an array of non-negative integers (< 2**64)."""
    v = np.ascontiguousarray(values, dtype=np.uint64)
    if v.size == 0:
        return b""
    top = int(v.max())
    if top < 0x80:  # the common case of class ids: one byte each
        return v.astype(np.uint8).tobytes()
    # Bytes per value: 1 plus one for every 7 bits beyond the first 7.
    nbytes = np.ones(v.shape, dtype=np.int64)
    for k in range(1, (top.bit_length() + 6) // 7):
        nbytes += v >= np.uint64(1 << (7 * k))
    starts = np.zeros(v.shape, dtype=np.int64)
    np.cumsum(nbytes[:-1], out=starts[1:])
    out = np.empty(int(starts[-1] + nbytes[-1]), dtype=np.uint8)
    for k in range(int(nbytes.max())):
        has = nbytes > k
        group = (v[has] >> np.uint64(7 * k)) & np.uint64(0x7F)
        more = np.where(nbytes[has] > k + 1, np.uint64(0x80), np.uint64(0))
        out[starts[has] + k] = (group | more).astype(np.uint8)
    return out.tobytes()


def _field(number: int, payload: bytes) -> bytes:
    if not payload:
        return b""  # proto3 omits an empty packed field
    return _varint((number << 3) | _LENGTH_DELIMITED) + _varint(len(payload)) + payload


def packed_float(number: int, values: np.ndarray) -> bytes:
    """A ``repeated float [packed]`` field."""
    return _field(number, np.ascontiguousarray(values, dtype="<f4").tobytes())


def packed_double(number: int, values: np.ndarray) -> bytes:
    """A ``repeated double [packed]`` field."""
    return _field(number, np.ascontiguousarray(values, dtype="<f8").tobytes())


def packed_uint32(number: int, values: np.ndarray) -> bytes:
    """A ``repeated uint32 [packed]`` field; values must lie in [0, 2**32)."""
    return _field(number, _varints(values))


def packed_sint32(number: int, values: np.ndarray) -> bytes:
    """A ``repeated sint32 [packed]`` field (zigzag encoded); values must fit in int32."""
    v = np.asarray(values, dtype=np.int64)
    zigzag = ((v << 1) ^ (v >> 63)).astype(np.uint64)
    return _field(number, _varints(zigzag))


def length_delimited(number: int, payload: bytes) -> bytes:
    """A ``bytes`` field (or an embedded message's serialisation)."""
    return _field(number, payload)
