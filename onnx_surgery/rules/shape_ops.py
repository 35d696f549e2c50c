"""Ops that move, cut, join or repeat data: the unit axis moves with them, or units are picked."""

from __future__ import annotations

from typing import Any

import numpy as np

from .. import attributes, heads
from ..errors import SurgeryError
from ..graph import GraphIndex, attr
from ..units import TU
from .attention import halves_of
from .common import aligned, int_list, static_ints
from .registry import Walk, rule, same_axes


def transpose_axes(gi: GraphIndex, k: int, node: Any, ins: list) -> tuple[int, list] | None:
    """The axes of a graph input seen through a Transpose (tf2onnx's NHWC-to-NCHW in front of a Conv)."""
    mapping = ins[0]
    if mapping is None:
        return None
    perm = attributes.perm(attr(node, "perm"), len(mapping), f"{gi.where}: {gi.node_label(k)}")
    return 0, [mapping[q] for q in perm]


@rule("Pad", axes=same_axes)  # axes stay in place: an input read through Pad keeps its unit axis
def _pad(p: Walk, k, node, ins):
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    tu = ins[0]
    pads = p.gi.const(node.input[1]) if len(node.input) > 1 else attr(node, "pads")
    if pads is None:  # timm's "same" padding, Swin V2's windows, under the legacy exporter: from the shapes
        pads = static_bound(p, node, 1)
    given = p.gi.const(node.input[3]) if len(node.input) > 3 and node.input[3] else None
    if pads is None:
        raise SurgeryError(f"{where} pads by a computed amount over unit-carrying data")
    pads = np.asarray(pads).ravel()
    n = len(pads) // 2
    axes = [attributes.axis(int(a), tu.rank, where, "axes") for a in given] if given is not None else list(range(n))
    for i, a in enumerate(axes):
        if a == tu.axis and (pads[i] != 0 or pads[i + n] != 0):
            raise SurgeryError(f"{where} pads the unit axis; pad only spatial axes")
    return [tu]


@rule("Transpose", grid=True, shape_only=True, permutes=True, keeps_sign=True, axes=transpose_axes)
def _transpose(p: Walk, k, node, ins):
    tu = ins[0]
    perm = attributes.perm(attr(node, "perm"), tu.rank, f"{p.gi.where}: {p.gi.node_label(k)}")
    if tu.grid:
        return [heads.move_axes(tu, {a: perm.index(a) for a in range(tu.rank)}, tu.rank)]
    return [TU(perm.index(tu.axis), tu.ids, tu.rank)]


def concat(p: Walk, k, node, ins):
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    rank = p.rank(node.output[0]) or next(t.rank for t in ins if t)
    axis = attributes.axis(attr(node, "axis"), rank, where)
    carried = [t for t in ins if t]
    if all(t.axis == axis for t in carried):
        ids: list[str] = []
        for i, (name, t) in enumerate(zip(node.input, ins)):
            if t is not None:
                # a part with the ids of an earlier one (GhostNet's cat(x, depthwise(x))) holds other units
                taken = set(p.table.resolve(ids))
                ids += [p.table.add(f"{r}~{i}") if r in taken else u for u, r in zip(t.ids, p.table.resolve(t.ids))]
            else:
                shape = p.gi.shape(name)
                if not shape or not isinstance(shape[axis], int):
                    raise SurgeryError(f"{where}: input {name!r} has no known size along the concatenated unit axis")
                ids += p.new_ids(f"{node.name or 'concat'}.{i}", shape[axis])
        return [TU(axis, ids, rank)]  # each part's ids, in order
    first = carried[0]
    for other in carried[1:]:
        if other.axis != first.axis:
            raise SurgeryError(f"{where}: its inputs carry units on different axes")
        p.table.unify(first.ids, other.ids, where)
    return [TU(first.axis, first.ids, rank)]


@rule("Split", grid=True)
def _split(p: Walk, k, node, ins):
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    tu = ins[0]
    axis = attributes.axis(attr(node, "axis", 0), tu.rank, where)
    if (axis not in [g[0] for g in tu.grid]) if tu.grid else axis != tu.axis:  # not across the units
        return [tu] * len(node.output)
    sizes = int_list(p, node, 1, "split")
    n = len(tu.ids) if not tu.grid else int(np.prod([g[1] for g in tu.grid if g[0] == axis]))  # the split axis
    if sizes is None:
        parts = len(node.output)
        step = -(-n // parts)
        sizes = [min(step, n - i * step) for i in range(parts)]
    if tu.grid:
        return [
            heads.pick(tu, axis, list(range(st, st + sz)), True, where)
            for st, sz in zip(np.cumsum([0] + sizes[:-1]), sizes)
        ]
    if len(sizes) > 1 and len(set(sizes)) == 1:  # a packed projection cut in equal blocks (q, k, v)
        rows = heads.split_names(p.table.resolve(tu.ids), [(axis, n, 1, True)], 0, [len(sizes), sizes[0]])
        p.rename(rows)
    out, start = [], 0
    for s in sizes:
        out.append(TU(axis, tu.ids[start : start + s], tu.rank))
        start += s
    return out


def static_bound(p: Walk, node, j: int) -> list[int] | None:
    v = static_ints(p, node.input[j]) if len(node.input) > j else None
    return None if v is None or None in v else [int(x) for x in v if x is not None]


@rule("Slice", grid=True)
def _slice(p: Walk, k, node, ins):
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    tu = ins[0]
    if tu is None:
        raise SurgeryError(f"{where} slices by unit-carrying bounds")
    starts, ends, axes, steps = (int_list(p, node, j, n) for j, n in enumerate(("starts", "ends", "axes", "steps"), 1))
    if starts is None or ends is None:  # the legacy exporter's chunk: bounds computed from a static shape
        starts, ends = (static_bound(p, node, j) for j in (1, 2))
    if starts is None or ends is None or (len(node.input) > 3 and node.input[3] and axes is None):
        raise SurgeryError(f"{where} slices unit-carrying data by computed bounds")
    axes = [attributes.axis(a, tu.rank, where, "axes") for a in (axes if axes is not None else range(len(starts)))]
    steps = steps or [1] * len(starts)
    if 0 in steps:
        raise SurgeryError(f"{where}: a slice step of 0")
    if tu.grid:
        for a, s, e, st in zip(axes, starts, ends, steps):
            on = [g for g in tu.grid if g[0] == a]
            if on and tu is not None:
                tu = heads.pick(tu, a, list(range(*slice(s, e, st).indices(on[0][1]))), True, where)
        return [tu]
    ids = tu.ids
    for a, s, e, st in zip(axes, starts, ends, steps):
        if a == tu.axis:
            n = len(ids)
            ids = [ids[i] for i in range(*slice(s, e, st).indices(n))]
    return [TU(tu.axis, ids, tu.rank)]


@rule("Gather", grid=True)
def _gather(p: Walk, k, node, ins):
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    tu = ins[0]
    if tu is None:
        raise SurgeryError(f"{where} uses unit-carrying values as indices")
    view = p.gi.found.views.get(node.output[0])
    if view is not None:  # a strided view that reads a tensor unchanged carries its units
        return [p.units.get(view)]
    axis = attributes.axis(attr(node, "axis", 0), tu.rank, where)
    idx = p.gi.const(node.input[1])
    idx_rank = len(p.gi.shape(node.input[1]) or ([] if idx is None else list(np.shape(idx))))
    if tu.grid:
        if axis in [g[0] for g in tu.grid]:
            if idx is None or np.ndim(idx) > 1:
                raise SurgeryError(f"{where} picks heads by computed or multi-dimensional indices")
            n = next(g[1] for g in tu.grid if g[0] == axis)
            return [heads.pick(tu, axis, [int(i) % n for i in np.ravel(idx)], np.ndim(idx) == 1, where)]
        shift = {a: (a if a < axis else a - 1 + idx_rank) for a in range(tu.rank)}
        return [heads.move_axes(tu, shift, tu.rank - 1 + idx_rank)]
    if axis == tu.axis:
        if idx is None:
            raise SurgeryError(f"{where} picks units by computed indices")
        idx = np.asarray(idx)
        if idx.ndim != 1:
            return [None]  # a single unit picked out: no unit axis left
        return [TU(axis, [tu.ids[int(i)] for i in idx], tu.rank)]
    new_axis = tu.axis if tu.axis < axis else tu.axis - 1 + idx_rank
    return [TU(new_axis, tu.ids, tu.rank - 1 + idx_rank)]


@rule("Expand", "Tile", grid=True)
def _expand(p: Walk, k, node, ins):
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    tu = ins[0]
    rank = p.rank(node.output[0], tu.rank)
    if tu.grid:
        if node.op_type == "Tile":
            raise SurgeryError(f"{where} repeats attention heads")
        return [heads.move_axes(tu, {a: a + rank - tu.rank for a in range(tu.rank)}, rank)]
    if node.op_type == "Tile":
        reps = static_ints(p, node.input[1])  # `pos.repeat(B, 1, 1, 1)`: B is computed, the unit axis's 1 is not
        if reps is None or len(reps) != tu.rank or reps[tu.axis] != 1:
            raise SurgeryError(f"{where} repeats along the unit axis")
    return [TU(aligned(tu, rank), tu.ids, rank)]


@rule("Concat", grid=True)
def _concat_or_rotate_half(p: Walk, k, node, ins):
    """Rotary embeddings' rotate_half, `cat(-x[..., n/2:], x[..., :n/2])` over head_dim: the result
    keeps x's units position by position (head_dim is the same in both models; heads can still be
    added, removed or cloned whole). Any other Concat: the plain rule (no heads)."""
    source = halves_of(p, node)
    if source is not None:
        return [p.units[source]]
    if any(t is not None and t.grid for t in ins):
        raise SurgeryError(
            f"{p.gi.where}: {p.gi.node_label(k)} (Concat) reads attention heads (units spread over several "
            "axes) and onnx-surgery has no rule for this op on them"
        )
    return concat(p, k, node, ins)
