"""Reshape, Flatten, Squeeze, Unsqueeze: where the unit axis goes when axes are merged, cut, added
or removed; a unit axis merged with others gives each feature an id with its position."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .. import attributes, heads
from ..errors import SurgeryError
from ..graph import GraphIndex, attr
from ..ids import MAX_UNITS
from ..shapes import need as need_shapes
from ..units import TU
from .attention import repeat_kv
from .common import int_list, prod
from .registry import Walk, rule


def size1_axes(gi: GraphIndex, k: int, node: Any, ins: list) -> tuple[int, list] | None:
    """The axes of a graph input seen through tf2onnx's NHWC-to-NCHW Reshape of a one-channel
    image: size-1 axes move, the others stay."""
    mapping = ins[0]
    if mapping is None:
        return None
    in_shape, out_shape = gi.shape(node.input[0]), gi.shape(node.output[0]) or []
    moves = size1_moves(in_shape or [], out_shape)
    if moves is None or in_shape is None or len(in_shape) != len(mapping):
        return None
    out = [None] * len(out_shape)
    for i, o in moves.items():
        out[o] = mapping[i]
    return 0, out


def flat_ids(ids: list[str], dims: list[int], feat: int) -> list[str]:
    """Ids of the features made by merging axes `dims` (C order), the unit axis at `feat`:
    each is its unit id with its position, e.g. '7@1,2/3x3' (size-1 axes dropped)."""
    others = [i for i in range(len(dims)) if i != feat and dims[i] > 1]
    if not others:
        return list(ids)
    if any(d < 0 for d in dims):
        raise SurgeryError(f"flattening {list(dims)}: a negative dimension")
    if math.prod(dims) > MAX_UNITS:  # math.prod: `dims` are all known here
        raise SurgeryError(
            f"flattening {list(dims)} makes {math.prod(dims)} features, more than onnx-surgery handles ({MAX_UNITS})"
        )
    grid = np.indices(dims).reshape(len(dims), -1)
    size = "x".join(str(dims[i]) for i in others)
    out = []
    for col in range(grid.shape[1]):
        pos = ",".join(str(grid[i, col]) for i in others)
        out.append(f"{ids[grid[feat, col]]}@{pos}/{size}")
    return out


@rule("Flatten", grid=True, shape_only=True, keeps_sign=True)
@rule("Squeeze", "Unsqueeze", grid=True, shape_only=True, keeps_sign=True, axes=size1_axes)
def _reshape(p: Walk, k, node, ins):
    tu = ins[0]
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    in_shape = p.gi.shape(node.input[0])
    out_shape = p.gi.shape(node.output[0])
    # (a symbolic batch in front is fine: the static rule below knows it)
    static = (
        in_shape is not None and out_shape is not None and all(isinstance(d, int) for d in in_shape[1:] + out_shape[1:])
    )
    try:
        return _follow_reshape(p, k, node, tu, where, in_shape, out_shape, static)
    except UnitAxisDropped as gone:  # a value head's squeeze(-1): the tensor is that one unit, compared whole
        p.notes.append(f"{where}: drops the axis of its one unit {gone.unit!r}; what reads it carries no unit axis")
        return [None]


class UnitAxisDropped(Exception):
    """A reshape that drops the size-1 axis of a tensor's one unit."""

    def __init__(self, unit: str):
        super().__init__(unit)
        self.unit = unit


def _follow_reshape(p: Walk, k, node, tu: TU, where: str, in_shape, out_shape, static: bool) -> list:
    """The units after the reshape: on the shapes shape inference gives (static), else on concrete ones."""
    if tu.grid or not static:  # heads, or dims shape inference left open: line them up on concrete shapes
        moved = _reshape_concrete(p, node, tu, where, required=bool(tu.grid))
        if moved is not None:
            return [moved]
    if in_shape is not None and len(in_shape) != tu.rank:
        raise SurgeryError(
            f"{where}: its input is declared with shape {in_shape} but carries units on axis {tu.axis} of "
            f"rank {tu.rank}; the model's shapes contradict each other"
        )
    if in_shape is None or out_shape is None:
        out_shape = _fallback_out_shape(p, node, tu, in_shape)
        if in_shape is None:
            in_shape = [None] * tu.rank
            in_shape[tu.axis] = len(tu.ids)
    if out_shape is None:
        why = f" ({p.shapes.error})" if p.shapes.error else ""  # the shape probe's failure, when it ran
        raise SurgeryError(
            f"{where}: cannot tell the shapes around this reshape of unit-carrying data{why}; run onnx shape "
            "inference or give static shapes"
        )
    in_shape = [d if isinstance(d, int) else None for d in in_shape]  # symbolic dims are unknown sizes
    out_shape = [d if isinstance(d, int) else None for d in out_shape]
    if node.op_type == "Reshape":
        given = p.gi.const(node.input[1])
        if given is not None:  # the constant target fills dims shape inference left symbolic
            target = [int(x) for x in np.asarray(given).ravel()]
            if len(target) == len(out_shape):
                out_shape = [
                    t if t > 0 else (in_shape[i] if t == 0 and i < len(in_shape) else d)
                    for i, (t, d) in enumerate(zip(target, out_shape))
                ]
    in_shape[tu.axis] = len(tu.ids)
    try:
        moved = reshape_units(tu, in_shape, out_shape)
    except SurgeryError as exc:
        raise SurgeryError(f"{where}: {exc}") from None
    if moved is None and static:  # the unit axis cut in two (heads): follow it on concrete shapes
        moved = _reshape_concrete(p, node, tu, where, required=False)
    if moved is None:
        if not out_shape or not isinstance(out_shape[-1], int):
            raise SurgeryError(
                f"{where}: reshape from {in_shape} to {list(out_shape)} mixes the unit axis (axis {tu.axis}) "
                "with other axes in a way onnx-surgery cannot follow"
            )
        # units that cannot be followed: ids of this model alone, so whatever reads them is initialised, not copied
        p.notes.append(
            f"{where}: reshape from {in_shape} to {list(out_shape)} mixes the unit axis with other axes; "
            "the features after it have no partner and are initialised, not copied"
        )
        return [TU(len(out_shape) - 1, p.new_ids(f"?{p.gi.where}:{node.name or k}", out_shape[-1]), len(out_shape))]
    return [moved]


def _reshape_concrete(p: Walk, node, tu: TU, where: str, required: bool) -> TU | None:
    """The reshape followed on the shapes of two samples (see shapes.py); a unit axis cut in two
    (a projection split into heads) gives a grid whose cells are renamed by their place in it."""
    if required:
        a, b = need_shapes(p.shapes, node.input[0], where), need_shapes(p.shapes, node.output[0], where)
    else:
        got_a, got_b = p.shapes.get(node.input[0]), p.shapes.get(node.output[0])
        if got_a is None or got_b is None:
            return None
        a, b = got_a, got_b
    # per sample: ("plain", axis, ids, rank) or ("grid", digits, pieces, whole)
    results: list[tuple] = []
    plain: list[tuple | None] = []
    for in_s, out_s in zip(a, b):
        if len(in_s) != tu.rank:
            raise SurgeryError(f"{where}: its input has shape {in_s} but carries units of rank {tu.rank}")
        if not tu.grid:
            if in_s[tu.axis] != len(tu.ids):
                raise SurgeryError(
                    f"{where}: its input has {in_s[tu.axis]} positions on axis {tu.axis}, which carries "
                    f"{len(tu.ids)} units"
                )
            moved = reshape_units(tu, in_s, out_s)
            plain.append(None if moved is None else ("plain", moved.axis, tuple(moved.ids), moved.rank))
    if plain and None not in plain and plain[0] == plain[1]:
        results = [r for r in plain if r is not None]  # all of them
    else:
        # a plain axis merged with the batch reads as batch-dependent ids: it is a head axis merged into
        # the batch (tf2onnx's attention einsums: [B, heads, T, T] -> [B*heads, T, T]), a grid digit
        for in_s, out_s in zip(a, b):
            try:
                grid, pieces = heads.reshape_grid(tu, in_s, out_s)
            except SurgeryError as exc:
                if plain and None not in plain and not required:
                    return None
                raise SurgeryError(f"{where}: {exc}") from None
            results.append(("grid", tuple(g[:3] for g in grid), tuple(map(tuple, pieces)), tuple(g[3] for g in grid)))
    first, second = results
    if first[:3] != second[:3]:
        if not required:
            return None
        raise SurgeryError(
            f"{where}: where its units go depends on the batch size ({list(a[0])} -> {list(b[0])}); "
            "onnx-surgery cannot follow it"
        )
    if first[0] == "plain":
        return TU(first[1], list(first[2]), first[3])
    ids = p.table.resolve(tu.ids)
    old_grid = heads.grid_of(tu)
    for g, cut in enumerate(first[2]):
        names = heads.split_names(ids, old_grid, g, list(cut))
        if names:
            p.rename(names)
            ids = [names.get(u, u) for u in ids]
    grid = [dig + (w1 and w2,) for dig, w1, w2 in zip(first[1], first[3], second[3])]
    if not grid:  # no axis of the output holds the (one) unit
        raise UnitAxisDropped(ids[0] if ids else "")
    return heads.make_tu(grid, ids, len(b[0]))


def _fallback_out_shape(p: Walk, node, tu: TU, in_shape):
    op = node.op_type
    if op == "Flatten" and in_shape is not None:
        a = attributes.axis(attr(node, "axis", 1), len(in_shape), f"{p.gi.where}: Flatten {node.name!r}", end=True)
        return [prod(in_shape[:a]), prod(in_shape[a:])]
    if op in ("Squeeze", "Unsqueeze"):
        axes = int_list(p, node, 1, "axes")
        if axes is None:
            return None
        shape = list(in_shape) if in_shape is not None else [None] * tu.rank
        shape[tu.axis] = len(tu.ids)
        if op == "Squeeze":
            if not shape or any(not -len(shape) <= a < len(shape) for a in axes):
                raise SurgeryError(
                    f"{p.gi.where}: Squeeze {node.name!r}: axes {axes} outside the rank {len(shape)} of its input"
                )
            dropped = {a % len(shape) for a in axes}
            return [d for i, d in enumerate(shape) if i not in dropped]
        out_rank = len(shape) + len(axes)
        if any(not -out_rank <= a < out_rank for a in axes) or len({a % out_rank for a in axes}) != len(axes):
            raise SurgeryError(
                f"{p.gi.where}: Unsqueeze {node.name!r}: axes {axes} are repeated or outside the output rank {out_rank}"
            )
        axes = sorted(a % out_rank for a in axes)
        it = iter(shape)
        return [1 if i in axes else next(it) for i in range(out_rank)]
    if op == "Reshape" and in_shape is not None:
        given = p.gi.const(node.input[1])
        if given is not None:
            target = [int(x) for x in np.asarray(given).ravel()]
            if any(d < -1 or (d == 0 and i >= len(in_shape)) for i, d in enumerate(target)):
                raise SurgeryError(
                    f"{p.gi.where}: Reshape {node.name!r}: target shape {target} is not valid for an input "
                    f"of rank {len(in_shape)}"
                )
            out = [in_shape[i] if d == 0 else (None if d == -1 else d) for i, d in enumerate(target)]
            return out
        if len(in_shape) > 2 and all(isinstance(d, int) for d in in_shape[1:]):
            return [None, prod(in_shape[1:])]  # tf2onnx's computed-shape flatten
    return None


def size1_moves(in_shape: list, out_shape: list) -> dict[int, int] | None:
    """For a reshape that only moves, adds or removes size-1 axes (tf2onnx's NHWC-to-NCHW Reshape of
    one channel): input axis -> output axis for the axes that survive, else None. The other axes keep
    their order; size-1 axes are matched in order when as many remain, otherwise they carry nothing."""
    ins = [d if isinstance(d, int) else None for d in in_shape]
    outs = [d if isinstance(d, int) else None for d in out_shape]
    big_in, big_out = [i for i, d in enumerate(ins) if d != 1], [i for i, d in enumerate(outs) if d != 1]
    if [ins[i] for i in big_in] != [outs[i] for i in big_out] or ins == outs:
        return None
    moves = dict(zip(big_in, big_out))
    ones_in, ones_out = [i for i, d in enumerate(ins) if d == 1], [i for i, d in enumerate(outs) if d == 1]
    if len(ones_in) == len(ones_out):
        moves.update(zip(ones_in, ones_out))
    return moves


def reshape_units(tu: TU, in_shape: list, out_shape: list) -> TU | None:
    """Where the unit axis goes through a reshape: kept whole, or merged with neighbours (flatten)."""
    a, n = tu.axis, len(tu.ids)
    # 0. only size-1 axes move, appear or vanish: the unit axis goes along (also a unit axis of size 1)
    moves = size1_moves(in_shape, out_shape)
    if moves is not None and a in moves:
        return TU(moves[a], tu.ids, len(out_shape))
    after = prod(in_shape[a + 1 :])
    before = prod(in_shape[:a])
    # 1. the axis survives as one axis of the same size
    # (the leading batch axis never becomes the unit axis of a tensor whose units were elsewhere)
    candidates = [
        b
        for b in range(len(out_shape))
        if out_shape[b] in (n, None) and after is not None and prod(out_shape[b + 1 :]) == after and (b > 0 or a == 0)
    ]
    exact = [b for b in candidates if out_shape[b] == n]
    for b in exact + candidates:
        if before is None or prod(out_shape[:b]) in (None, before):
            return TU(b, tu.ids, len(out_shape))
    # 2. the axis merges with neighbours into one axis
    for b in range(len(out_shape)):
        tail = prod(out_shape[b + 1 :])
        if tail is None:
            continue
        for i1 in range(a + 1, len(in_shape) + 1):
            if prod(in_shape[i1:]) != tail:
                continue
            for i0 in range(a, -1, -1):
                dims = in_shape[i0:i1]
                size = prod(dims)
                if size is None:
                    break
                if out_shape[b] in (size, None) and (i0 > 0 or b == 0):
                    if out_shape[b] is None and i0 == a and i1 == a + 1:
                        continue
                    return TU(b, flat_ids(tu.ids, dims, a - i0), len(out_shape))
    return None


@rule("Reshape", grid=True, shape_only=True, keeps_sign=True, axes=size1_axes)
def _reshape_or_repeat_kv(p: Walk, k, node, ins):
    """Grouped-query attention's repeat_kv, `reshape(expand(unsqueeze(kv, a)), heads axis a-1 times n_rep)`:
    each key/value head is repeated n_rep times to meet its group of query heads. The copies get ids
    of their own (`<id>~rep<r>`), so a query head pairs with its copy of the key head and the key
    projection's units stay one set. Any other Reshape: the general rule."""
    moved = repeat_kv(p, node)
    return [moved] if moved is not None else _reshape(p, k, node, ins)
