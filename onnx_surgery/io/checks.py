"""What a model must be before anything is computed from it: valid UTF-8 text, a graph, opsets and
operators that ONNX or onnxruntime knows, tensor types and dims that make sense, and values whose
sizes match their shapes (all within --max-bytes)."""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import onnx
from onnx import external_data_helper as ext

from ..attributes import check_attributes
from ..errors import SurgeryError
from .tensors import SUB_BYTE_BITS, all_tensors, elem_bits, first_line, subgraphs, tensor_nbytes, tensor_numel

if TYPE_CHECKING:
    from .mapped import MappedData

_T = onnx.TensorProto


def check_tensor_headers(model: onnx.ModelProto, where: str) -> None:
    """Data types and dims of every tensor, before any size is computed from them."""
    for tensor in all_tensors(model):
        label = f"{where}: tensor {tensor.name[:80]!r}"
        if elem_bits(tensor.data_type) is None:
            raise SurgeryError(f"{label}: unknown data type {tensor.data_type}")
        if any(d < 0 for d in tensor.dims):
            raise SurgeryError(f"{label}: negative dimension in shape {list(tensor.dims)}")
        if tensor.HasField("segment"):
            raise SurgeryError(f"{label}: segmented tensors are not supported")


def _values_held(tensor) -> tuple[int, int]:
    """(values the shape needs, values the tensor holds) in its typed data field."""
    n = tensor_numel(tensor)
    field = onnx.helper.tensor_dtype_to_field(tensor.data_type)
    if tensor.data_type in (_T.COMPLEX64, _T.COMPLEX128):
        n *= 2
    elif tensor.data_type in SUB_BYTE_BITS:
        n = (n * SUB_BYTE_BITS[tensor.data_type] + 7) // 8
    return n, len(getattr(tensor, field))


def check_inline_sizes(model: onnx.ModelProto, where: str, max_bytes: int, mapped: MappedData | None = None) -> None:
    total = 0
    for tensor in all_tensors(model):
        if ext.uses_external_data(tensor):
            continue
        need = tensor_nbytes(tensor)
        total += need
        label = f"{where}: tensor {tensor.name[:80]!r}"
        if tensor.data_type == _T.STRING:
            if tensor.HasField("raw_data"):
                raise SurgeryError(f"{label}: a string tensor cannot hold raw_data")
            if len(tensor.string_data) != tensor_numel(tensor):
                raise SurgeryError(
                    f"{label}: shape {list(tensor.dims)} needs {tensor_numel(tensor)} strings, the file holds {len(tensor.string_data)}"
                )
        elif mapped is not None and tensor.name in mapped and not tensor.HasField("raw_data"):
            pass  # memory-mapped: its length was checked against the shape when it was mapped
        elif tensor.HasField("raw_data"):
            if len(tensor.raw_data) != need:
                raise SurgeryError(
                    f"{label}: shape {list(tensor.dims)} needs {need} bytes, the file holds {len(tensor.raw_data)}"
                )
        else:
            want, held = _values_held(tensor)
            if want != held:
                raise SurgeryError(f"{label}: shape {list(tensor.dims)} needs {want} values, the file holds {held}")
    if total > max_bytes:
        raise SurgeryError(
            f"{where}: tensors need {total} bytes, over --max-bytes {max_bytes}; raise --max-bytes if this is intended"
        )


@functools.cache
def _string_fields(desc) -> tuple[list, list]:
    """(string fields, message fields) of a message type."""
    fd = desc.fields[0].__class__
    strings = [f.name for f in desc.fields if f.type == fd.TYPE_STRING]
    messages = [(f.name, f.is_repeated) for f in desc.fields if f.type == fd.TYPE_MESSAGE]
    return strings, messages


class _BadText(Exception):
    pass


def _check_text(msg) -> None:
    """Read every string field: protobuf parses proto2 strings without checking their UTF-8 and hands a bad
    one back as bytes (or raises UnicodeDecodeError) wherever it is first read. Bytes fields (tensor data)
    are not touched."""
    strings, messages = _string_fields(msg.DESCRIPTOR)
    for name in strings:
        value = getattr(msg, name)
        for v in [value] if isinstance(value, (str, bytes)) else value:
            if not isinstance(v, str):
                raise _BadText(f"{msg.DESCRIPTOR.name}.{name} {bytes(v)[:40]!r}")
    for name, repeated in messages:
        if repeated:
            for sub in getattr(msg, name):
                _check_text(sub)
        elif msg.HasField(name):
            _check_text(getattr(msg, name))


def check_structure(model: onnx.ModelProto, where: str) -> None:
    try:
        _check_text(model)
    except UnicodeDecodeError as exc:
        raise SurgeryError(
            f"{where}: holds a name or text that is not valid UTF-8 ({exc.reason} at byte {exc.start})"
        ) from None
    except _BadText as exc:
        raise SurgeryError(f"{where}: holds a name or text that is not valid UTF-8 ({exc})") from None
    if not model.HasField("graph") or (len(model.graph.node) == 0 and len(model.graph.initializer) == 0):
        raise SurgeryError(f"{where}: holds no graph; is this an ONNX model?")
    if not model.opset_import:
        raise SurgeryError(f"{where}: declares no opset; not a usable ONNX model")
    check_header(model, where)
    check_tensor_headers(model, where)


# operator domains a model may use besides ONNX's own: onnxruntime's contrib ops, and the model's local functions
RUNTIME_DOMAINS = ("com.microsoft", "com.microsoft.nchwc", "com.ms.internal.nhwc", "com.microsoft.experimental")


def _known_domains() -> dict[str, int]:
    """ONNX's domains with the newest opset this onnx knows."""
    out: dict[str, int] = {}
    for domain, version in onnx.helper.OP_SET_ID_VERSION_MAP:
        out[domain] = max(out.get(domain, 0), version)
    out["ai.onnx"] = out[""] = max(out.get("ai.onnx", 0), onnx.defs.onnx_opset_version())
    return out


def _has_sparse(graph) -> bool:
    if len(graph.sparse_initializer):
        return True
    for node in graph.node:
        for a in node.attribute:
            if a.HasField("sparse_tensor") or len(a.sparse_tensors):
                return True
        if any(_has_sparse(g) for g in subgraphs(node)):
            return True
    return False


def check_header(model: onnx.ModelProto, where: str) -> None:
    """IR version, opsets, operator domains and operators: refuse what neither ONNX nor onnxruntime knows."""
    if model.ir_version > onnx.IR_VERSION:
        raise SurgeryError(
            f"{where}: IR version {model.ir_version} is newer than this onnx reads ({onnx.IR_VERSION}); "
            "export with an older opset or upgrade onnx"
        )
    if model.ir_version < 3:
        raise SurgeryError(f"{where}: IR version {model.ir_version} is missing or too old (at least 3 is needed)")
    known = _known_domains()
    local = {f.domain for f in model.functions}
    opsets = _declared_opsets(model, where, known)
    if "" not in opsets:
        raise SurgeryError(f"{where}: declares no opset for the ONNX domain")
    if _has_sparse(model.graph) or any(_has_sparse(g) for f in model.functions for n in f.node for g in subgraphs(n)):
        raise SurgeryError(f"{where}: holds sparse tensors, which onnx-surgery does not support")
    funcs = {(f.domain, f.name) for f in model.functions}
    schema_error = getattr(onnx.defs, "SchemaError", Exception)
    ctx = onnx.checker.C.CheckerContext()
    ctx.ir_version = model.ir_version
    ctx.opset_imports = {**opsets, "ai.onnx": opsets[""]}  # the two names of ONNX's domain

    def check_nodes(nodes, scope: str) -> None:
        for node in nodes:
            domain = "" if node.domain == "ai.onnx" else node.domain
            label = f"{where}: {scope}node {(node.name or node.op_type)[:80]!r} ({node.op_type[:80]})"
            if domain not in opsets and domain not in local:
                raise SurgeryError(
                    f"{label} uses operator domain {node.domain!r}, which the model does not declare in its opsets"
                )
            if (node.domain, node.op_type) in funcs:
                pass
            elif domain in known:
                try:
                    onnx.defs.get_schema(node.op_type, opsets[domain], domain)
                except schema_error:
                    raise SurgeryError(
                        f"{label}: {node.op_type[:80]!r} is not an operator of opset {opsets[domain]} "
                        f"of domain {node.domain or 'ai.onnx'!r}"
                    ) from None
                if not any(True for _ in subgraphs(node)):  # attributes and input counts against the schema
                    checked = node
                    if node.domain == "ai.onnx":  # the checker knows ONNX's schemas under "" only
                        checked = onnx.NodeProto()
                        checked.CopyFrom(node)
                        checked.domain = ""
                    try:
                        onnx.checker.check_node(checked, ctx)
                    except onnx.checker.ValidationError as exc:
                        raise SurgeryError(f"{label}: {first_line(exc)}") from None
            elif domain not in RUNTIME_DOMAINS:
                raise SurgeryError(
                    f"{label} uses operator domain {node.domain!r}, which neither ONNX nor onnxruntime defines "
                    "and no local function provides"
                )
            for g in subgraphs(node):
                check_nodes(g.node, f"{scope}{node.op_type} body: ")

    check_attributes(model, where)  # before onnx's checker: its messages name neither expected nor found type
    check_nodes(model.graph.node, "")
    _check_ports(model, where)


def _declared_opsets(model: onnx.ModelProto, where: str, known: dict[str, int]) -> dict[str, int]:
    """Domain ("" for ONNX) -> the opset version the model declares; each once, each one this onnx knows."""
    opsets: dict[str, int] = {}
    for op in model.opset_import:
        domain = "" if op.domain == "ai.onnx" else op.domain
        if domain in opsets:
            raise SurgeryError(f"{where}: declares the opset of domain {op.domain or 'ai.onnx'!r} twice")
        opsets[domain] = op.version
        if domain in known and not 1 <= op.version <= known[domain]:
            raise SurgeryError(
                f"{where}: opset {op.version} of domain {op.domain or 'ai.onnx'!r} is unknown "
                f"(this onnx knows 1..{known[domain]})"
            )
    return opsets


def _check_ports(model: onnx.ModelProto, where: str) -> None:
    """Graph inputs and outputs are tensors of known element types, and no declared dimension is negative."""
    inits = {t.name for t in model.graph.initializer}
    for kind, ports in (("input", model.graph.input), ("output", model.graph.output)):
        for vi in ports:
            if kind == "input" and vi.name in inits:
                continue
            if not vi.type.HasField("tensor_type"):
                raise SurgeryError(
                    f"{where}: {kind} {vi.name[:80]!r} is not a tensor (sequences and maps are not supported)"
                )
            elem = vi.type.tensor_type.elem_type
            if elem_bits(elem) is None:
                raise SurgeryError(f"{where}: {kind} {vi.name[:80]!r} has unknown element type {elem}")
    g = model.graph
    for kind, infos in (("input", g.input), ("output", g.output), ("value_info", g.value_info)):
        for vi in infos:
            dims = vi.type.tensor_type.shape.dim
            if vi.type.HasField("tensor_type") and any(d.HasField("dim_value") and d.dim_value < 0 for d in dims):
                raise SurgeryError(
                    f"{where}: {kind} {vi.name[:80]!r} declares a negative dimension "
                    f"{[d.dim_value if d.HasField('dim_value') else d.dim_param for d in dims]}"
                )
