"""Ops over an axis: reductions, norms, softmax, global pools. Over the unit axis they mix the
units (recorded in `mixers`, for clone's exactness check); over other axes the units pass."""

from __future__ import annotations

from .. import attributes, heads
from ..errors import SurgeryError
from ..graph import attr
from ..units import TU
from .common import int_list
from .registry import Walk, declare, rule

# no rule: a unit-carrying input is an error; what they read is shapes, not units (pairing's walk stops there)
declare("ConstantOfShape", "EyeLike", from_shape=True)


@rule("Softmax", grid=True, nonnegative=True)
@rule("LogSoftmax", "Hardmax", grid=True)
def _softmax(p: Walk, k, node, ins):
    tu = ins[0]
    axis = attributes.axis(attr(node, "axis", -1), tu.rank, f"{p.gi.where}: {p.gi.node_label(k)}")
    if axis in [g[0] for g in heads.grid_of(tu)]:  # over keys in attention: no units there
        p.mixers.append((f"{node.op_type} {p.gi.node_label(k)} over the unit axis", tu.ids))
    return [tu]


@rule("LayerNormalization", even_mixer=True)
def _layernorm_no_weights(p: Walk, k, node, ins):
    """A LayerNormalization without trainable tensors (elementwise_affine=False)."""
    tu = ins[0]
    axis = attributes.axis(attr(node, "axis", -1), tu.rank, f"{p.gi.where}: {p.gi.node_label(k)}")
    if tu.axis >= axis:
        p.mixers.append((f"LayerNormalization {p.gi.node_label(k)} over the unit axis", tu.ids))
    return [tu] + [None] * (len(node.output) - 1)


@rule("ReduceMean", "ReduceMax", "ReduceMin", grid=True, even_mixer=True)
@rule(
    "ReduceSum", "ReduceProd", "ReduceL1", "ReduceL2", "ReduceLogSum", "ReduceLogSumExp", "ReduceSumSquare", grid=True
)
def _reduce(p: Walk, k, node, ins):
    tu = ins[0]
    axes = int_list(p, node, 1, "axes")
    keep = attr(node, "keepdims", 1)
    if axes is None:
        if len(node.input) > 1 and node.input[1]:
            raise SurgeryError(f"{p.gi.where}: {p.gi.node_label(k)} reduces over computed axes")
        axes = [] if attr(node, "noop_with_empty_axes", 0) else list(range(tu.rank))
    axes = sorted(attributes.axis(a, tu.rank, f"{p.gi.where}: {p.gi.node_label(k)}", "axes") for a in axes)
    if tu.grid:
        grid = heads.grid_of(tu)
        if any(g[0] in axes for g in grid):
            p.mixers.append((f"{node.op_type} {p.gi.node_label(k)} over attention heads", tu.ids))
            return [None]
        shift = {a: (a if keep else a - sum(1 for x in axes if x < a)) for a in range(tu.rank)}
        return [heads.move_axes(tu, shift, tu.rank if keep else tu.rank - len(axes))]
    if tu.axis in axes:
        p.mixers.append((f"{node.op_type} {p.gi.node_label(k)} over the unit axis", tu.ids))
        return [None]
    if keep:
        return [TU(tu.axis, tu.ids, tu.rank)]
    return [TU(tu.axis - sum(1 for a in axes if a < tu.axis), tu.ids, tu.rank - len(axes))]


@rule("Shape", "Size", grid=True, reads_shape=True)
@rule("ArgMax", "ArgMin", "NonZero", grid=True)
def _no_units(p: Walk, k, node, ins):
    return [None] * len(node.output)


@rule("GlobalAveragePool", "GlobalMaxPool", even_mixer=True, keeps_sign=True)
@rule("GlobalLpPool")
def _global_pool(p: Walk, k, node, ins):
    """Pools over every axis after the channels: units on the channel axis pass; units on a pooled
    axis (tf2onnx's LayerNormalization mean over [batch, tokens, features]) are mixed away."""
    tu = ins[0]
    if tu.axis == 1:
        return [tu]
    p.mixers.append((f"{node.op_type} {p.gi.node_label(k)} over the unit axis", tu.ids))
    return [None]
