"""Dense layers: Gemm, and MatMul by a 2-D weight with its bias Add (tf2onnx's Tensordot too)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx

from ..graph import GraphIndex, attr
from ..init import eye_
from .base import Layer, LayerAttrs, LayerKind, Slot, bias_roles, init_shape, is_weight


@dataclass(frozen=True)
class DenseAttrs(LayerAttrs):
    op: str = "Gemm"  # Gemm | MatMul
    alpha: float = 1.0
    beta: float = 1.0
    bias_node: int | None = None  # the Add after a MatMul that holds the bias


def dense_slots(weight: str, w_shape, trans_b: bool, bias: str, b_shape) -> dict[str, Slot]:
    slots = {"weight": Slot("weight", weight, ("out", "in") if trans_b else ("in", "out"), shape=tuple(w_shape))}
    slots["bias"] = Slot("bias", bias, bias_roles(b_shape), shape=tuple(b_shape) if bias else ())
    return slots


def bias_add(gi: GraphIndex, out: str, size: int) -> tuple[int | None, str | None]:
    """The Add right after a MatMul whose other operand is a 1-D (or [1, M]) constant of the output size."""
    users = gi.consumers.get(out, [])
    if len(users) != 1:
        return None, None
    j = users[0]
    node = gi.node(j)
    reshaped = gi.found.tensordot.get(out)  # a Tensordot's Reshape between MatMul and bias (normalise/tf2onnx.py)
    if reshaped is not None and (gi.shape(reshaped) or [None])[-1] == size:
        out, j = reshaped, gi.consumers[reshaped][0]
        node = gi.node(j)
    if node.op_type != "Add" or len(node.input) != 2:
        return None, None
    other = node.input[1] if node.input[0] == out else node.input[0]
    if other == out or not is_weight(gi, other):
        return None, None
    shape = init_shape(gi, other)
    if not shape or shape[-1] != size or any(d != 1 for d in shape[:-1]):
        return None, None
    return j, other


class Dense(LayerKind):
    name = "dense"
    ops = ("Gemm", "MatMul")
    slots = {"weight": ("in", "out"), "bias": ("out", "none")}
    zero_in_residual = True

    def find(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        return self._gemm(gi, k, node) if node.op_type == "Gemm" else self._matmul(gi, k, node)

    def _gemm(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        if len(node.input) < 2 or not is_weight(gi, node.input[1]):
            return None
        w = node.input[1]
        shape = init_shape(gi, w)
        if len(shape) != 2:
            return None
        trans_b = bool(attr(node, "transB", 0))
        trans_a = bool(attr(node, "transA", 0))
        out_size = shape[0] if trans_b else shape[1]
        in_size = shape[1] if trans_b else shape[0]
        bias = node.input[2] if len(node.input) > 2 and is_weight(gi, node.input[2]) else ""
        if len(node.input) > 2 and node.input[2] and not bias:
            return None  # a bias computed at run time: not a layer we can own
        b_shape = init_shape(gi, bias) if bias else []
        slots = dense_slots(w, shape, trans_b, bias, b_shape)
        if bias and (not b_shape or b_shape[-1] != out_size):  # a scalar or [M, 1] bias: broadcast, copied as is
            slots["bias"].roles = tuple("none" for _ in b_shape)
        return Layer(
            "",
            self.name,
            k,
            [k],
            node.input[0],
            0 if trans_a else 1,
            [(node.output[0], 1)],
            slots,
            attrs=DenseAttrs(in_size, out_size, "Gemm", attr(node, "alpha", 1.0), attr(node, "beta", 1.0)),
        )

    def _matmul(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        a, b = node.input[0], node.input[1]
        trans_b = b in gi.found.transposed  # MatMul(x, Transpose(W)): W read as [out, in]
        b = gi.found.transposed.get(b, b)
        if not is_weight(gi, b) or is_weight(gi, a):
            return None
        shape = init_shape(gi, b)
        if len(shape) != 2:
            return None
        if trans_b:
            shape = shape[::-1]
        in_rank = len(gi.shape(a) or [0, 0])
        j, bias = bias_add(gi, node.output[0], shape[1])
        nodes = [k] if j is None else [k, j]
        out = node.output[0] if j is None else gi.node(j).output[0]
        slots = dense_slots(
            b, shape[::-1] if trans_b else shape, trans_b, bias or "", init_shape(gi, bias) if bias else []
        )
        out_rank = len(gi.shape(out) or [0] * in_rank)  # a Tensordot's Reshape sits between MatMul and bias
        return Layer(
            "",
            self.name,
            k,
            nodes,
            a,
            in_rank - 1,
            [(out, out_rank - 1)],
            slots,
            attrs=DenseAttrs(shape[0], shape[1], "MatMul", bias_node=j),
        )

    def identity_possible(self, layer: Layer) -> bool:
        a = _attrs(layer)
        return a.in_size == a.out_size and a.alpha == 1.0

    def why_not_identity(self, layer: Layer) -> str:
        return sizes_or_layout(layer)

    def identity_init(self, layer: Layer, slot: str, roles: tuple[str, ...], out: np.ndarray) -> None:
        eye_or_zero(layer, slot, roles, out, ())

    def incompatible(self, new: Layer, old: Layer) -> str | None:
        a, b = _attrs(new), _attrs(old)
        if (a.alpha, a.beta) != (b.alpha, b.beta):
            return f"Gemm scaling changed (alpha, beta {b.alpha}, {b.beta} -> {a.alpha}, {a.beta})"
        return None

    def units_before_bias(self, layer: Layer) -> bool:
        return _attrs(layer).bias_node is not None

    def slot_input(self, layer: Layer, slot: str) -> int | None:
        return None if _attrs(layer).op == "MatMul" else 2


def _attrs(layer: Layer) -> DenseAttrs:
    assert isinstance(layer.attrs, DenseAttrs)
    return layer.attrs


def sizes_or_layout(layer: Layer) -> str:
    """Why a dense or conv layer cannot start as an identity."""
    if layer.attrs.in_size != layer.attrs.out_size:
        return "its input and output sizes differ, so it cannot start as an identity"
    return "it cannot start as an identity (stride, padding, groups or an even kernel)"


def eye_or_zero(layer: Layer, slot: str, roles: tuple[str, ...], out: np.ndarray, centre: tuple[int, ...]) -> None:
    """A weight that maps unit j to unit j (at the kernel's centre tap), and a zero bias."""
    if slot == "weight":
        eye_(out, roles.index("out"), roles.index("in"), [(j, j) for j in range(layer.out_size)], centre)
    else:
        out[...] = 0
