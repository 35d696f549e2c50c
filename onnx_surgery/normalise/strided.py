"""A strided view that reads a tensor back unchanged: torch's dynamo exporter writes `as_strided`
as Gather(Reshape(x, [-1]), index) with the index table built at run time from Range over the
batch size plus constant aranges, one per axis. torchvision's ConvNeXt has one in its classifier
(the LayerNorm2d permute of the pooled [B, C, 1, 1]): the strides are x's own, so the view is x.
The Gather's output then carries x's units (rules/shape_ops.py reads `Findings.views`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..graph import GraphIndex, attr
from .registry import Findings, normalisation


class Index(NamedTuple):
    """An index table sum_d arange(n_d) * stride_d (axis d of `rank`) + offset; n_d is an int, or the
    tensor whose axis 0 gives it at run time (a Range up to a batch size)."""

    rank: int
    axes: dict[int, tuple[int | str, int]]  # axis -> (size, stride)
    offset: int


def _const_index(value: np.ndarray) -> Index | None:
    """A constant table that is an offset plus one stride per axis (the exporter writes one per axis)."""
    v = value.astype(np.int64)
    if v.size == 0:
        return None
    origin = int(v.reshape(-1)[0])
    axes = {}
    for a, n in enumerate(v.shape):
        if n > 1:
            axes[a] = (n, int(np.take(v, 1, axis=a).reshape(-1)[0]) - origin)
    grid = np.full(v.shape, origin, dtype=np.int64)
    for a, (n, step) in axes.items():
        grid = grid + (np.arange(n) * step).reshape([n if i == a else 1 for i in range(v.ndim)])
    return Index(v.ndim, axes, origin) if np.array_equal(grid, v) else None


def _run_size(gi: GraphIndex, name: str) -> str | None:
    """The tensor whose axis 0 a scalar is at run time: Squeeze/Gather/Reshape of Shape(t)[0:1]."""
    k = gi.producer.get(name)
    node = gi.node(k) if k is not None else None
    while node is not None and node.op_type in ("Squeeze", "Reshape", "Cast"):
        k = gi.producer.get(node.input[0])
        node = gi.node(k) if k is not None else None
    if node is None or node.op_type != "Shape" or attr(node, "start", 0) != 0 or attr(node, "end", None) != 1:
        return None
    return node.input[0]


def index_of(gi: GraphIndex, name: str, depth: int = 0) -> Index | None:
    """`name` as an index table, or None when it is not one of the forms the exporter writes."""
    value = gi.const(name)
    if value is not None:
        return _const_index(np.asarray(value)) if np.issubdtype(np.asarray(value).dtype, np.integer) else None
    k = gi.producer.get(name)
    if k is None or depth > 16:
        return None
    node = gi.node(k)
    if node.op_type == "Range" and len(node.input) == 3:
        start, delta = gi.const(node.input[0]), gi.const(node.input[2])
        size = _run_size(gi, node.input[1])
        if start is None or delta is None or int(start) != 0 or int(delta) != 1 or size is None:
            return None
        return Index(1, {0: (size, 1)}, 0)
    added = gi.const(node.input[1]) if node.op_type == "Unsqueeze" and len(node.input) == 2 else None
    if added is not None:
        inner = index_of(gi, node.input[0], depth + 1)
        if inner is None or inner.rank != 1:
            return None
        rank = 1 + np.size(added)
        kept = next(a for a in range(rank) if a not in [int(x) % rank for x in np.ravel(added)])
        return Index(rank, {kept: inner.axes[0]} if inner.axes else {}, inner.offset)
    if node.op_type in ("Add", "Mul") and len(node.input) == 2:
        a, b = (index_of(gi, i, depth + 1) for i in node.input)
        if a is None or b is None:
            return None
        rank = max(a.rank, b.rank)
        a_axes = {ax + rank - a.rank: v for ax, v in a.axes.items()}
        b_axes = {ax + rank - b.rank: v for ax, v in b.axes.items()}
        if node.op_type == "Mul":  # by a scalar only
            if a_axes and b_axes:
                return None
            axes, s = (a_axes, b.offset) if a_axes or not b_axes else (b_axes, a.offset)
            scaled = a.offset * b.offset
            return Index(rank, {ax: (n, st * s) for ax, (n, st) in axes.items()}, scaled)
        if set(a_axes) & set(b_axes):
            return None
        return Index(rank, {**a_axes, **b_axes}, a.offset + b.offset)
    return None


def _contiguous(gi: GraphIndex, x: str, index: Index) -> bool:
    """Whether the index table reads every element of `x` in its own order: x itself."""
    shape = gi.shape(x)
    if shape is None or len(shape) != index.rank or index.offset != 0:
        return False
    stride = 1
    for axis in reversed(range(index.rank)):
        n = shape[axis]
        term = index.axes.get(axis)
        if n == 1:
            if term is not None and term[0] != 1:
                return False
        elif term is None or term[1] != stride:
            return False
        elif isinstance(term[0], str):  # a batch size read at run time: the same symbolic axis as x's
            run = gi.shape(term[0])
            if axis != 0 or not run or run[0] != n or not isinstance(n, str):
                return False
        elif term[0] != n:
            return False
        if axis > 0 and not isinstance(n, int):
            return False
        stride *= n if isinstance(n, int) else 1
    return True


@normalisation("torch-dynamo-strided-views")
def strided_views(gi: GraphIndex, found: Findings) -> list[str]:
    """Gather(Reshape(x, [-1]), index) whose index reads x in its own order is x."""
    lines = []
    for k, node in enumerate(gi.graph.node):
        if node.op_type != "Gather" or len(node.input) != 2 or attr(node, "axis", 0) != 0:
            continue
        flat = gi.producer.get(node.input[0])
        if flat is None or gi.node(flat).op_type != "Reshape":
            continue
        reshape = gi.node(flat)
        target = gi.const(reshape.input[1]) if len(reshape.input) > 1 else None
        if target is None or [int(t) for t in np.ravel(target)] != [-1]:
            continue
        index = index_of(gi, node.input[1])
        if index is not None and _contiguous(gi, reshape.input[0], index):
            found.views[node.output[0]] = reshape.input[0]
            lines.append(f"{gi.node_label(k)} is a strided view that reads {reshape.input[0]!r} unchanged")
    return lines
