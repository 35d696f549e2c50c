"""Small helpers the rule families share."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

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
    "Div": lambda a, b: np.trunc(a / b),
}


def shape_ints(p: Walk, name: str, depth: int = 12) -> np.ndarray | None:
    """The value of a small integer computation on static shapes (the legacy exporter's chunk:
    Shape -> Gather -> Add -> Div -> Mul as a Slice's bounds; `x.repeat(B, 1, 1, 1)`'s repeats), or
    None when a step is not one of these. An unknown dim (a symbolic batch) is None in an object
    array; arithmetic on one gives None."""
    v = p.gi.const(name)
    if v is not None or depth == 0 or name not in p.gi.producer:
        return None if v is None else np.asarray(v)
    node = p.gi.node(p.gi.producer[name])
    if node.op_type == "Shape":
        tu, shape = p.units.get(node.input[0]), p.gi.shape(node.input[0])
        dims = [d if isinstance(d, int) else None for d in shape or []]
        if tu is not None and not tu.grid and len(dims) == tu.rank:  # the unit axis holds its units
            dims[tu.axis] = len(tu.ids)
        return np.asarray(dims[slice(attr(node, "start", 0), attr(node, "end", None))], dtype=object)
    args = [a for a in (shape_ints(p, i, depth - 1) for i in node.input if i) if a is not None]
    if len(args) != len(node.input) or node.op_type not in (*SHAPE_ARITHMETIC, "Gather", "Cast", "Unsqueeze", "Concat"):
        return None
    if node.op_type == "Gather":  # may read a static dim of a partly symbolic shape
        got = np.asarray(np.take(args[0], args[1].astype(np.int64), axis=attr(node, "axis", 0)), dtype=object)
        return got.astype(np.int64) if all(isinstance(d, int) for d in got.ravel()) else got
    if node.op_type == "Cast":
        return args[0] if args[0].dtype == object else args[0].astype(np.int64)
    if node.op_type == "Unsqueeze":  # a scalar made a 1-element list
        return args[0].reshape(1) if args[0].ndim == 0 else None
    if node.op_type == "Concat":
        return np.concatenate(args) if all(a.ndim == 1 for a in args) else None
    if any(a.dtype == object for a in args):
        return None
    return SHAPE_ARITHMETIC[node.op_type](args[0], args[1]).astype(np.int64)


def static_ints(p: Walk, name: str) -> list[int | None] | None:
    """`shape_ints` as a list, None where a value is unknown."""
    v = shape_ints(p, name) if name else None
    return None if v is None else [None if x is None else int(x) for x in v.ravel()]
