"""The protobuf wire format, the little of it io needs: walk the fields of a message in a buffer
without parsing it (to map large payloads in place), and write the key and length of a field."""

from __future__ import annotations

from collections.abc import Iterator

# field numbers in onnx.proto: ModelProto.graph, GraphProto.initializer, TensorProto.raw_data
MODEL_GRAPH, GRAPH_INITIALIZER, TENSOR_RAW_DATA = 7, 5, 9


def read_varint(buf, pos: int) -> tuple[int, int]:
    """The varint at buf[pos] and the position after it."""
    result = shift = 0
    while True:
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def fields(buf, start: int, end: int) -> Iterator[tuple[int, int, int, int, int]]:
    """(field number, wire type, field start, value start, value end) of each field in buf[start:end]."""
    pos = start
    while pos < end:
        fstart = pos
        key, pos = read_varint(buf, pos)
        num, wt = key >> 3, key & 7
        vstart = pos
        if wt == 0:
            _, pos = read_varint(buf, pos)
        elif wt == 1:
            pos += 8
        elif wt == 2:
            n, vstart = read_varint(buf, pos)
            pos = vstart + n
        elif wt == 5:
            pos += 4
        else:
            raise ValueError(f"wire type {wt}")
        if pos > end or num == 0:
            raise ValueError("truncated")
        yield num, wt, fstart, vstart, pos


def key_len(field: int, n: int) -> bytes:
    """The key and length that start a length-delimited field of n bytes."""
    return varint((field << 3) | 2) + varint(n)


def varint(n: int) -> bytes:
    """n as a protobuf varint."""
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)
