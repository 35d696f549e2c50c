"""Attention: MatMul of two computed operands (Q K^T, weights times V), the ONNX Attention op, and
the patterns of Hugging Face exports that the shape rules ask about (rotate_half, repeat_kv)."""

from __future__ import annotations

import numpy as np

from .. import heads
from ..contract import PARAM_MAP_KEY
from ..errors import SurgeryError
from ..graph import attr
from ..units import TU
from .common import int_list
from .registry import Walk, rule


@rule("MatMul", grid=True)
def matmul_activations(p: Walk, k, node, ins):
    """A times B, both computed (Q K^T, attention times V): the contracted axis pairs the units of
    both operands and carries none after; the other axes keep theirs (the head axis survives)."""
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    found = [t.rank if t else p.rank(n) for t, n in zip(ins, node.input)]
    ranks = [r for r in found if r is not None]
    if len(ranks) < len(found) or any(r < 2 for r in ranks):
        raise SurgeryError(
            f"{where}: a MatMul of rank {found} with unit-carrying operands; only rank 2 or more is followed"
        )
    r = max(ranks)
    # per operand: (its units, their grid, the digits it keeps, those it contracts, its rank), None: no units
    sides: list[tuple[TU, list[tuple], list[tuple], list[tuple], int] | None] = []
    for j, (tu, rk) in enumerate(zip(ins, ranks)):
        if tu is None:
            sides.append(None)
            continue
        grid = heads.grid_of(tu)
        c_axis = rk - 1 if j == 0 else rk - 2
        kept = [(g[0] + r - rk,) + tuple(g[1:]) for g in grid if g[0] != c_axis]
        con = [g for g in grid if g[0] == c_axis]
        sides.append((tu, grid, kept, con, rk))
    carrying = [s for s in sides if s is not None]
    cons = [s for s in carrying if s[3]]
    if len(cons) == 2:
        (ta, _, _, ca, _), (tb, _, _, cb, _) = cons
        if [g[1:3] for g in ca] != [g[1:3] for g in cb]:
            raise SurgeryError(
                f"{where}: the contracted axis carries {[g[1] for g in ca]} units in one operand and "
                f"{[g[1] for g in cb]} in the other"
            )
        hd = int(np.prod([g[1] for g in ca]))
        for tu in (ta, tb):
            for b in {heads.base(u) for u in p.table.resolve(tu.ids)}:
                p.head_dims[b] = hd
    elif len(cons) == 1:
        j = sides.index(cons[0])
        src = weight_source(p, node.input[1 - j])
        if src is not None:
            raise runtime_weight(p, where, node.input[1 - j], src)
        p.mixers.append((f"MatMul {p.gi.node_label(k)} sums over units with a computed operand", cons[0][0].ids))
    # one attention head has no head axis: name its units as head 0 of a split (as a model with more heads does)
    for j, s in enumerate(sides):
        other = sides[1 - j]
        if s is None or s[0].grid or (other is not None and other[2]):
            continue
        unit_axis = s[0].axis
        if (j == 0 and unit_axis == s[4] - 1) or (j == 1 and unit_axis >= s[4] - 2):
            p.rename(heads.split_names(p.table.resolve(s[0].ids), heads.grid_of(s[0]), 0, [1, len(s[0].ids)]))
    # the kept digits: a batch axis both operands carry (heads) pairs position by position
    out_digits: list[tuple] = []
    owners: list[set[int]] = []
    for j, s in enumerate(sides):
        if s is None:
            continue
        for g in s[2]:
            same = next((i for i, d in enumerate(out_digits) if d[0] == g[0]), None)
            if same is not None:
                if out_digits[same][1:3] != g[1:3]:
                    raise SurgeryError(
                        f"{where}: its operands carry {out_digits[same][1]} and {g[1]} heads on axis {g[0]}"
                    )
                owners[same].add(j)
                continue
            out_digits.append(g)
            owners.append({j})
    if not out_digits:
        return [None]
    for j, s in enumerate(sides):  # all kept digits are one operand's own, and it contracted none: its cells
        if s is not None and not s[3] and all(j in o for o in owners) and len(s[2]) == len(s[1]):
            return [heads.make_tu(s[2], s[0].ids, r)]
    n = int(np.prod([d[1] for d in out_digits]))
    return [heads.make_tu(out_digits, p.new_ids(f"{node.name or k}.heads", n), r)]


@rule("Attention", grid=True)
def _attention(p: Walk, k, node, ins):
    """The ONNX Attention op (opset 23): Y carries V's units (its heads and their dims); Q and K
    contract their head dims. 3-D inputs [batch, seq, heads*head_dim] are split by q_num_heads."""
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    q, kk, v = (list(ins) + [None] * 3)[:3]
    if v is None:
        raise SurgeryError(f"{where}: its values carry no units but its queries or keys do")
    if q is not None and kk is not None:
        if [g[1:3] for g in heads.grid_of(q)][-1:] != [g[1:3] for g in heads.grid_of(kk)][-1:]:
            raise SurgeryError(f"{where}: queries and keys carry different head dims")
        hd = heads.grid_of(q)[-1][1]
        for tu in (q, kk):
            for b in {heads.base(u) for u in p.table.resolve(tu.ids)}:
                p.head_dims[b] = hd
    if v.rank == 3 and not v.grid:
        nq, nkv = int(attr(node, "q_num_heads", 0)), int(attr(node, "kv_num_heads", 0))
        if not nq or nq != nkv or len(v.ids) % nkv:
            raise SurgeryError(
                f"{where}: 3-D attention with {nq} query heads and {nkv} key/value heads over "
                f"{len(v.ids)} value units; onnx-surgery follows equal head counts only"
            )
        for tu in (q, kk, v):
            if tu is not None:
                p.rename(heads.split_names(p.table.resolve(tu.ids), heads.grid_of(tu), 0, [nkv, len(tu.ids) // nkv]))
    outs = [v]
    if len(node.output) > 1:
        outs.append(kk)
    if len(node.output) > 2:
        outs.append(v)
    return (outs + [None] * len(node.output))[: len(node.output)]


def weight_source(p: Walk, name: str) -> str | None:
    """The weight a tensor is computed from when it depends on no graph input, else None."""
    seen, todo, found = set(), [name], None
    while todo:
        t = todo.pop()
        if t in seen or not t:
            continue
        seen.add(t)
        if t in p.gi.weights:
            if len(p.gi.weights[t].dims) >= 2:
                found = found or t
            continue
        if t in p.gi.input_names or t not in p.gi.producer or len(seen) > 64:
            return None
        todo.extend(p.gi.node(p.gi.producer[t]).input)
    return found


def runtime_weight(p: Walk, where: str, name: str, src: str) -> SurgeryError:
    """The refusal of a MatMul whose weight `name` is computed at run time from initializer `src`."""
    ops = ", ".join(weight_ops(p, name)) or "other ops"
    converted = any(m.key == PARAM_MAP_KEY for m in p.gi.model.metadata_props)
    advice = (
        "fold those ops into an initializer of its own (constant folding at any size)"
        if converted  # converters.torch.export wrote it already: sending the user back there is no help
        else "export with onnx_surgery.converters.torch.export, which gives each block its own initializer"
    )
    return SurgeryError(
        f"{where} multiplies units by a weight computed at run time from initializer {src!r} "
        f"(through {ops}; onnx-surgery follows a weight read directly or through one Transpose); {advice}"
    )


def weight_ops(p: Walk, name: str) -> list[str]:
    """The op types between a weight and `name` (at most 8, nearest first), for a message."""
    ops: list[str] = []
    t = name
    while t in p.gi.producer and t not in p.gi.weights and len(ops) < 8:
        node = p.gi.node(p.gi.producer[t])
        ops.append(node.op_type)
        t = next((i for i in node.input if i in p.gi.weights), node.input[0] if node.input else "")
    return list(dict.fromkeys(ops))


def halves_of(p: Walk, node) -> str | None:
    """The tensor whose Slices (each maybe negated) along the concat axis this Concat puts back
    together in another order, covering it whole; else None."""
    gi = p.gi
    src, pieces = None, []
    for name in node.input:
        t = name
        if t in gi.producer and gi.node(gi.producer[t]).op_type == "Neg":
            t = gi.first_input(t) or ""
        if t not in gi.producer or gi.node(gi.producer[t]).op_type != "Slice":
            return None
        sl = gi.node(gi.producer[t])
        starts, ends = int_list(p, sl, 1, "starts"), int_list(p, sl, 2, "ends")
        axes, steps = int_list(p, sl, 3, "axes"), int_list(p, sl, 4, "steps")
        if (
            starts is None
            or ends is None
            or len(starts) != 1
            or (steps and steps != [1])
            or (src not in (None, sl.input[0]))
        ):
            return None
        src = sl.input[0]
        pieces.append((axes[0] if axes else 0, starts[0], ends[0]))
    tu = p.units.get(src) if src else None
    shape = gi.shape(src) if src else None
    if tu is None or not shape or len(pieces) < 2:
        return None
    rank = len(shape)
    axis = int(attr(node, "axis")) % rank
    n = shape[axis]
    if not isinstance(n, int) or any(a % rank != axis for a, _, _ in pieces):
        return None
    spans = sorted((r.start, len(r)) for r in (range(*slice(s, e).indices(n)) for _, s, e in pieces))
    pos = 0
    for start, size in spans:
        if start != pos:
            return None
        pos += size
    return src if pos == n and (tu.grid or tu.axis == axis) else None


def repeat_kv(p: Walk, node) -> TU | None:
    gi = p.gi
    ex = gi.node(gi.producer[node.input[0]]) if node.input[0] in gi.producer else None
    if ex is None or ex.op_type != "Expand" or ex.input[0] not in gi.producer:
        return None
    un = gi.node(gi.producer[ex.input[0]])
    if un.op_type != "Unsqueeze":
        return None
    src = un.input[0]
    tu = p.units.get(src)
    axes = int_list(p, un, 1, "axes")
    s_in, s_ex, s_out = gi.shape(src), gi.shape(ex.output[0]), gi.shape(node.output[0])
    if tu is None or not tu.grid or axes is None or len(axes) != 1 or not s_in or not s_ex or not s_out:
        return None
    a = axes[0] % (len(s_in) + 1)
    digits = [i for i, g in enumerate(tu.grid) if g[0] == a - 1]
    if a == 0 or len(digits) != 1 or len(s_out) != len(s_in) or not isinstance(s_ex[a], int):
        return None
    g = digits[0]
    axis, n, inner, whole = tu.grid[g]
    rep = s_ex[a]
    if inner != 1 or not whole or s_out[a - 1] != n * rep:
        return None
    sizes = [d[1] for d in tu.grid]
    cells = np.arange(len(tu.ids)).reshape(sizes)
    cells = np.repeat(np.expand_dims(cells, g + 1), rep, axis=g + 1)  # head h, copy r -> head h*rep + r
    reps = np.broadcast_to(np.arange(rep).reshape([1] * (g + 1) + [rep] + [1] * (len(sizes) - g - 1)), cells.shape)
    ids = [p.table.add(f"{tu.ids[c]}~rep{r}") for c, r in zip(cells.ravel(), reps.ravel())]
    grid = list(tu.grid)
    grid[g] = (axis, n * rep, 1, True)
    return heads.make_tu(grid, ids, tu.rank)
