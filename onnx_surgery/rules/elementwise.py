"""Ops that work value by value: the unary ones (activations, casts, no-ops; pools and resizes,
which keep the channel axis) pass their input's units; the n-ary ones (broadcasting) pair the
units of their operands."""

from __future__ import annotations

from typing import Any

from .. import heads
from ..errors import SurgeryError
from ..graph import GraphIndex
from ..units import TU
from .common import aligned
from .registry import Walk, rule


def constant_operand_axes(gi: GraphIndex, k: int, node: Any, ins: list) -> tuple[int, list] | None:
    """x / 255 and the like (SB3's image preprocessing): an arithmetic op with a constant of no
    higher rank keeps the axes of x."""
    followed = [i for i, m in enumerate(ins) if m is not None]
    if len(node.input) != 2 or not followed:
        return None
    i = followed[0]
    other = node.input[1 - i]
    if other == node.input[i] or other not in gi.constants:
        return None
    return (i, ins[i]) if len(gi.constants[other].dims) <= len(ins[i]) else None


# passes_axis: the ops input-axis inference has always followed (plus Gelu, which it lacked); the other unary
# ops keep their axes too, but following them would change which axis is inferred for some inputs
@rule("Identity", "Dropout", grid=True, passes_axis=True, shape_only=True, activation=True, no_op=True, keeps_sign=True)
@rule("Cast", grid=True, passes_axis=True, shape_only=True)
@rule("Relu", "Sigmoid", grid=True, passes_axis=True, activation=True, nonnegative=True)
@rule("Tanh", "LeakyRelu", "Elu", "Selu", "Gelu", "Clip", grid=True, passes_axis=True, activation=True)
@rule("Neg", grid=True, passes_axis=True)
@rule("Abs", grid=True, passes_axis=True, nonnegative=True)
@rule("Softplus", grid=True, activation=True, nonnegative=True)
@rule("Exp", grid=True, nonnegative=True)
@rule("Celu", "Softsign", "HardSigmoid", "HardSwish", "Mish", "ThresholdedRelu", "Swish", grid=True)
@rule("CastLike", "Log", "Sqrt", "Reciprocal", "Erf", "Floor", "Ceil", "Round", "Sign", "Sin", "Cos", grid=True)
@rule("IsNaN", "IsInf", grid=True)
@rule("MaxPool", "AveragePool", grid=True, keeps_sign=True)
@rule("LpPool", "Resize", "Upsample", "LRN", grid=True)
def _unary(p: Walk, k, node, ins):
    data = ins[0]
    return [data] + [None] * (len(node.output) - 1) if data else [None] * len(node.output)


@rule("Add", grid=True, arithmetic=True, sums=True, axes=constant_operand_axes)
@rule("Sub", "Mul", "Div", grid=True, arithmetic=True, axes=constant_operand_axes)
@rule("Sum", grid=True, sums=True)
@rule("Pow", "Max", "Min", "Mean", "PRelu", "Where", "BitShift", "Mod", grid=True)
@rule("Equal", "Less", "Greater", "LessOrEqual", "GreaterOrEqual", "And", "Or", "Xor", grid=True)
def _elementwise(p: Walk, k, node, ins):
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    out_rank = p.rank(node.output[0])
    carried = [t for t in ins if t]
    if out_rank is None:
        ranks = [p.rank(i) for i in node.input if i]
        out_rank = max([r for r in ranks if r is not None] + [t.rank for t in carried])
    if any(t.grid for t in carried):  # heads: every operand that carries them carries the same layout
        grids = [[(g[0] + out_rank - t.rank,) + tuple(g[1:]) for g in heads.grid_of(t)] for t in carried]
        for t, g in zip(carried[1:], grids[1:]):
            if [x[:3] for x in g] != [x[:3] for x in grids[0]]:
                raise SurgeryError(f"{where}: its operands carry attention heads laid out differently")
            p.table.unify(carried[0].ids, t.ids, where)
        return [heads.make_tu(grids[0], carried[0].ids, out_rank)] + [None] * (len(node.output) - 1)
    # a size-1 unit axis broadcast against a wider one (a dueling head's value added to every action's
    # advantage): the one unit reaches every position, so the result carries the wide operand's units
    widest = max(len(t.ids) for t in carried)
    first = carried[0] if len(carried[0].ids) > 1 else next(t for t in carried if len(t.ids) == widest)
    axis = aligned(first, out_rank)
    ids = first.ids
    for other in carried:
        if other is first:
            continue
        if aligned(other, out_rank) != axis:
            raise SurgeryError(f"{where}: its operands carry units on different axes; cannot pair them")
        if len(other.ids) == 1 < widest:
            p.notes.append(
                f"{p.gi.node_label(k)}: an operand's single unit is broadcast over the other's "
                "units (the value of a dueling head added to each action); the result carries those"
            )
            continue
        p.table.unify(ids, other.ids, where)
    # a constant operand that varies along the unit axis is a per-unit parameter outside any layer
    for name, t in zip(node.input, ins):
        if t is None and name:
            shape = p.gi.shape(name)
            if shape:
                a = axis - (out_rank - len(shape))
                if 0 <= a < len(shape) and shape[a] not in (1, None) and shape[a] == len(ids):
                    p.notes.append(
                        f"{node.op_type} {p.gi.node_label(k)}: constant {name!r} has one value per unit; "
                        "it is not a layer and keeps the new model's values"
                    )
    return [TU(axis, ids, out_rank)] + [None] * (len(node.output) - 1)
