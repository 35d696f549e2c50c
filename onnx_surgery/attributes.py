"""Node attributes checked against the operator schema of the model's opset, once, at load time.

Every attribute of an ONNX-domain node must be one the schema names, of the schema's type, holding a
value of that type only; the attributes the tool reads must also hold values in the range it relies
on (flags 0 or 1, group and sizes at least 1, non-negative pads, perms that are permutations, axes
inside the rank wherever the rank is known, known strings). After `check_attributes`, graph.attr
returns values of the schema's type, so no later module casts an attribute blindly; where a rank
becomes known only during propagation, `axis` checks an axis against it by the same rule.
"""

from __future__ import annotations

from typing import Any

import onnx

from .errors import SurgeryError

_A = onnx.AttributeProto
TYPE_NAMES = {v: k for k, v in _A.AttributeType.items()}
# the field of an AttributeProto that holds a value of each type: a list's is the type's name (floats),
# a single value's a short one
_SHORT = dict(FLOAT="f", INT="i", STRING="s", TENSOR="t", GRAPH="g", SPARSE_TENSOR="sparse_tensor", TYPE_PROTO="tp")
_VALUE_FIELDS = {_SHORT.get(n, n.lower()): v for n, v in _A.AttributeType.items() if n != "UNDEFINED"}

CONV = ("Conv", "ConvTranspose")
POOL = ("MaxPool", "AveragePool", "LpPool")
RECURRENT = ("LSTM", "GRU", "RNN")
# ReduceMean, ReduceMax, ... ReduceSumSquare
REDUCE = tuple(
    "Reduce" + r for r in ("Mean", "Max", "Min", "Sum", "Prod", "L1", "L2", "LogSum", "LogSumExp", "SumSquare")
)
FLAGS = {
    "transA": ("Gemm",),
    "transB": ("Gemm",),
    "layout": RECURRENT,
    "linear_before_reset": ("GRU",),
    "input_forget": ("LSTM",),
    "keepdims": REDUCE,
    "noop_with_empty_axes": REDUCE,
}
POSITIVE = {"group": CONV, "hidden_size": RECURRENT}  # at least 1
# the lists of a Conv or a pool: name -> (least value, values per spatial axis)
KERNEL_LISTS = {
    "kernel_shape": (1, 1),
    "strides": (1, 1),
    "dilations": (1, 1),
    "pads": (0, 2),
    "output_padding": (0, 1),
}
STRINGS = {
    "auto_pad": (CONV + POOL, {b"NOTSET", b"SAME_UPPER", b"SAME_LOWER", b"VALID"}),
    "direction": (RECURRENT, {b"forward", b"reverse", b"bidirectional"}),
}
# ops whose `axis` (one axis of input 0) the tool follows; Flatten's axis may also equal the rank
AXIS_OPS = ("Gather", "Softmax", "LogSoftmax", "Hardmax", "Concat", "Split", "LayerNormalization", "Flatten")


CHECKED_OPS = set(CONV + POOL + RECURRENT + REDUCE + AXIS_OPS + ("Gemm", "Transpose", "Squeeze", "Unsqueeze", "Slice"))


def type_name(t: int) -> str:
    return TYPE_NAMES.get(t, str(t))


def _held(a: _A) -> list[int]:
    """The attribute types whose field holds a value in `a`."""
    return [_VALUE_FIELDS[fd.name] for fd, _ in a.ListFields() if fd.name in _VALUE_FIELDS]


def _label(where: str, node, scope: str = "") -> str:
    return f"{where}: {scope}node {(node.name or node.op_type)[:80]!r} ({node.op_type[:80]})"


def axis(value: int, rank: int, label: str, name: str = "axis", *, end: bool = False) -> int:
    """`value` as an axis of a tensor of rank `rank` (negative counts from the end), or an error.
    `end`: the rank itself is allowed too (Flatten's axis)."""
    top = rank + 1 if end else rank
    if not -rank <= value < top:
        raise SurgeryError(f"{label}: attribute {name!r} = {value} is outside the rank {rank} of its input")
    return value + rank if value < 0 else value


def _ranks(model: onnx.ModelProto) -> dict[str, int]:
    """Ranks known without shape inference: initializers, Constant outputs, declared shapes."""
    g = model.graph
    out: dict[str, int] = {}
    for vi in list(g.input) + list(g.value_info) + list(g.output):
        if vi.type.HasField("tensor_type") and vi.type.tensor_type.HasField("shape"):
            out[vi.name] = len(vi.type.tensor_type.shape.dim)
    for n in g.node:
        if n.op_type == "Constant" and n.output:
            for a in n.attribute:
                if a.name == "value" and a.type == _A.TENSOR:
                    out[n.output[0]] = len(a.t.dims)
    for t in g.initializer:
        out[t.name] = len(t.dims)
    return out


def check_attributes(model: onnx.ModelProto, where: str) -> None:
    """Refuse (SurgeryError, naming node, attribute, expected and found) any attribute of an ONNX-domain
    node that does not fit its schema at the model's opset, or a value the tool could not use."""
    opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), None)
    if opset is None:
        return  # refused by io.check_header
    ranks = _ranks(model)
    funcs = {(f.domain, f.name) for f in model.functions}
    specs: dict[str, dict[str, int] | None] = {}  # op -> attribute name -> type (pybind copies schema.attributes)

    def walk(nodes, scope: str, top: bool) -> None:
        for node in nodes:
            if node.domain not in ("", "ai.onnx") or (node.domain, node.op_type) in funcs:
                continue  # other domains and local functions: no ONNX schema (their weights are refused by name)
            if node.op_type not in specs:
                try:
                    schema = onnx.defs.get_schema(node.op_type, opset, "")
                    specs[node.op_type] = {k: int(v.type) for k, v in schema.attributes.items()}  # type: ignore[call-overload]  # onnx's stub omits the pybind enum AttrType's __int__
                except Exception:  # noqa: BLE001 - an unknown operator: refused by io.check_header
                    specs[node.op_type] = None
            spec = specs[node.op_type]
            if spec is None:
                continue
            for a in node.attribute:
                want = spec.get(a.name)
                if want is None or a.type != want or a.ref_attr_name or _held(a) not in ([], [want]):
                    _check_type(a, want, _label(where, node, scope), opset)
                if a.type == _A.GRAPH:
                    walk(a.g.node, f"{scope}{node.op_type} body: ", False)
                elif a.type == _A.GRAPHS:
                    for g in a.graphs:
                        walk(g.node, f"{scope}{node.op_type} body: ", False)
            if top and node.op_type in CHECKED_OPS:
                _check_values(node, _label(where, node, scope), ranks)

    walk(model.graph.node, "", True)


def _check_type(a: _A, want: int | None, label: str, opset: int) -> None:
    name = a.name[:80]
    if a.ref_attr_name:
        raise SurgeryError(f"{label}: attribute {name!r} refers to a function attribute outside a function")
    if want is None:
        raise SurgeryError(f"{label}: {name!r} is not an attribute of this operator at opset {opset}")
    held = _held(a)
    if a.type != want:
        found = type_name(a.type) + (f" (its value is {type_name(held[0])})" if held and a.type not in held else "")
        raise SurgeryError(f"{label}: attribute {name!r} must be of type {type_name(want)}, found {found}")
    if any(t != want for t in held):
        other = next(t for t in held if t != want)
        raise SurgeryError(
            f"{label}: attribute {name!r} must be of type {type_name(want)}, found a {type_name(other)} value in it"
        )


def attr(node: onnx.NodeProto, name: str, default: Any = None) -> Any:
    """The attribute's value, of the type its schema gives (check_attributes checked it at load)."""
    for a in node.attribute:
        if a.name == name:
            return onnx.helper.get_attribute_value(a)
    return default


def _check_values(node, label: str, ranks: dict[str, int]) -> None:
    op = node.op_type
    data_rank = ranks.get(node.input[0]) if node.input else None

    def bad(name, value, want):
        raise SurgeryError(f"{label}: attribute {name!r} = {value!r} must be {want}")

    for name, ops in FLAGS.items():
        v = attr(node, name) if op in ops else None
        if v is not None and v not in (0, 1):
            bad(name, v, "0 or 1")
    for name, (ops, allowed) in STRINGS.items():
        v = attr(node, name) if op in ops else None
        if v is not None and v not in allowed:
            bad(name, v[:40], "one of " + ", ".join(s.decode() for s in sorted(allowed)))
    for name, ops in POSITIVE.items():
        v = attr(node, name) if op in ops else None
        if v is not None and v < 1:
            bad(name, v, "at least 1")
    if op in CONV + POOL:
        w_rank = ranks.get(node.input[1]) if op in CONV and len(node.input) > 1 else None
        ranked = [r for r in (w_rank, data_rank) if r is not None and r >= 3]  # the weight's rank first
        spatial = ranked[0] - 2 if ranked else None
        for name, (lo, per) in KERNEL_LISTS.items():
            v = attr(node, name)
            if v is None:
                continue
            if any(x < lo for x in v):
                bad(name, list(v), f"a list of values of at least {lo}")
            if spatial is not None and len(v) != per * spatial:
                bad(name, list(v), f"a list of {per * spatial} values ({spatial} spatial axes)")
    if op == "Transpose":
        perm = attr(node, "perm")
        if perm is not None:
            if sorted(perm) != list(range(len(perm))):
                bad("perm", list(perm), f"a permutation of 0..{len(perm) - 1}")
            if data_rank is not None and len(perm) != data_rank:
                bad("perm", list(perm), f"a permutation of the {data_rank} axes of its input")
    if op in AXIS_OPS:
        v = attr(node, "axis")
        if v is not None and data_rank is not None:
            axis(v, data_rank, label, end=op == "Flatten")
    if op in REDUCE + ("Squeeze", "Unsqueeze", "Slice"):
        v = attr(node, "axes")
        if v is not None:
            rank = data_rank + len(v) if op == "Unsqueeze" and data_rank is not None else data_rank
            if rank is not None:
                got = [axis(a, rank, label, "axes") for a in v]
                if len(set(got)) != len(got):
                    bad("axes", list(v), "distinct axes")


def perm(value, rank: int, label: str) -> list[int]:
    """A Transpose's perm for an input of rank `rank` (absent: the axes reversed), or an error."""
    if value is None:
        return list(range(rank))[::-1]
    value = list(value)
    if sorted(value) != list(range(rank)):
        raise SurgeryError(f"{label}: attribute 'perm' = {value} is not a permutation of the {rank} axes of its input")
    return value
