"""Packed repeated fields encoded straight from numpy arrays.

Filling a repeated field element by element costs about a microsecond a value in Python; a
2-million-point scan would spend seconds there. These functions write the protobuf wire format of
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


# ---- decoding ------------------------------------------------------------------------------


class WireError(ValueError):
    """Bytes this decoder does not handle (the caller falls back to protobuf's parser)."""


def _read_varint(data: bytes, pos: int):
    value = shift = 0
    while True:
        if pos >= len(data) or shift > 63:
            raise WireError("truncated or overlong varint")
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def unpack_varints(payload: bytes) -> np.ndarray:
    """The values (uint64) of a packed varint payload."""
    b = np.frombuffer(payload, dtype=np.uint8)
    if b.size == 0:
        return np.zeros(0, dtype=np.uint64)
    ends = np.flatnonzero(b < 0x80)
    if ends.size == 0 or ends[-1] != b.size - 1:
        raise WireError("a packed varint field ends mid-value")
    if ends.size == b.size:  # every value one byte
        return b.astype(np.uint64)
    starts = np.empty_like(ends)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    lengths = ends - starts + 1
    if lengths.max() > 10:
        raise WireError("overlong varint")
    pos = np.arange(b.size) - np.repeat(starts, lengths)
    groups = (b & 0x7F).astype(np.uint64) << (7 * pos).astype(np.uint64)
    # The groups of one value occupy disjoint bits, so their sum is their bitwise or.
    return np.add.reduceat(groups, starts)


def decode(data: bytes, repeated: dict, scalars: tuple) -> dict:
    """Decodes one message's packed repeated fields into numpy arrays and its varint scalars.

    ``repeated`` maps a field number to ``"<f4"``, ``"<f8"``, ``"uint"`` or ``"int32"``;
    ``scalars`` lists varint scalar field numbers. Returns {field: array or int}; absent fields
    are empty arrays or 0. Raises WireError for anything else (an unpacked repeated field, an
    unknown wire type), so the caller can fall back to protobuf's parser.
    """
    chunks = {f: [] for f in repeated}
    out = {f: 0 for f in scalars}
    pos, n = 0, len(data)
    view = memoryview(data)
    while pos < n:
        tag, pos = _read_varint(data, pos)
        number, wire_type = tag >> 3, tag & 7
        if wire_type == 0:
            value, pos = _read_varint(data, pos)
            if number in repeated:
                raise WireError(f"field {number} is not packed")
            if number in out:
                out[number] = value
        elif wire_type == _LENGTH_DELIMITED:
            length, pos = _read_varint(data, pos)
            if pos + length > n:
                raise WireError("truncated field")
            if number in chunks:
                chunks[number].append(view[pos:pos + length])
            pos += length
        elif wire_type == 1:
            pos += 8
        elif wire_type == 5:
            pos += 4
        else:
            raise WireError(f"wire type {wire_type}")
    if pos != n:
        raise WireError("truncated message")
    for number, kind in repeated.items():
        payload = b"".join(chunks[number])
        if kind in ("<f4", "<f8"):
            if len(payload) % np.dtype(kind).itemsize:
                raise WireError(f"field {number}: a partial value")
            out[number] = np.frombuffer(payload, dtype=kind).astype(kind[1:], copy=True)
        else:
            v = unpack_varints(payload)
            # int32 negatives travel sign-extended to 64 bits; the low 32 bits are the value.
            out[number] = v.astype(np.int64).astype(np.int32) if kind == "int32" else v
    return out
