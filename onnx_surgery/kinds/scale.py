"""A norm's gain or bias exported in pieces: Mul or Add by a per-unit vector."""

from __future__ import annotations

from dataclasses import dataclass

import onnx

from ..graph import GraphIndex
from .base import Layer, LayerAttrs, LayerKind, Slot, init_shape, is_weight

FLOATS = (onnx.TensorProto.FLOAT, onnx.TensorProto.DOUBLE, onnx.TensorProto.FLOAT16, onnx.TensorProto.BFLOAT16)


@dataclass(frozen=True)
class ScaleAttrs(LayerAttrs):
    op: str = "Mul"  # Mul: a gain (slot scale); Add: a bias (slot bias)


class Scale(LayerKind):
    name = "scale"
    ops = ("Mul", "Add")
    slots = {"scale": ("out",), "bias": ("out",)}

    def find(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        """RMSNorm's `weight * x`, tf2onnx's LayerNormalization: Mul or Add of a tensor whose last
        axis has n values by a 1-D float initializer of n > 1 values."""
        if len(node.input) != 2:
            return None
        consts = [i for i in node.input if is_weight(gi, i) or gi.is_const(i)]
        if len(consts) != 1 or consts[0] not in gi.inits:
            return None
        w = consts[0]
        shape = init_shape(gi, w)
        if len(shape) != 1 or shape[0] < 2 or gi.inits[w].data_type not in FLOATS:
            return None
        data = node.input[1] if node.input[0] == w else node.input[0]
        in_shape, out_shape = gi.shape(data), gi.shape(node.output[0])
        # the data must hold the units already (not broadcast from 1: rotary `positions * inv_freq` is no norm)
        if not in_shape or not out_shape or in_shape[-1] != shape[0] or out_shape[-1] != shape[0]:
            return None
        name = "scale" if node.op_type == "Mul" else "bias"
        return Layer(
            "",
            self.name,
            k,
            [k],
            data,
            len(in_shape) - 1,
            [(node.output[0], len(out_shape) - 1)],
            {name: Slot(name, w, ("out",), shape=tuple(shape))},
            tied=True,
            attrs=ScaleAttrs(shape[0], shape[0], node.op_type),
        )

    def gain_for_tied(self, layer: Layer) -> bool:
        assert isinstance(layer.attrs, ScaleAttrs)
        return layer.attrs.op == "Mul"  # an RMSNorm's gain
