"""Normalisations with one parameter per unit: BatchNormalization, InstanceNormalization, LayerNormalization."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx

from ..errors import SurgeryError
from ..graph import GraphIndex, attr
from .base import Layer, LayerAttrs, LayerKind, Slot, init_shape, is_weight


@dataclass(frozen=True)
class NormAttrs(LayerAttrs):
    epsilon: float = 1e-5


class Norm(LayerKind):
    over_axes_is_not_a_layer = False  # a parameter over several axes: refuse (False) or not a layer (True)

    def __init__(self, name: str, op: str, params: tuple[str, ...]):
        self.name, self.ops = name, (op,)
        self.params = params  # its inputs after the data, in order
        self.slots = {p: ("out",) for p in params}

    def find(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        op = node.op_type
        params = list(node.input[1 : 1 + len(self.params)])
        if not params or not all(is_weight(gi, p) for p in params if p):
            return None
        slots = {}
        size = None
        for name, tensor in zip(self.params, params):
            shape = init_shape(gi, tensor) if tensor else []
            if tensor and len(shape) != 1:
                if self.over_axes_is_not_a_layer:
                    return None  # normalised over several axes: not a per-unit layer
                raise SurgeryError(
                    f"{gi.where}: {gi.node_label(k)}: its {name} {tensor!r} has shape {shape}; "
                    f"{op} takes one value per channel (a 1-D tensor)"
                )
            if size is not None and shape and shape[0] != size:
                raise SurgeryError(
                    f"{gi.where}: {gi.node_label(k)}: its parameters hold {size} and {shape[0]} "
                    "values; one per channel each"
                )
            size = size or (shape[0] if shape else None)
            slots[name] = Slot(name, tensor, ("out",), shape=tuple(shape))
        in_axis = self.unit_axis(node)
        rank = len(gi.shape(node.input[0]) or [])
        if in_axis < 0:
            in_axis = in_axis + rank if rank else -1
        return Layer(
            "",
            self.name,
            k,
            [k],
            node.input[0],
            in_axis,
            [(node.output[0], in_axis)],
            slots,
            tied=True,
            attrs=NormAttrs(size, size, attr(node, "epsilon", 1e-5)),
        )

    def unit_axis(self, node: onnx.NodeProto) -> int:
        return 1  # channels

    def slot_input(self, layer: Layer, slot: str) -> int | None:
        return self.params.index(slot) + 1


class BatchNorm(Norm):
    def __init__(self) -> None:
        super().__init__("batchnorm", "BatchNormalization", ("scale", "bias", "mean", "var"))

    def identity_possible(self, layer: Layer) -> bool:
        return True

    def identity_init(self, layer: Layer, slot: str, roles: tuple[str, ...], out: np.ndarray) -> None:
        assert isinstance(layer.attrs, NormAttrs)
        eps = float(layer.attrs.epsilon or 1e-5)
        # var = 1 - eps makes (x - 0) / sqrt(var + eps) exactly x
        out[...] = {"scale": 1.0, "bias": 0.0, "mean": 0.0, "var": 1.0 - eps}[slot]


class LayerNorm(Norm):
    mixer = "LayerNormalization"  # its output depends on all units: cloning one changes the others
    over_axes_is_not_a_layer = True

    def __init__(self) -> None:
        super().__init__("layernorm", "LayerNormalization", ("scale", "bias"))

    def unit_axis(self, node: onnx.NodeProto) -> int:
        return attr(node, "axis", -1)

    def why_not_identity(self, layer: Layer) -> str:
        return (
            "a new LayerNormalization on the path to the outputs normalises the residual stream (a post-norm "
            "block), so it cannot start as an identity"
        )

    def gain_for_tied(self, layer: Layer) -> bool:
        return True


INSTANCE_NORM = Norm("instancenorm", "InstanceNormalization", ("scale", "bias"))
