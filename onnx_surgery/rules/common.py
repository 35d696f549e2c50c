"""Small helpers the rule families share."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from onnx import numpy_helper

from ..errors import SurgeryError
from ..graph import attr
from ..units import TU
from .registry import Walk


def prod(dims) -> int | None:
    """The product of `dims`, or None when one is not a known integer."""
    n = 1
    for d in dims:
        if not isinstance(d, int):
            return None
        n *= d
    return n


def int_list(p: Walk, node: Any, input_index: int, attr_name: str) -> list[int] | None:
    """Integers given as a constant input (newer opsets) or as an attribute (older ones)."""
    if len(node.input) > input_index and node.input[input_index]:
        v = p.gi.const(node.input[input_index])
        if v is not None and not np.issubdtype(
            np.asarray(v).dtype, np.integer
        ):  # (the checker leaves input types alone)
            raise SurgeryError(
                f"{p.gi.where}: {node.op_type} {node.name!r}: its input {node.input[input_index]!r} "
                f"({attr_name}) holds {np.asarray(v).dtype} values; {node.op_type} takes integers there"
            )
        return None if v is None else [int(x) for x in np.asarray(v).ravel()]
    v = attr(node, attr_name)
    return None if v is None else [int(x) for x in v]


def aligned(tu: TU, rank: int) -> int:
    """The unit axis of `tu` once broadcast to `rank` (axes are added in front)."""
    return tu.axis + (rank - tu.rank)


def no_rule(p: Walk, k: int, node: Any, ins: list) -> SurgeryError:
    """The refusal of an op that reads units and has no rule (or a rule that does not cover this use)."""
    carried = next(i for i, t in zip(node.input, ins) if t)
    return SurgeryError(
        f"{p.gi.where}: {p.gi.node_label(k)} ({node.op_type}) reads unit-carrying tensor {carried!r} "
        "and onnx-surgery has no rule for this op; see 'Layers and ops' in docs/concepts.md"
    )


SHAPE_ARITHMETIC: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "Add": np.add,
    "Sub": np.subtract,
    "Mul": np.multiply,
    "Div": lambda a, b: a / b if a.dtype.kind == "f" or b.dtype.kind == "f" else np.trunc(a / b).astype(np.int64),
    "Mod": np.mod,
    "Max": np.maximum,
    "Min": np.minimum,
}
# ops that move the values of a shape list without computing new ones (unknown dims ride along)
SHAPE_MOVES = ("Gather", "Cast", "Unsqueeze", "Concat", "Reshape", "Transpose", "Slice", "ConstantOfShape")


def dims_of(p: Walk, name: str) -> np.ndarray:
    """The shape of `name`, None where a dim is not static: the unit axis holds its units, and a dim
    unknown to shape inference is static when the two probe runs (other free sizes) agree on it."""
    tu, shape = p.units.get(name), p.gi.shape(name)
    dims = [d if isinstance(d, int) else None for d in shape or []]
    if None in dims or not dims:
        runs = p.shapes.get(name)
        if runs is not None and (not dims or len(runs[0]) == len(dims)):
            dims = [d if d is not None or a != b else a for d, a, b in zip(dims or [None] * len(runs[0]), *runs)]
    if tu is not None and not tu.grid and len(dims) == tu.rank:
        dims[tu.axis] = len(tu.ids)
    return np.asarray(dims, dtype=object)


def shape_ints(p: Walk, name: str, depth: int = 24) -> np.ndarray | None:
    """The value of a small integer computation on shapes (the legacy exporter's chunk: Shape -> Gather
    -> Add -> Div -> Mul as a Slice's bounds; `x.repeat(B, 1, 1, 1)`'s repeats; the pads of timm's
    "same" padding and Swin V2's windows), or None when a step is none of these. An unknown dim (a
    symbolic batch) is None in an object array; arithmetic on one gives None."""
    v = p.gi.const(name)
    if v is not None or depth == 0 or name not in p.gi.producer:
        return None if v is None else np.asarray(v)
    node = p.gi.node(p.gi.producer[name])
    if node.op_type == "Shape":
        return dims_of(p, node.input[0])[slice(attr(node, "start", 0), attr(node, "end", None))]
    args = [a for a in (shape_ints(p, i, depth - 1) for i in node.input if i) if a is not None]
    if len(args) != len([i for i in node.input if i]) or node.op_type not in (
        *SHAPE_ARITHMETIC,
        *SHAPE_MOVES,
        "Ceil",
        "Clip",
    ):
        return None
    if node.op_type in SHAPE_MOVES:
        got = moved(node, args)
        return np.asarray(got.tolist()) if got is not None and None not in got.ravel().tolist() else got
    if any(a.dtype == object for a in args):
        return None
    if node.op_type == "Ceil":  # timm's same padding: max((ceil(ih / s) - 1) * s + ..., 0)
        return np.ceil(args[0])
    if node.op_type == "Clip":
        return np.clip(args[0], args[1] if len(args) > 1 else -np.inf, args[2] if len(args) > 2 else np.inf)
    return SHAPE_ARITHMETIC[node.op_type](args[0], args[1]) if len(args) == 2 else None


def moved(node: Any, args: list[np.ndarray]) -> np.ndarray | None:
    """One of SHAPE_MOVES on shape values (an object array where a dim is unknown)."""
    op, x = node.op_type, np.asarray(args[0], dtype=object)
    if op == "Concat":
        return np.concatenate([np.asarray(a, dtype=object) for a in args]) if all(a.ndim == 1 for a in args) else None
    if any(None in a.ravel().tolist() for a in args[1:]):  # a target shape, index, bound or axis not static
        return None
    known = [[int(i) for i in a.ravel()] for a in args[1:]]
    if op == "Gather":
        return np.asarray(np.take(x, np.asarray(args[1], dtype=np.int64), axis=attr(node, "axis", 0)), dtype=object)
    if op == "Cast":  # to a float for a division that rounds up, or back
        to = attr(node, "to")
        return x if None in x.ravel().tolist() else x.astype(np.float64 if to in (1, 11) else np.int64)
    if op == "Unsqueeze":  # a scalar made a 1-element list
        return x.reshape(1) if x.ndim == 0 else None
    if op == "Reshape":
        return x.reshape(known[0]) if 0 not in known[0] else None
    if op == "Transpose":
        return np.transpose(x, attr(node, "perm"))
    if op == "ConstantOfShape":
        value = attr(node, "value")
        fill = int(numpy_helper.to_array(value).ravel()[0]) if value is not None else 0
        return np.full([int(d) for d in x.ravel()], fill, dtype=object) if None not in x.ravel().tolist() else None
    starts, ends = known[0], known[1]  # Slice
    axes = known[2] if len(known) > 2 else list(range(len(starts)))
    steps = known[3] if len(known) > 3 else [1] * len(starts)
    index = [slice(None)] * x.ndim
    for a, b, e, st in zip(axes, starts, ends, steps):
        index[a] = slice(b, e, st)
    return x[tuple(index)]


def static_ints(p: Walk, name: str) -> list[int | None] | None:
    """`shape_ints` as a list, None where a value is unknown."""
    v = shape_ints(p, name) if name else None
    return None if v is None else [None if x is None else int(x) for x in v.ravel()]
