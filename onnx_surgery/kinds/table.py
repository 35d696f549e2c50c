"""A learned table added to activations: position embeddings [T, d] folded into a constant."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx

from ..graph import GraphIndex
from .base import Layer, LayerAttrs, LayerKind, Slot, init_shape, is_weight


@dataclass(frozen=True)
class TableAttrs(LayerAttrs):
    rows: int = 0


class Table(LayerKind):
    """An exporter folds `pos.weight[:T]` or `pos(arange(T))` into such a constant. Rows are
    positions, copied where both tables have them; columns are the units of the stream it is added to."""

    name = "table"
    ops = ("Add",)
    slots = {"table": ("none", "out")}
    new_starts_at_zero = "new table added to a stream: starts at zero, so it adds nothing"

    def find(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        if len(node.input) != 2:
            return None
        for j in (0, 1):
            w, x = node.input[j], node.input[1 - j]
            nodes = [k]
            sliced = leading_rows(gi, w)  # `pos.weight[:T]` with T read from the input's shape
            if sliced is not None:
                nodes, w = [gi.producer[w], k], sliced
            if not is_weight(gi, w) or is_weight(gi, x) or gi.is_const(x):
                continue
            shape = init_shape(gi, w)
            if len(shape) not in (2, 3) or shape[-2] < 2 or (len(shape) == 3 and shape[0] != 1):
                continue
            values = gi.array(w) if np.prod(shape) <= 1 << 20 else None
            # a float mask (0 / -inf) added to attention scores is not a table
            if values is None or not np.isfinite(values).all() or np.all((values == 0) | (values <= -1e4)):
                continue
            x_shape = gi.shape(x)
            if not x_shape or x_shape[-1] != shape[-1]:
                continue
            rank = len(x_shape)
            roles = ("none",) * (len(shape) - 1) + ("out",)
            return Layer(
                "",
                self.name,
                k,
                nodes,
                x,
                rank - 1,
                [(node.output[0], rank - 1)],
                {"table": Slot("table", w, roles, shape=tuple(shape))},
                tied=True,
                attrs=TableAttrs(shape[-1], shape[-1], shape[-2]),
            )
        return None


def leading_rows(gi: GraphIndex, name: str) -> str | None:
    """The 2-D weight of which `name` is the first rows (a Slice from 0 on axis 0, to a length
    computed at run time), else None."""
    if name not in gi.producer:
        return None
    node = gi.node(gi.producer[name])
    if node.op_type != "Slice" or len(node.input) < 3 or not is_weight(gi, node.input[0]):
        return None
    starts = gi.const(node.input[1])
    axes = gi.const(node.input[3]) if len(node.input) > 3 and node.input[3] else np.array([0])
    steps = gi.const(node.input[4]) if len(node.input) > 4 and node.input[4] else np.array([1])
    if starts is None or axes is None or steps is None or len(init_shape(gi, node.input[0])) != 2:
        return None
    if (
        np.ravel(starts).tolist() != [0]
        or np.ravel(axes).tolist() not in ([0], [-2])
        or np.ravel(steps).tolist() != [1]
    ):
        return None
    return node.input[0]
