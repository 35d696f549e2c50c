"""Facts about a TensorProto that every job of io needs: element sizes, byte counts, its header
without its values, and every tensor of a model (onnx keeps that walk private)."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import onnx
from google.protobuf.message import Message
from onnx import external_data_helper as ext

from ..errors import SurgeryError

_T = onnx.TensorProto
# element sizes in bits of the types ONNX packs below a byte
_SUB_BYTE = {"INT4": 4, "UINT4": 4, "FLOAT4E2M1": 4, "INT2": 2, "UINT2": 2, "FLOAT6E2M3": 6, "FLOAT6E3M2": 6}
SUB_BYTE_BITS = {getattr(_T, n): b for n, b in _SUB_BYTE.items() if hasattr(_T, n)}
# types whose raw bytes are a numpy array as they are: these are memory-mapped
MAPPABLE = {
    getattr(_T, n) for n in "FLOAT DOUBLE FLOAT16 BOOL INT8 UINT8 INT16 UINT16 INT32 UINT32 INT64 UINT64".split()
}
# the fields of a TensorProto that hold its values (tensor_header drops them)
DATA_FIELDS = set(
    "raw_data external_data data_location float_data int32_data int64_data double_data uint64_data string_data".split()
)


def all_tensors(model: onnx.ModelProto) -> Iterable[onnx.TensorProto]:
    """Every tensor of the model: initializers and attribute tensors, in subgraphs too. The one caller
    of onnx's private walk, so that an onnx release that moves it breaks one line."""
    return ext._get_all_tensors(model)


def subgraphs(node: onnx.NodeProto) -> Iterable[onnx.GraphProto]:
    """The graphs a node's attributes hold (If, Loop, Scan bodies)."""
    for a in node.attribute:
        if a.HasField("g"):
            yield a.g
        yield from a.graphs


def outer_reads(g: onnx.GraphProto) -> set[str]:
    """Names a subgraph reads from its enclosing scope, its own subgraphs' outer references included."""
    local = {i.name for i in g.input} | {t.name for t in g.initializer}
    for n in g.node:
        local.update(n.output)
    out: set[str] = set()
    for n in g.node:
        nested = {x for sub in subgraphs(n) for x in outer_reads(sub)}
        out.update(x for x in list(n.input) + sorted(nested) if x and x not in local)
    return out


def elem_bits(data_type: int) -> int | None:
    """Bits per element of a tensor data type, None for a type this onnx does not know (or UNDEFINED)."""
    if data_type in SUB_BYTE_BITS:
        return SUB_BYTE_BITS[data_type]
    try:
        return 8 * np.dtype(onnx.helper.tensor_dtype_to_np_dtype(data_type)).itemsize
    except (KeyError, TypeError, ValueError):
        return None


def np_dtype(data_type: int) -> np.dtype:
    """The little-endian numpy type of a tensor's raw bytes."""
    return np.dtype(onnx.helper.tensor_dtype_to_np_dtype(data_type)).newbyteorder("<")


def tensor_numel(tensor: onnx.TensorProto) -> int:
    return math.prod(int(d) for d in tensor.dims)


def tensor_nbytes(tensor: onnx.TensorProto) -> int:
    """Bytes the tensor's values take in raw_data or external data (sub-byte types packed)."""
    n = tensor_numel(tensor)
    bits = elem_bits(tensor.data_type)
    if bits is None:
        return n
    return (n * bits + 7) // 8 if tensor.data_type in SUB_BYTE_BITS else n * (bits // 8)


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (or its type), for a one-line error."""
    text = str(exc).strip()
    return text.splitlines()[0][:200] if text else type(exc).__name__


def copy_except(src: Message, dst: Message, skip: set[str]) -> None:
    """Copy the fields of a message but those named in `skip` (without copying the skipped ones)."""
    for fd, value in src.ListFields():
        if fd.name in skip:
            continue
        try:
            if fd.is_repeated:
                getattr(dst, fd.name).extend(value)
            elif fd.message_type is not None:
                getattr(dst, fd.name).CopyFrom(value)
            else:
                setattr(dst, fd.name, value)
        except (UnicodeDecodeError, TypeError, ValueError) as exc:
            raise SurgeryError(
                f"field {fd.name!r} of the model cannot be copied ({first_line(exc)}); is its text valid UTF-8?"
            ) from None


# the fields of a GraphProto that hold its body: model_shell(model, GRAPH_BODY) keeps only the graph's name and notes
GRAPH_BODY = ("node", "initializer", "sparse_initializer", "input", "output", "value_info")


def model_shell(model: onnx.ModelProto, skip: Iterable[str] = ("initializer",)) -> onnx.ModelProto:
    """A copy of the model without the graph fields named in `skip` (which are never copied)."""
    out = onnx.ModelProto()
    copy_except(model, out, {"graph"})
    copy_except(model.graph, out.graph, set(skip))
    return out


def tensor_header(tensor: onnx.TensorProto) -> onnx.TensorProto:
    """The tensor without its values (name, type, dims, doc, metadata)."""
    t = onnx.TensorProto()
    copy_except(tensor, t, DATA_FIELDS)
    return t


def set_raw(tensor: onnx.TensorProto, raw: bytes) -> None:
    """Make a tensor hold `raw` as its values, inline (no external data)."""
    del tensor.external_data[:]
    tensor.data_location = onnx.TensorProto.DEFAULT
    tensor.raw_data = raw


def set_external(tensor: onnx.TensorProto, location: str, offset: int, length: int) -> None:
    """Make a header name its bytes in an external data file."""
    del tensor.external_data[:]
    tensor.ClearField("raw_data")
    tensor.data_location = onnx.TensorProto.EXTERNAL
    for k, v in (("location", location), ("offset", str(offset)), ("length", str(length))):
        e = tensor.external_data.add()
        e.key, e.value = k, v
