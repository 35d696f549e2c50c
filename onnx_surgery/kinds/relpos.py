"""A relative position bias: a learned table [positions, heads] read through a constant index
(`table[index]`, rows repeated), moved to [heads, N, N] and added to the attention scores (Swin's
and MaxViT's window attention). Rows are relative positions, copied where both tables have them;
columns are the heads of the scores it is added to, copied by those units. A single head leaves
the scores without units (its head axis has size 1): that table stays in no layer, named by the plan."""

from __future__ import annotations

import onnx

from ..graph import GraphIndex, attr
from ..units import TU
from .base import Layer, LayerAttrs, LayerKind, Slot, init_shape, is_weight

MOVES = ("Reshape", "Transpose", "Unsqueeze", "Cast", "Identity")


def heads_axis(gi: GraphIndex, name: str) -> tuple[str, int] | None:
    """The 2-D table that `name` reads through one Gather of rows by a constant index and MOVES, and
    the axis of `name` holding the table's columns; None for anything else."""
    chain = []
    while not is_weight(gi, name):
        k = gi.producer.get(name)
        if k is None or gi.node(k).op_type not in (*MOVES, "Gather", "GatherND") or not gi.node(k).input:
            return None
        chain.append(gi.node(k))
        name = gi.node(k).input[0]
    gathers = [n for n in chain if n.op_type.startswith("Gather")]
    shape = init_shape(gi, name)
    if len(gathers) != 1 or len(shape) != 2 or chain[-1] is not gathers[0] or not gi.is_const(gathers[0].input[1]):
        return None
    axis, size = 1, shape[1]
    for node in reversed(chain):
        out = gi.shape(node.output[0])
        if out is None:
            return None
        if node.op_type == "Gather" and attr(node, "axis", 0) == 0:
            axis = len(out) - 1
        elif node.op_type == "Transpose":
            axis = list(attr(node, "perm")).index(axis)
        elif node.op_type == "Unsqueeze":
            axes = gi.const(node.input[1]) if len(node.input) > 1 else attr(node, "axes")
            if axes is None:
                return None
            for a in sorted(int(a) % len(out) for a in axes):
                axis += a <= axis
        elif node.op_type == "Reshape":  # the axes up to the heads unchanged, or the heads last before and after
            before = gi.shape(node.input[0]) or []
            axis = axis if before[: axis + 1] == out[: axis + 1] else len(out) - 1 if axis == len(before) - 1 else -1
        elif node.op_type == "GatherND" and attr(node, "batch_dims", 0) == 0:
            axis = len(out) - 1
        elif node.op_type != "Cast" and node.op_type != "Identity":
            return None
        if not 0 <= axis < len(out) or out[axis] != size:
            return None
    return name, axis


class RelativePositionBias(LayerKind):
    name = "relpos"
    ops = ("Add",)
    slots = {"table": ("none", "out")}

    def find(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        if len(node.input) != 2:
            return None
        out = gi.shape(node.output[0])
        for j in (0, 1):
            found = heads_axis(gi, node.input[j])
            x = node.input[1 - j]
            x_shape = gi.shape(x)
            if (
                found is None
                or is_weight(gi, x)
                or gi.is_const(x)
                or not out
                or not x_shape
                or len(x_shape) != len(out)
            ):
                continue
            table, axis = found
            axis += len(out) - len(gi.shape(node.input[j]) or [])  # broadcasting aligns the trailing axes
            shape = tuple(init_shape(gi, table))
            slots = {"table": Slot("table", table, ("none", "out"), shape=shape)}
            return Layer(
                "",
                self.name,
                k,
                [k],
                x,
                axis,
                [(node.output[0], axis)],
                slots,
                tied=True,
                attrs=LayerAttrs(shape[1], shape[1]),
            )
        return None

    def default_id(self, layer: Layer) -> str | None:
        return layer.slots["table"].tensor  # its own name pairs it

    def bind(self, layer: Layer, tu: TU | None) -> bool:
        """Are the scores' heads on the axis its columns land on? Else it is no layer."""
        return tu is not None and not tu.grid and tu.axis == layer.in_axis and len(tu.ids) == layer.attrs.in_size
