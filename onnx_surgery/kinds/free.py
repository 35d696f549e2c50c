"""A free parameter: a trained tensor used outside any layer, one value per unit of the stream it meets.

ViT's class token concatenated to the patch embeddings (`cat(cls.expand(B, -1, -1), x)`; DeiT's
distillation token beside it is a second slot of the same layer), a layer-scale gamma of shape
[C, 1, 1] multiplying a conv stream, a per-unit parameter read through Reshape, Unsqueeze, Expand,
Cast or Exp (`exp(log_std)`). Its one axis of more than one value holds the units of the other
operand, so it is copied by those units like a norm's gain; every other axis has size 1. The finder
sees only shapes; propagation `bind`s it to the units it meets, and where they are not on that axis
it is no layer: the op's rule runs, and the planner names the initializer it keeps (kept.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import onnx

from ..graph import FLOAT_TYPES, GraphIndex, attr
from ..units import TU
from .base import Layer, LayerAttrs, LayerKind, Slot, init_shape, is_weight

# ops a parameter may pass through on its way to the op that meets the stream: each keeps its values
# position by position (or only adds and drops size-1 axes, or broadcasts them)
CARRIERS = ("Expand", "Unsqueeze", "Squeeze", "Reshape", "Flatten", "Cast", "Identity", "Exp", "Neg")
MEETS = ("Concat", "Mul", "Add", "Sub", "Div")


@dataclass(frozen=True)
class FreeAttrs(LayerAttrs):
    op: str = "Mul"  # the op where it meets the stream


def parameter_behind(gi: GraphIndex, name: str) -> tuple[str, int] | None:
    """The float initializer that `name` carries through CARRIERS alone, with one axis of more than
    one value, and the axis of `name` where those values are; None when `name` is computed from
    anything else (a graph input, another layer) or the values move to more than one axis."""
    chain: list[int] = []
    while not is_weight(gi, name):
        k = gi.producer.get(name)
        if k is None or gi.node(k).op_type not in CARRIERS:
            return None
        chain.append(k)
        up = gi.first_input(name)
        if not up:
            return None
        name = up
    shape = init_shape(gi, name)
    axis = unit_axis(shape)
    if axis is None or gi.inits.get(name) is None or gi.inits[name].data_type not in FLOAT_TYPES:
        return None
    n, rank = shape[axis], len(shape)
    for k in reversed(chain):
        node = gi.node(k)
        out = gi.shape(node.output[0])
        if out is None:
            return None
        if node.op_type == "Expand":
            axis += len(out) - rank  # broadcasting aligns the trailing axes
        elif node.op_type in ("Unsqueeze", "Squeeze", "Reshape", "Flatten"):
            axis = unit_axis(out)  # only size-1 axes come and go: the one big axis is still the units
        rank = len(out)
        if axis is None or not 0 <= axis < rank or out[axis] != n:
            return None
    return name, axis


def unit_axis(shape: list) -> int | None:
    """The one axis of more than one value, or None (a scalar, or a table over two axes)."""
    big = [a for a, n in enumerate(shape) if not isinstance(n, int) or n > 1]
    return big[0] if len(big) == 1 and isinstance(shape[big[0]], int) else None


def slot_name(j: int) -> str:
    """The slot of the j-th parameter a node reads: param, param2, ... (DeiT's class and distillation tokens)."""
    return "param" if j == 0 else f"param{j + 1}"


MAX_PARAMS = 4  # parameters one node may meet the stream with (tokens concatenated in one Concat)


class FreeParameter(LayerKind):
    name = "free"
    ops = MEETS
    slots = {slot_name(j): ("out", "none") for j in range(MAX_PARAMS)}
    fallback = True  # what no other kind takes

    def find(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        if node.op_type != "Concat" and len(node.input) != 2:
            return None
        found = [(i, parameter_behind(gi, i)) for i in node.input if i]
        params = [(i, p) for i, p in found if p is not None]
        computed = [i for i, p in found if p is None and not gi.is_const(i)]
        # parameters against one computed operand (several only in a Concat: tokens put before it)
        if not 1 <= len(params) <= MAX_PARAMS or len(computed) != 1 or (len(params) > 1 and node.op_type != "Concat"):
            return None
        out, data = gi.shape(node.output[0]), gi.shape(computed[0])
        if not out or not data or len(data) != len(out):
            return None
        axes, slots = set(), {}
        for j, (operand, (w, axis)) in enumerate(params):
            op_shape = gi.shape(operand)
            if op_shape is None or len(op_shape) > len(out):
                return None
            axes.add(axis + len(out) - len(op_shape))  # where its values are in the output
            shape = init_shape(gi, w)
            own = unit_axis(shape)
            assert own is not None  # parameter_behind found it
            roles = tuple("out" if a == own else "none" for a in range(len(shape)))
            slots[slot_name(j)] = Slot(slot_name(j), w, roles, shape=tuple(shape))
        n = slots["param"].shape[slots["param"].roles.index("out")]
        if len(axes) != 1 or any(sl.shape[sl.roles.index("out")] != n for sl in slots.values()):
            return None
        axis = axes.pop()
        if node.op_type == "Concat" and attr(node, "axis", 0) % len(out) == axis:
            return None  # concatenated along the units: units of their own, not values per unit
        return Layer(
            "",
            self.name,
            k,
            [k],
            computed[0],
            axis,
            [(node.output[0], axis)],
            slots,
            tied=True,
            attrs=FreeAttrs(n, n, node.op_type),
        )

    def default_id(self, layer: Layer) -> str | None:
        return layer.slots["param"].tensor  # its own name pairs it ('class_token', 'stages.0.layer_scale')

    def bind(self, layer: Layer, tu: TU | None) -> bool:
        """Are its values one per unit of the stream it meets? Else it is no layer: the op's rule runs."""
        return tu is not None and not tu.grid and tu.axis == layer.in_axis and len(tu.ids) == layer.attrs.in_size

    def why_not_identity(self, layer: Layer) -> str:
        names = ", ".join(repr(sl.tensor) for sl in layer.slots.values())
        return f"a new free parameter ({names}) keeps the new model's values"
