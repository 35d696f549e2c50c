"""How unit ids flow through each op type: a registry of small rules.

A rule gets the node and the units of its inputs (a TU or None for each) and
returns the units of its outputs. An op that is not in the registry is an error
when one of its inputs carries units, and ignored otherwise (shape arithmetic).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from . import attributes
from .errors import SurgeryError
from .ids import MAX_UNITS, check_count
from .graph import GraphIndex, attr
from . import heads
from .layers import Layer
from .shapes import RuntimeShapes, need as need_shapes
from .units import TU, UnitTable

Rule = Callable[["Propagation", int, object, list], list]
RULES: dict[str, Rule] = {}
GRID_RULES: set[str] = set()   # rules that also follow units spread over several axes (heads)


def rule(*op_types: str, grid: bool = False):
    def register(fn: Rule) -> Rule:
        for op in op_types:
            RULES[op] = fn
            if grid:
                GRID_RULES.add(op)
        return fn
    return register


def covered_ops() -> list[str]:
    return sorted(RULES)


# -- helpers -------------------------------------------------------------------

def _prod(dims) -> int | None:
    n = 1
    for d in dims:
        if not isinstance(d, int):
            return None
        n *= d
    return n


def flat_ids(ids: list[str], dims: list[int], feat: int) -> list[str]:
    """Ids of the features made by merging axes `dims` (C order), the unit axis at `feat`:
    each is its unit id with its position, e.g. '7@1,2/3x3' (size-1 axes dropped)."""
    others = [i for i in range(len(dims)) if i != feat and dims[i] > 1]
    if not others:
        return list(ids)
    if any(d < 0 for d in dims):
        raise SurgeryError(f"flattening {list(dims)}: a negative dimension")
    if _prod(dims) > MAX_UNITS:
        raise SurgeryError(f"flattening {list(dims)} makes {_prod(dims)} features, more than onnx-surgery handles ({MAX_UNITS})")
    grid = np.indices(dims).reshape(len(dims), -1)
    size = "x".join(str(dims[i]) for i in others)
    out = []
    for col in range(grid.shape[1]):
        pos = ",".join(str(grid[i, col]) for i in others)
        out.append(f"{ids[grid[feat, col]]}@{pos}/{size}")
    return out


# -- the propagation -----------------------------------------------------------

class Propagation:
    def __init__(self, gi: GraphIndex, layers: list[Layer], inputs: dict[str, TU | None], table: UnitTable):
        self.gi = gi
        self.table = table
        self.units: dict[str, TU | None] = dict(inputs)
        self.layer_of: dict[int, Layer] = {}
        for layer in layers:
            for k in layer.nodes:
                self.layer_of[k] = layer
        self.mixers: list[tuple[str, list[str]]] = []   # (where, ids) of ops that mix all units of an axis
        self.notes: list[str] = []
        self.head_dims: dict[str, int] = {}   # layer whose units an attention contracts -> head_dim
        self.shapes = RuntimeShapes(gi)

    def rename(self, names: dict[str, str] | None) -> None:
        """Give units the names of their place in a head split (both models name them alike)."""
        for old, new in (names or {}).items():
            self.table.rename(old, new)

    def rank(self, name: str, fallback: int | None = None) -> int | None:
        s = self.gi.shape(name)
        return len(s) if s is not None else fallback

    def new_ids(self, prefix: str, n: int) -> list[str]:
        check_count(n, self.gi.where)
        return [self.table.add(f"{prefix}:{k}") for k in range(n)]

    def run(self) -> None:
        for k in self.gi.order:
            node = self.gi.node(k)
            ins = [self.units.get(i) if i else None for i in node.input]
            layer = self.layer_of.get(k)
            if layer is not None:
                outs = self._layer(k, node, layer, ins)
            elif not any(ins):
                outs = [None] * len(node.output)
            else:
                fn = RULES.get(node.op_type)
                if fn is None or node.domain not in ("", "ai.onnx"):
                    carried = next(i for i, t in zip(node.input, ins) if t)
                    raise SurgeryError(
                        f"{self.gi.where}: {self.gi.node_label(k)} ({node.op_type}) reads unit-carrying tensor {carried!r} "
                        "and onnx-surgery has no rule for this op; see README 'Supported ops'")
                if node.op_type not in GRID_RULES and any(t is not None and t.grid for t in ins):
                    raise SurgeryError(
                        f"{self.gi.where}: {self.gi.node_label(k)} ({node.op_type}) reads attention heads (units spread "
                        "over several axes) and onnx-surgery has no rule for this op on them")
                outs = fn(self, k, node, ins)
            for name, tu in zip(node.output, outs):
                if name:
                    if tu is not None and isinstance(tu.rank, int) and not 0 <= tu.axis < tu.rank:
                        raise SurgeryError(f"{self.gi.where}: {self.gi.node_label(k)}: output {name!r} is declared with rank "
                                           f"{tu.rank} but carries units on axis {tu.axis}; the model's shapes contradict each other")
                    self.units[name] = tu

    # -- layers ----------------------------------------------------------------
    def _layer(self, k, node, layer: Layer, ins) -> list:
        where = f"{self.gi.where}: layer {layer.id!r} ({self.gi.node_label(k)})"
        if k != layer.node:  # the bias Add of a MatMul: units pass (a table's Slice: none yet)
            data = next((t for t in ins if t), None)
            return [data] + [None] * (len(node.output) - 1)
        if layer.kind == "embedding":
            layer.in_ids = None
        else:
            tu = self.units.get(layer.data_input)
            rank = self.rank(layer.data_input, tu.rank if tu else None)
            axis = layer.in_axis
            if axis is not None and axis < 0 and rank:
                axis += rank
                layer.in_axis = axis
            if tu is None:
                layer.in_ids = self.new_ids(f"{layer.key}.in", layer.attrs["in_size"])
            else:
                if tu.grid and axis != 0 and all(g[0] == 0 for g in tu.grid):
                    # units a reshape folded into the samples and never took out again (channels into the
                    # batch axis): they cannot be followed, so what reads them is initialised, not copied
                    self.notes.append(f"{where}: its input mixes the unit axis with the batch axis (a reshape folded "
                                      "the units into the samples); its inputs have no partner and are initialised, "
                                      "not copied")
                    tu = TU(axis, self.new_ids(f"?{self.gi.where}:{layer.key}.in", layer.attrs["in_size"]), rank)
                if tu.grid:
                    raise SurgeryError(f"{where} reads units spread over several axes (attention heads not merged back)")
                if tu.axis != axis:
                    raise SurgeryError(f"{where} reads its input units on axis {axis}, but they are on axis {tu.axis} "
                                       "of its input; state the axis with onnx_surgery.axis.<input>")
                if len(tu.ids) != layer.attrs["in_size"]:
                    raise SurgeryError(f"{where} has {layer.attrs['in_size']} inputs but its input carries {len(tu.ids)} unit ids")
                layer.in_ids = tu.ids
        if layer.tied or layer.identity:
            out = list(layer.in_ids)
            if layer.out_size is not None and len(out) != layer.out_size:
                raise SurgeryError(f"{where}: {layer.out_size} parameters per unit but {len(out)} input units")
        elif layer.out_units_override is not None:
            if len(layer.out_units_override) != layer.out_size:
                raise SurgeryError(f"{where}: out_units lists {len(layer.out_units_override)} ids for {layer.out_size} units")
            out = [self.table.add(f"{layer.key}:{u}") for u in layer.out_units_override]
        else:
            out = self.new_ids(layer.key, layer.out_size)
        layer.out_ids = out
        if layer.kind == "layernorm":
            self.mixers.append((f"LayerNormalization of layer {layer.id!r}", out))
        result = []
        by_name = dict(layer.out_tensors)
        if layer.attrs.get("bias_node") is not None:  # MatMul then Add: the MatMul's output carries the units too
            by_name[node.output[0]] = self.rank(node.output[0], layer.in_axis + 1) - 1
        for name in node.output:
            if name in by_name:
                rank = self.rank(name, by_name[name] + 1)
                result.append(TU(by_name[name], out, rank))
            else:
                result.append(None)
        return result


# -- rules ---------------------------------------------------------------------

UNARY = ("Relu", "LeakyRelu", "Tanh", "Sigmoid", "Elu", "Selu", "Celu", "Softplus", "Softsign", "Gelu", "HardSigmoid",
         "HardSwish", "Mish", "ThresholdedRelu", "Clip", "Identity", "Dropout", "Cast", "CastLike", "Neg", "Abs", "Exp",
         "Log", "Sqrt", "Reciprocal", "Erf", "Floor", "Ceil", "Round", "Sign", "Sin", "Cos", "Swish",
         "MaxPool", "AveragePool", "LpPool", "Resize", "Upsample",
         "LRN", "IsNaN", "IsInf")


@rule(*UNARY, grid=True)
def _unary(p: Propagation, k, node, ins):
    data = ins[0]
    return [data] + [None] * (len(node.output) - 1) if data else [None] * len(node.output)


@rule("Softmax", "LogSoftmax", "Hardmax", grid=True)
def _softmax(p: Propagation, k, node, ins):
    tu = ins[0]
    axis = attributes.axis(attr(node, "axis", -1), tu.rank, f"{p.gi.where}: {p.gi.node_label(k)}")
    if axis in [g[0] for g in heads.grid_of(tu)]:   # over keys in attention: no units there
        p.mixers.append((f"{node.op_type} {p.gi.node_label(k)} over the unit axis", tu.ids))
    return [tu]


@rule("Pad")
def _pad(p: Propagation, k, node, ins):
    tu = ins[0]
    pads = p.gi.const(node.input[1]) if len(node.input) > 1 else attr(node, "pads")
    axes = p.gi.const(node.input[3]) if len(node.input) > 3 and node.input[3] else None
    if pads is None:
        raise SurgeryError(f"{p.gi.where}: {p.gi.node_label(k)} pads by a computed amount over unit-carrying data")
    pads = np.asarray(pads).ravel()
    n = len(pads) // 2
    axes = [attributes.axis(int(a), tu.rank, f"{p.gi.where}: {p.gi.node_label(k)}", "axes") for a in axes] \
        if axes is not None else list(range(n))
    for i, a in enumerate(axes):
        if a == tu.axis and (pads[i] != 0 or pads[i + n] != 0):
            raise SurgeryError(f"{p.gi.where}: {p.gi.node_label(k)} pads the unit axis; pad only spatial axes")
    return [tu]


def _aligned(tu: TU, rank: int) -> int:
    return tu.axis + (rank - tu.rank)


@rule("Add", "Sub", "Mul", "Div", "Pow", "Max", "Min", "Mean", "Sum", "PRelu", "Where",
      "Equal", "Less", "Greater", "LessOrEqual", "GreaterOrEqual", "And", "Or", "Xor", "BitShift", "Mod", grid=True)
def _elementwise(p: Propagation, k, node, ins):
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    out_rank = p.rank(node.output[0])
    carried = [t for t in ins if t]
    if out_rank is None:
        ranks = [p.rank(i) for i in node.input if i]
        out_rank = max([r for r in ranks if r is not None] + [t.rank for t in carried])
    if any(t.grid for t in carried):   # heads: every operand that carries them carries the same layout
        grids = [[(g[0] + out_rank - t.rank,) + tuple(g[1:]) for g in heads.grid_of(t)] for t in carried]
        for t, g in zip(carried[1:], grids[1:]):
            if [x[:3] for x in g] != [x[:3] for x in grids[0]]:
                raise SurgeryError(f"{where}: its operands carry attention heads laid out differently")
            p.table.unify(carried[0].ids, t.ids, where)
        return [heads.make_tu(grids[0], carried[0].ids, out_rank)] + [None] * (len(node.output) - 1)
    first = carried[0]
    axis = _aligned(first, out_rank)
    ids = first.ids
    for other in carried[1:]:
        if _aligned(other, out_rank) != axis:
            raise SurgeryError(f"{where}: its operands carry units on different axes; cannot pair them")
        p.table.unify(ids, other.ids, where)
    # a constant operand that varies along the unit axis is a per-unit parameter outside any layer
    for name, t in zip(node.input, ins):
        if t is None and name:
            shape = p.gi.shape(name)
            if shape:
                a = axis - (out_rank - len(shape))
                if 0 <= a < len(shape) and shape[a] not in (1, None) and shape[a] == len(ids):
                    p.notes.append(f"{node.op_type} {p.gi.node_label(k)}: constant {name!r} has one value per unit; "
                                   "it is not a layer and keeps the new model's values")
    return [TU(axis, ids, out_rank)] + [None] * (len(node.output) - 1)


@rule("Transpose", grid=True)
def _transpose(p: Propagation, k, node, ins):
    tu = ins[0]
    perm = attributes.perm(attr(node, "perm"), tu.rank, f"{p.gi.where}: {p.gi.node_label(k)}")
    if tu.grid:
        return [heads.move_axes(tu, {a: perm.index(a) for a in range(tu.rank)}, tu.rank)]
    return [TU(perm.index(tu.axis), tu.ids, tu.rank)]


@rule("Concat")
def _concat(p: Propagation, k, node, ins):
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    rank = p.rank(node.output[0]) or next(t.rank for t in ins if t)
    axis = attributes.axis(attr(node, "axis"), rank, where)
    carried = [t for t in ins if t]
    if all(t.axis == axis for t in carried):
        ids: list[str] = []
        for i, (name, t) in enumerate(zip(node.input, ins)):
            if t is not None:
                ids += t.ids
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


def _int_list(p: Propagation, node, input_index: int, attr_name: str):
    if len(node.input) > input_index and node.input[input_index]:
        v = p.gi.const(node.input[input_index])
        if v is not None and not np.issubdtype(np.asarray(v).dtype, np.integer):   # (the checker leaves input types alone)
            raise SurgeryError(f"{p.gi.where}: {node.op_type} {node.name!r}: its input {node.input[input_index]!r} "
                               f"({attr_name}) holds {np.asarray(v).dtype} values; {node.op_type} takes integers there")
        return None if v is None else [int(x) for x in np.asarray(v).ravel()]
    v = attr(node, attr_name)
    return None if v is None else [int(x) for x in v]


@rule("Split", grid=True)
def _split(p: Propagation, k, node, ins):
    tu = ins[0]
    axis = attributes.axis(attr(node, "axis", 0), tu.rank, f"{p.gi.where}: {p.gi.node_label(k)}")
    if tu.grid and axis not in [g[0] for g in tu.grid]:
        return [tu] * len(node.output)
    if axis != tu.axis:
        return [tu] * len(node.output)
    sizes = _int_list(p, node, 1, "split")
    n = len(tu.ids) if not tu.grid else tu.grid[-1][1]
    if sizes is None:
        parts = len(node.output)
        step = -(-n // parts)
        sizes = [min(step, n - i * step) for i in range(parts)]
    if tu.grid:
        where = f"{p.gi.where}: {p.gi.node_label(k)}"
        return [heads.pick(tu, axis, list(range(st, st + sz)), True, where)
                for st, sz in zip(np.cumsum([0] + sizes[:-1]), sizes)]
    if len(sizes) > 1 and len(set(sizes)) == 1:   # a packed projection cut in equal blocks (q, k, v)
        rows = heads.split_names(p.table.resolve(tu.ids), [(axis, n, 1, True)], 0, [len(sizes), sizes[0]])
        p.rename(rows)
    out, start = [], 0
    for s in sizes:
        out.append(TU(axis, tu.ids[start:start + s], tu.rank))
        start += s
    return out


@rule("Slice", grid=True)
def _slice(p: Propagation, k, node, ins):
    tu = ins[0]
    if tu is None:
        raise SurgeryError(f"{p.gi.where}: {p.gi.node_label(k)} slices by unit-carrying bounds")
    starts = _int_list(p, node, 1, "starts")
    ends = _int_list(p, node, 2, "ends")
    axes = _int_list(p, node, 3, "axes")
    steps = _int_list(p, node, 4, "steps")
    if starts is None or ends is None or (len(node.input) > 3 and node.input[3] and axes is None):
        raise SurgeryError(f"{p.gi.where}: {p.gi.node_label(k)} slices unit-carrying data by computed bounds")
    axes = [attributes.axis(a, tu.rank, f"{p.gi.where}: {p.gi.node_label(k)}", "axes")
            for a in (axes if axes is not None else range(len(starts)))]
    steps = steps or [1] * len(starts)
    if 0 in steps:
        raise SurgeryError(f"{p.gi.where}: {p.gi.node_label(k)}: a slice step of 0")
    if tu.grid:
        for a, s, e, st in zip(axes, starts, ends, steps):
            on = [g for g in tu.grid if g[0] == a]
            if on and tu is not None:
                tu = heads.pick(tu, a, list(range(*slice(s, e, st).indices(on[0][1]))), True,
                                f"{p.gi.where}: {p.gi.node_label(k)}")
        return [tu]
    ids = tu.ids
    for a, s, e, st in zip(axes, starts, ends, steps):
        if a == tu.axis:
            n = len(ids)
            ids = [ids[i] for i in range(*slice(s, e, st).indices(n))]
    return [TU(tu.axis, ids, tu.rank)]


@rule("Gather", grid=True)
def _gather(p: Propagation, k, node, ins):
    tu = ins[0]
    if tu is None:
        raise SurgeryError(f"{p.gi.where}: {p.gi.node_label(k)} uses unit-carrying values as indices")
    axis = attributes.axis(attr(node, "axis", 0), tu.rank, f"{p.gi.where}: {p.gi.node_label(k)}")
    idx = p.gi.const(node.input[1])
    idx_rank = len(p.gi.shape(node.input[1]) or ([] if idx is None else list(np.shape(idx))))
    if tu.grid:
        where = f"{p.gi.where}: {p.gi.node_label(k)}"
        if axis in [g[0] for g in tu.grid]:
            if idx is None or np.ndim(idx) > 1:
                raise SurgeryError(f"{where} picks heads by computed or multi-dimensional indices")
            n = next(g[1] for g in tu.grid if g[0] == axis)
            return [heads.pick(tu, axis, [int(i) % n for i in np.ravel(idx)], np.ndim(idx) == 1, where)]
        shift = {a: (a if a < axis else a - 1 + idx_rank) for a in range(tu.rank)}
        return [heads.move_axes(tu, shift, tu.rank - 1 + idx_rank)]
    if axis == tu.axis:
        if idx is None:
            raise SurgeryError(f"{p.gi.where}: {p.gi.node_label(k)} picks units by computed indices")
        idx = np.asarray(idx)
        if idx.ndim != 1:
            return [None]  # a single unit picked out: no unit axis left
        return [TU(axis, [tu.ids[int(i)] for i in idx], tu.rank)]
    new_axis = tu.axis if tu.axis < axis else tu.axis - 1 + idx_rank
    return [TU(new_axis, tu.ids, tu.rank - 1 + idx_rank)]


@rule("MatMul", grid=True)
def _matmul_activations(p: Propagation, k, node, ins):
    """A times B, both computed (Q K^T, attention times V): the contracted axis pairs the units of
    both operands and carries none after; the other axes keep theirs (the head axis survives)."""
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    ranks = [t.rank if t else p.rank(n) for t, n in zip(ins, node.input)]
    if any(r is None or r < 2 for r in ranks):
        raise SurgeryError(f"{where}: a MatMul of rank {ranks} with unit-carrying operands; only rank 2 or more is followed")
    r = max(ranks)
    sides = []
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
            raise SurgeryError(f"{where}: the contracted axis carries {[g[1] for g in ca]} units in one operand and "
                               f"{[g[1] for g in cb]} in the other")
        hd = int(np.prod([g[1] for g in ca]))
        for tu in (ta, tb):
            for b in {heads.base(u) for u in p.table.resolve(tu.ids)}:
                p.head_dims[b] = hd
    elif len(cons) == 1:
        j = sides.index(cons[0])
        src = _weight_source(p, node.input[1 - j])
        if src is not None:
            raise SurgeryError(f"{where} multiplies units by a weight computed at run time from initializer {src!r} "
                               "(a packed projection cut by Slice/Split); export with converters.torch.export, which "
                               "gives each block its own initializer")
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
    out_digits, owners = [], []
    for j, s in enumerate(sides):
        if s is None:
            continue
        for g in s[2]:
            same = next((i for i, d in enumerate(out_digits) if d[0] == g[0]), None)
            if same is not None:
                if out_digits[same][1:3] != g[1:3]:
                    raise SurgeryError(f"{where}: its operands carry {out_digits[same][1]} and {g[1]} heads on axis {g[0]}")
                owners[same].add(j)
                continue
            out_digits.append(g)
            owners.append({j})
    if not out_digits:
        return [None]
    for j, s in enumerate(sides):   # all kept digits are one operand's own, and it contracted none: its cells
        if s is not None and not s[3] and all(j in o for o in owners) and len(s[2]) == len(s[1]):
            return [heads.make_tu(s[2], s[0].ids, r)]
    n = int(np.prod([d[1] for d in out_digits]))
    return [heads.make_tu(out_digits, p.new_ids(f"{node.name or k}.heads", n), r)]


@rule("Attention", grid=True)
def _attention(p: Propagation, k, node, ins):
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
            raise SurgeryError(f"{where}: 3-D attention with {nq} query heads and {nkv} key/value heads over "
                               f"{len(v.ids)} value units; onnx-surgery follows equal head counts only")
        for tu in (q, kk, v):
            if tu is not None:
                p.rename(heads.split_names(p.table.resolve(tu.ids), heads.grid_of(tu), 0, [nkv, len(tu.ids) // nkv]))
    outs = [v]
    if len(node.output) > 1:
        outs.append(kk)
    if len(node.output) > 2:
        outs.append(v)
    return (outs + [None] * len(node.output))[:len(node.output)]


def _weight_source(p: Propagation, name: str) -> str | None:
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


@rule("LayerNormalization", grid=False)
def _layernorm_no_weights(p: Propagation, k, node, ins):
    """A LayerNormalization without trainable tensors (elementwise_affine=False)."""
    tu = ins[0]
    axis = attributes.axis(attr(node, "axis", -1), tu.rank, f"{p.gi.where}: {p.gi.node_label(k)}")
    if tu.axis >= axis:
        p.mixers.append((f"LayerNormalization {p.gi.node_label(k)} over the unit axis", tu.ids))
    return [tu] + [None] * (len(node.output) - 1)


REDUCE = ("ReduceMean", "ReduceMax", "ReduceMin", "ReduceSum", "ReduceProd", "ReduceL1", "ReduceL2",
          "ReduceLogSum", "ReduceLogSumExp", "ReduceSumSquare")


@rule(*REDUCE, grid=True)
def _reduce(p: Propagation, k, node, ins):
    tu = ins[0]
    axes = _int_list(p, node, 1, "axes")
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


@rule("ArgMax", "ArgMin", "Shape", "Size", "NonZero", grid=True)
def _no_units(p: Propagation, k, node, ins):
    return [None] * len(node.output)


@rule("Expand", "Tile", grid=True)
def _expand(p: Propagation, k, node, ins):
    tu = ins[0]
    rank = p.rank(node.output[0], tu.rank)
    if tu.grid:
        if node.op_type == "Tile":
            raise SurgeryError(f"{p.gi.where}: {p.gi.node_label(k)} repeats attention heads")
        return [heads.move_axes(tu, {a: a + rank - tu.rank for a in range(tu.rank)}, rank)]
    if node.op_type == "Tile":
        reps = p.gi.const(node.input[1])
        if reps is None or int(np.asarray(reps).ravel()[tu.axis]) != 1:
            raise SurgeryError(f"{p.gi.where}: {p.gi.node_label(k)} repeats along the unit axis")
    return [TU(_aligned(tu, rank), tu.ids, rank)]


@rule("Flatten", "Reshape", "Squeeze", "Unsqueeze", grid=True)
def _reshape(p: Propagation, k, node, ins):
    tu = ins[0]
    where = f"{p.gi.where}: {p.gi.node_label(k)}"
    in_shape = p.gi.shape(node.input[0])
    out_shape = p.gi.shape(node.output[0])
    # (a symbolic batch in front is fine: the static rule below knows it)
    static = in_shape is not None and out_shape is not None and all(isinstance(d, int) for d in in_shape[1:] + out_shape[1:])
    if tu.grid or not static:   # heads, or dims shape inference left open: line them up on concrete shapes
        moved = _reshape_concrete(p, node, tu, where, required=bool(tu.grid))
        if moved is not None:
            return [moved]
    if in_shape is not None and len(in_shape) != tu.rank:
        raise SurgeryError(f"{where}: its input is declared with shape {in_shape} but carries units on axis {tu.axis} of "
                           f"rank {tu.rank}; the model's shapes contradict each other")
    if in_shape is None or out_shape is None:
        out_shape = _fallback_out_shape(p, node, tu, in_shape)
        if in_shape is None:
            in_shape = [None] * tu.rank
            in_shape[tu.axis] = len(tu.ids)
    if out_shape is None:
        why = f" ({p.shapes.error})" if p.shapes.error else ""   # the shape probe's failure, when it ran
        raise SurgeryError(f"{where}: cannot tell the shapes around this reshape of unit-carrying data{why}; run onnx shape "
                           "inference or give static shapes")
    in_shape = [d if isinstance(d, int) else None for d in in_shape]   # symbolic dims are unknown sizes
    out_shape = [d if isinstance(d, int) else None for d in out_shape]
    if node.op_type == "Reshape":
        target = p.gi.const(node.input[1])
        if target is not None:   # the constant target fills dims shape inference left symbolic
            target = [int(x) for x in np.asarray(target).ravel()]
            if len(target) == len(out_shape):
                out_shape = [t if t > 0 else (in_shape[i] if t == 0 and i < len(in_shape) else d)
                             for i, (t, d) in enumerate(zip(target, out_shape))]
    in_shape[tu.axis] = len(tu.ids)
    try:
        moved = reshape_units(tu, in_shape, out_shape)
    except SurgeryError as exc:
        raise SurgeryError(f"{where}: {exc}") from None
    if moved is None and static:   # the unit axis cut in two (heads): follow it on concrete shapes
        moved = _reshape_concrete(p, node, tu, where, required=False)
    if moved is None:
        if not out_shape or not isinstance(out_shape[-1], int):
            raise SurgeryError(f"{where}: reshape from {in_shape} to {list(out_shape)} mixes the unit axis (axis {tu.axis}) "
                               "with other axes in a way onnx-surgery cannot follow")
        # units that cannot be followed: ids of this model alone, so whatever reads them is initialised, not copied
        p.notes.append(f"{where}: reshape from {in_shape} to {list(out_shape)} mixes the unit axis with other axes; "
                       "the features after it have no partner and are initialised, not copied")
        return [TU(len(out_shape) - 1, p.new_ids(f"?{p.gi.where}:{node.name or k}", out_shape[-1]), len(out_shape))]
    return [moved]


def _reshape_concrete(p: Propagation, node, tu: TU, where: str, required: bool) -> TU | None:
    """The reshape followed on the shapes of two samples (see shapes.py); a unit axis cut in two
    (a projection split into heads) gives a grid whose cells are renamed by their place in it."""
    if required:
        a, b = need_shapes(p.shapes, node.input[0], where), need_shapes(p.shapes, node.output[0], where)
    else:
        a, b = p.shapes.get(node.input[0]), p.shapes.get(node.output[0])
        if a is None or b is None:
            return None
    results, plain = [], []
    for in_s, out_s in zip(a, b):
        if len(in_s) != tu.rank:
            raise SurgeryError(f"{where}: its input has shape {in_s} but carries units of rank {tu.rank}")
        if not tu.grid:
            if in_s[tu.axis] != len(tu.ids):
                raise SurgeryError(f"{where}: its input has {in_s[tu.axis]} positions on axis {tu.axis}, which carries "
                                   f"{len(tu.ids)} units")
            moved = reshape_units(tu, in_s, out_s)
            plain.append(None if moved is None else ("plain", moved.axis, tuple(moved.ids), moved.rank))
    if plain and None not in plain and plain[0] == plain[1]:
        results = plain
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
        raise SurgeryError(f"{where}: where its units go depends on the batch size ({list(a[0])} -> {list(b[0])}); "
                           "onnx-surgery cannot follow it")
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
    return heads.make_tu(grid, ids, len(b[0]))


def _fallback_out_shape(p: Propagation, node, tu: TU, in_shape):
    op = node.op_type
    if op == "Flatten" and in_shape is not None:
        a = attributes.axis(attr(node, "axis", 1), len(in_shape), f"{p.gi.where}: Flatten {node.name!r}", end=True)
        return [_prod(in_shape[:a]), _prod(in_shape[a:])]
    if op in ("Squeeze", "Unsqueeze"):
        axes = _int_list(p, node, 1, "axes")
        if axes is None:
            return None
        shape = list(in_shape) if in_shape is not None else [None] * tu.rank
        shape[tu.axis] = len(tu.ids)
        if op == "Squeeze":
            if not shape or any(not -len(shape) <= a < len(shape) for a in axes):
                raise SurgeryError(f"{p.gi.where}: Squeeze {node.name!r}: axes {axes} outside the rank {len(shape)} of its input")
            axes = {a % len(shape) for a in axes}
            return [d for i, d in enumerate(shape) if i not in axes]
        out_rank = len(shape) + len(axes)
        if any(not -out_rank <= a < out_rank for a in axes) or len({a % out_rank for a in axes}) != len(axes):
            raise SurgeryError(f"{p.gi.where}: Unsqueeze {node.name!r}: axes {axes} are repeated or outside the output rank {out_rank}")
        axes = sorted(a % out_rank for a in axes)
        it = iter(shape)
        return [1 if i in axes else next(it) for i in range(out_rank)]
    if op == "Reshape" and in_shape is not None:
        target = p.gi.const(node.input[1])
        if target is not None:
            target = [int(x) for x in np.asarray(target).ravel()]
            if any(d < -1 or (d == 0 and i >= len(in_shape)) for i, d in enumerate(target)):
                raise SurgeryError(f"{p.gi.where}: Reshape {node.name!r}: target shape {target} is not valid for an input "
                                   f"of rank {len(in_shape)}")
            out = [in_shape[i] if d == 0 else (None if d == -1 else d) for i, d in enumerate(target)]
            return out
        if len(in_shape) > 2 and all(isinstance(d, int) for d in in_shape[1:]):
            return [None, _prod(in_shape[1:])]  # tf2onnx's computed-shape flatten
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
    after = _prod(in_shape[a + 1:])
    before = _prod(in_shape[:a])
    # 1. the axis survives as one axis of the same size
    # (the leading batch axis never becomes the unit axis of a tensor whose units were elsewhere)
    candidates = [b for b in range(len(out_shape)) if out_shape[b] in (n, None) and after is not None
                  and _prod(out_shape[b + 1:]) == after and (b > 0 or a == 0)]
    exact = [b for b in candidates if out_shape[b] == n]
    for b in exact + candidates:
        if before is None or _prod(out_shape[:b]) in (None, before):
            return TU(b, tu.ids, len(out_shape))
    # 2. the axis merges with neighbours into one axis
    for b in range(len(out_shape)):
        tail = _prod(out_shape[b + 1:])
        if tail is None:
            continue
        for i1 in range(a + 1, len(in_shape) + 1):
            if _prod(in_shape[i1:]) != tail:
                continue
            for i0 in range(a, -1, -1):
                dims = in_shape[i0:i1]
                size = _prod(dims)
                if size is None:
                    break
                if out_shape[b] in (size, None) and (i0 > 0 or b == 0):
                    if out_shape[b] is None and i0 == a and i1 == a + 1:
                        continue
                    return TU(b, flat_ids(tu.ids, dims, a - i0), len(out_shape))
    return None


@rule("GlobalAveragePool", "GlobalMaxPool", "GlobalLpPool")
def _global_pool(p: Propagation, k, node, ins):
    """Pools over every axis after the channels: units on the channel axis pass; units on a pooled
    axis (tf2onnx's LayerNormalization mean over [batch, tokens, features]) are mixed away."""
    tu = ins[0]
    if tu.axis == 1:
        return [tu]
    p.mixers.append((f"{node.op_type} {p.gi.node_label(k)} over the unit axis", tu.ids))
    return [None]


# -- Hugging Face transformers as exported -----------------------------------------------------

_CONCAT = RULES["Concat"]


@rule("Concat", grid=True)
def _concat_or_rotate_half(p: Propagation, k, node, ins):
    """Rotary embeddings' rotate_half, `cat(-x[..., n/2:], x[..., :n/2])` over head_dim: the result
    keeps x's units position by position (head_dim is the same in both models; heads can still be
    added, removed or cloned whole). Any other Concat: the plain rule (no heads)."""
    source = _halves_of(p, node)
    if source is not None:
        return [p.units[source]]
    if any(t is not None and t.grid for t in ins):
        raise SurgeryError(f"{p.gi.where}: {p.gi.node_label(k)} (Concat) reads attention heads (units spread over several "
                           "axes) and onnx-surgery has no rule for this op on them")
    return _CONCAT(p, k, node, ins)


def _halves_of(p: Propagation, node) -> str | None:
    """The tensor whose Slices (each maybe negated) along the concat axis this Concat puts back
    together in another order, covering it whole; else None."""
    gi = p.gi
    src, pieces = None, []
    for name in node.input:
        t = name
        if t in gi.producer and gi.node(gi.producer[t]).op_type == "Neg":
            t = gi.node(gi.producer[t]).input[0]
        if t not in gi.producer or gi.node(gi.producer[t]).op_type != "Slice":
            return None
        sl = gi.node(gi.producer[t])
        starts, ends = _int_list(p, sl, 1, "starts"), _int_list(p, sl, 2, "ends")
        axes, steps = _int_list(p, sl, 3, "axes"), _int_list(p, sl, 4, "steps")
        if starts is None or ends is None or len(starts) != 1 or (steps and steps != [1]) or (src not in (None, sl.input[0])):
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


_RESHAPE = RULES["Reshape"]


@rule("Reshape", grid=True)
def _reshape_or_repeat_kv(p: Propagation, k, node, ins):
    """Grouped-query attention's repeat_kv, `reshape(expand(unsqueeze(kv, a)), heads axis a-1 times n_rep)`:
    each key/value head is repeated n_rep times to meet its group of query heads. The copies get ids
    of their own (`<id>~rep<r>`), so a query head pairs with its copy of the key head and the key
    projection's units stay one set. Any other Reshape: the general rule."""
    moved = _repeat_kv(p, node)
    return [moved] if moved is not None else _RESHAPE(p, k, node, ins)


def _repeat_kv(p: Propagation, node) -> TU | None:
    gi = p.gi
    ex = gi.node(gi.producer[node.input[0]]) if node.input[0] in gi.producer else None
    if ex is None or ex.op_type != "Expand" or ex.input[0] not in gi.producer:
        return None
    un = gi.node(gi.producer[ex.input[0]])
    if un.op_type != "Unsqueeze":
        return None
    src = un.input[0]
    tu = p.units.get(src)
    axes = _int_list(p, un, 1, "axes")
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
    cells = np.repeat(np.expand_dims(cells, g + 1), rep, axis=g + 1)   # head h, copy r -> head h*rep + r
    reps = np.broadcast_to(np.arange(rep).reshape([1] * (g + 1) + [rep] + [1] * (len(sizes) - g - 1)), cells.shape)
    ids = [p.table.add(f"{tu.ids[c]}~rep{r}") for c, r in zip(cells.ravel(), reps.ravel())]
    grid = list(tu.grid)
    grid[g] = (axis, n * rep, 1, True)
    return heads.make_tu(grid, ids, tu.rank)
