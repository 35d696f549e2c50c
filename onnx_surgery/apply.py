"""Applying a plan: numpy remaps with the index maps, fills and clone shares of its tensor plans,
and the init strategies of new layers. The plan is only read; what apply finds goes in Applied."""

from __future__ import annotations

import itertools
import math
import zlib
from dataclasses import dataclass, replace

import numpy as np
import onnx
from onnx import helper, numpy_helper

from .errors import SurgeryError
from .init import along, zeros_
from .io.lazy import iter_chunks
from .plan_value import LayerPlan, Plan, SlotPlan
from .remapped import RemappedTensor, slab_axis
from .tensorplan import Fill, TensorPlan, core_axes
from .unchanged import UnchangedTensor


class Applier:
    def __init__(self, plan: Plan, out_model: onnx.ModelProto, data: dict | None = None):
        self.plan = plan
        self.model = out_model
        # with `data`, results for the initializers go there (arrays, or RemappedTensor computed when written)
        # and out_model may hold only the tensors' headers
        self.data = data
        self.inits = {t.name: t for t in out_model.graph.initializer}
        self.initializers = set(self.inits)
        self.counted: dict[str, np.ndarray] = {}  # old rows whose NaN/Inf a slab has counted
        self.notes_out: list[str] | None = None
        for node in out_model.graph.node:  # weights held by Constant nodes are written in place
            if node.op_type == "Constant" and node.output and node.output[0] in plan.new.gi.weights:
                for at in node.attribute:
                    if at.name == "value":
                        self.inits.setdefault(node.output[0], at.t)
        self.old_gi = plan.old.gi
        self.written: dict[str, tuple] = {}  # new tensor -> (old tensor, maps) of its first use
        self.refused: set[str] = set()
        self.notes: list[str] = []
        self.nan_counts: dict[str, int] = {}
        self.inserts: dict[int, list] = {}  # node index -> nodes to add right after it
        self.drop_nodes: set[str] = set()  # outputs of Identity nodes replaced by initializers
        self.disagree: list[str] = []  # tied tensors whose remaps disagree (the plan did not know)
        self.created: dict[tuple[str, str], str] = {}  # (layer id, slot) -> name of a tensor added

    def run(self) -> None:
        # a tensor used by several slots: tied weights (one remap for all) or copies an exporter merged
        alias = self.plan.new.gi.weight_alias
        uses: dict[str, list] = {}
        for lp in self.plan.layers:
            if lp.status == "removed":
                continue
            for slot in lp.slots:
                if slot.new_tensor:
                    uses.setdefault(alias.get(slot.new_tensor, slot.new_tensor), []).append((lp, slot))
        for tensor, items in uses.items():
            results = [self._compute(lp, slot) for lp, slot in items]
            first = results[0]
            if all(_same(first, r) for r in results[1:]):
                if first is not None:
                    self._store(tensor, first)
                continue
            sources = {r[2] for r in results if r is not None}
            if len(sources) > 1 and sum(slot.new_tensor == tensor for lp, slot in items) <= 1:
                # separate tensors in the old model that the exporter merged in the new one: untie them
                for (_, slot), r in zip(items, results):
                    if r is None:
                        continue
                    if slot.new_tensor == tensor:
                        self._store(tensor, r)
                    else:
                        self._untie(slot.new_tensor, r[0])
                self.notes.append(f"tensor {tensor!r} was shared by the exporter; its uses get their own copies")
                continue
            layers = ", ".join(repr(lp.id) for lp, _ in items)
            self.disagree.append(
                f"tensor {tensor!r} is shared by layers {layers} whose remaps disagree; it keeps the new model's values"
            )
        for lp in self.plan.layers:
            for slot in lp.slots:
                if slot.create:
                    self._create(lp, slot)
        if self.inserts or self.drop_nodes:
            _rewrite_nodes(self.model.graph, self.inserts, self.drop_nodes)

    def _untie(self, name: str, arr: np.ndarray) -> None:
        """Replace `name = Identity(shared)` by an initializer of its own."""
        self.model.graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(arr), name))
        self.drop_nodes.add(name)

    # -- one slot ----------------------------------------------------------------
    def _compute(self, lp: LayerPlan, slot: SlotPlan):
        new = self.plan.new.gi.array(slot.new_tensor)
        if lp.status == "new":
            return self._init_new(lp, slot, new)
        if not lp.copy:
            return None
        if self.data is not None:
            same = self._unchanged(lp, slot, new)
            if same is not None:
                return same
        big = new.nbytes > SLAB_BYTES
        # a tensor is computed when it is written, slab by slab in a buffer the allocator reuses: a large one
        # must be (memory), a smaller one gains too (each new page of a whole tensor costs a page fault), unless
        # its slabs would not add up to the whole (clone noise is drawn per slab)
        lazy = self.data is not None and (
            big or (new.nbytes >= LAZY_BYTES and not (self.plan.noise and lp.cloned is not None))
        )
        slabs = lazy and RemappedTensor.possible(self, lp, slot, new)
        # a large tensor counts its NaN/Inf as the slabs read the old values (one pass, not two); a smaller one
        # now, so that its note is there before it is written, keeping its pages mapped for the slabs
        old = self._old_array(lp, slot, new.dtype, count=not (slabs and big), release=not slabs)
        if slabs:
            return RemappedTensor.make(self, lp, slot, new, old, counted=not big)
        return self.remap(lp, slot, new, old)

    def _unchanged(self, lp: LayerPlan, slot: SlotPlan, new: np.ndarray):
        """The old tensor itself, as a source of bytes, when the remap maps every position to the same
        position of an old tensor of the same shape, axes and type (a layer the change did not touch):
        neither verification nor writing copies it in user space."""
        if not slot.old_tensor or lp.new_outputs or slot.old_tensor not in (self.old_gi.data or ()):
            return None
        if lp.share or (lp.cloned is not None and len(lp.cloned)):  # --init clone rescales or perturbs it
            return None
        old = self.old_gi.array(slot.old_tensor)
        old_roles = slot.old_roles or slot.roles
        if old.shape != new.shape or old.dtype != new.dtype or tuple(old_roles) != tuple(slot.roles):
            return None
        tp = self.tensor(lp, slot)
        shape = core_axes(slot.roles, new.shape)[1]
        maps = list(tp.maps) if tp.maps is not None else [None] * len(shape)
        if any(m is None or len(m) != n or not np.array_equal(m, np.arange(n)) for m, n in zip(maps, shape)):
            return None
        if np.issubdtype(old.dtype, np.floating):
            self._old_array(lp, slot, new.dtype)  # counts its NaN/Inf
        return UnchangedTensor(self.old_gi, self.old_gi.inits[slot.old_tensor]), _maps_key(maps, tp), slot.old_tensor

    def count_rows(self, name: str, old: np.ndarray, ax: int, m: np.ndarray) -> None:
        """NaN/Inf in the old rows (along `ax`) a slab copies, each old row counted once."""
        seen = self.counted.setdefault(name, np.zeros(old.shape[ax], dtype=bool))
        rows = np.unique(m[m >= 0])
        rows = rows[~seen[rows]]
        if not len(rows):
            return
        seen[rows] = True
        r = _run(rows)
        block = old[along(ax, r)] if r is not None else np.take(old, rows, axis=ax)
        bad = _nonfinite(block)
        if bad:
            self.nan_counts[name] = self.nan_counts.get(name, 0) + bad
            if self.notes_out is not None:  # found after apply_plan returned: while the output is written
                note = _nan_note(name, self.nan_counts[name])
                prefix = f"old tensor {name!r} holds "
                self.notes_out[:] = [n for n in self.notes_out if not n.startswith(prefix)]
                self.notes_out.append(note)

    def _old_array(self, lp: LayerPlan, slot: SlotPlan, dtype, count: bool = True, release: bool = True) -> np.ndarray:
        if slot.old_tensor:
            old = self.old_gi.array(slot.old_tensor)
            if count and np.issubdtype(old.dtype, np.floating):
                bad = _nonfinite(old, (lambda: self.old_gi.release(slot.old_tensor)) if release else None)
                if bad:
                    self.nan_counts[slot.old_tensor] = bad
        else:  # the old model has no such tensor (a zero bias an exporter dropped): it is zero, shaped as planned
            shape = self.tensor(lp, slot).old_shape
            assert shape is not None  # planned for every copied slot (tensorplan.plan_tensor)
            return np.zeros(shape, dtype=dtype)
        if old.dtype != dtype:
            self.notes.append(f"{slot.old_tensor}: {old.dtype} in the old model, cast to {dtype}")
            old = old.astype(dtype)
        return old

    def remap(self, lp: LayerPlan, slot: SlotPlan, new: np.ndarray, old: np.ndarray, rows=None, count=True, cols=None):
        """The new tensor with the old values moved in; with rows=(lo, hi), only those rows of its
        first axis longer than 1 (remapped.slab_axis), as (rows, maps key, old tensor), counting the NaN/Inf
        of the old rows they copy unless count is False (counted before); with cols=k too, only their
        columns from k on, which copy nothing old (remapped.RemappedTensor.pieces copies the rest)."""
        roles, new_shape = core_axes(slot.roles, new.shape)
        old_roles_full = slot.old_roles if slot.old_tensor else slot.roles
        old_roles, old_shape = core_axes(old_roles_full, old.shape)
        if sorted(roles) != sorted(old_roles):
            raise SurgeryError(
                f"layer {lp.id!r}: tensor {slot.new_tensor!r} has axes {roles} but the old {slot.old_tensor!r} has {old_roles}"
            )
        old = old.reshape(old_shape).transpose([old_roles.index(r) for r in roles])
        out = new.reshape(new_shape)  # a view; copied below, only where the new values are kept
        tp = self.tensor(lp, slot)
        maps = []
        for axis, role in enumerate(roles):
            m = tp.maps[axis] if tp.maps is not None else None
            if m is None or len(m) != out.shape[axis]:
                if m is None:
                    return None
                raise SurgeryError(
                    f"layer {lp.id!r}: tensor {slot.new_tensor!r} axis {axis} ({role}) has {out.shape[axis]} "
                    f"positions but the layer has {len(m)} units there"
                )
            maps.append(m)
        key = None
        lo = 0
        if rows is not None:
            key = _maps_key(maps, tp)
            ax = slab_axis(out.shape)
            lo = rows[0]
            maps[ax] = maps[ax][rows[0] : rows[1]]
            out = out[along(ax, slice(rows[0], rows[1]))]
        if cols is not None:
            maps[1], out = maps[1][cols:], out[:, cols:]
            tp = replace(tp, fills=tuple(_from_column(f, cols) for f in tp.fills))
        out, old = _move_values(out, old, maps, tp)
        if tp.share or tp.noisy is not None:
            _share_and_perturb(out, roles, tp, self.plan.noise, None if rows is None else (ax, lo))
        if rows is not None:
            if count and slot.old_tensor and np.issubdtype(old.dtype, np.floating):
                self.count_rows(slot.old_tensor, old, ax, maps[ax])
            return out, key, slot.old_tensor
        return out.reshape(new.shape), _maps_key(maps, tp), slot.old_tensor  # a mean fill's maps included

    def tensor(self, lp: LayerPlan, slot: SlotPlan) -> TensorPlan:
        return self.plan.tensor(lp.id, slot.name)

    def _init_new(self, lp: LayerPlan, slot: SlotPlan, new: np.ndarray):
        layer = lp.new
        assert layer is not None  # only layers of the new model are initialised
        out = np.array(new, copy=True)
        if lp.zero:  # the last projection of a new residual block: it adds nothing
            out[...] = 0
            return out, ("zero",), ""
        if not layer.identity:
            return None
        layer.kind_spec.identity_init(layer, slot.name, slot.roles, out)
        return out, ("identity",), ""

    # -- writing -------------------------------------------------------------------
    def _store(self, tensor: str, result) -> None:
        arr = result[0]
        if self.data is not None and tensor in self.initializers:
            self.data[tensor] = arr
            return
        _write_values(self.inits[tensor], tensor, arr.array() if isinstance(arr, RemappedTensor) else arr)

    def _create(self, lp: LayerPlan, slot: SlotPlan) -> None:
        """Add a tensor the new model lacks (a bias tf2onnx dropped because it was zero)."""
        layer = lp.new
        assert layer is not None and layer.out_ids is not None  # a created slot belongs to a paired layer
        old = self.old_gi.array(slot.old_tensor)
        old = old.reshape(core_axes(slot.old_roles, old.shape)[1])
        maps = self.tensor(lp, slot).maps  # the out units' map, when the old tensor has that axis
        m = maps[0] if maps else None
        n_new = len(layer.out_ids) * slot.gates
        dtype = np.dtype(helper.tensor_dtype_to_np_dtype(self.inits[layer.slots["weight"].tensor].data_type))
        values = np.zeros(n_new, dtype=dtype)
        if m is not None:
            sel = np.flatnonzero(m >= 0)
            values[sel] = old.reshape(-1)[m[sel]]
        name = _unique_name(self.inits, f"{layer.id}.{slot.name}")
        graph = self.model.graph
        node = graph.node[layer.node]
        values = layer.kind_spec.created_values(layer, values)
        graph.initializer.append(numpy_helper.from_array(values, name))
        self.inits[name] = graph.initializer[-1]
        add = _wire_input(graph, node, layer.kind_spec.slot_input(layer, slot.name), name, self.inits, layer.id)
        if add is not None:
            self.inserts.setdefault(layer.node, []).append(add)
        self.created[(lp.id, slot.name)] = name


def _write_values(t: onnx.TensorProto, name: str, arr: np.ndarray) -> None:
    """Put `arr` into the tensor proto of `name` (an initializer, or a Constant node's value) as raw bytes."""
    for typed in ("float_data", "double_data", "int32_data", "int64_data"):
        t.ClearField(typed)
    if t.data_type == onnx.TensorProto.BFLOAT16:
        t.CopyFrom(numpy_helper.from_array(arr, name) if arr.dtype != np.uint16 else t)
    t.raw_data = np.ascontiguousarray(arr).tobytes()


def _rewrite_nodes(graph: onnx.GraphProto, inserts: dict[int, list], drop: set[str]) -> None:
    """Add the nodes apply inserts (after the node of their index) and drop the Identity nodes whose
    outputs became initializers, keeping the graph's order."""
    nodes = []
    for k, node in enumerate(graph.node):
        if node.output and node.output[0] in drop and node.op_type == "Identity":
            continue
        nodes.append(node)
        nodes.extend(inserts.get(k, []))
    copies = [onnx.NodeProto.FromString(n.SerializeToString()) for n in nodes]  # before the originals go
    del graph.node[:]
    graph.node.extend(copies)


def _move_values(
    src: np.ndarray, old: np.ndarray, maps: list[np.ndarray], tp: TensorPlan
) -> tuple[np.ndarray, np.ndarray]:
    """A new array: the old values where every axis maps a position, the fills of the tensor plan,
    and the new values (`src`) elsewhere. `maps` is updated for a mean fill, which also appends its
    virtual old unit to the old array returned."""
    # the new values are read only where they are kept: positions that some axis does not map
    # (every other position is overwritten from the old tensor below)
    out = np.empty(src.shape, src.dtype)
    for a, m in enumerate(maps):
        miss = np.flatnonzero(m < 0)
        if len(miss):
            r = _run(miss)
            idx = along(a, r if r is not None else miss)
            out[idx] = src[idx]
    for fill in tp.fills:
        if fill.value == "zero":  # the rest of the uncovered positions keep the new model's values
            zeros_(out, fill.axis, np.flatnonzero(maps[fill.axis] < 0) if fill.positions is None else fill.positions)
        elif fill.value == "mean":  # a virtual old unit at the end, the mean of those the axis copies
            axis = fill.axis
            used = np.unique(maps[axis][maps[axis] >= 0])
            old = np.concatenate([old, np.take(old, used, axis=axis).mean(axis=axis, keepdims=True)], axis=axis)
            maps[axis] = maps[axis].copy()
            maps[axis][fill.positions] = old.shape[axis] - 1
    sel_new = [np.flatnonzero(m >= 0) for m in maps]
    sel_old = [m[s] for m, s in zip(maps, sel_new)]
    if all(len(s) for s in sel_new):
        _block_copy(out, old, sel_new, sel_old)
    return out, old


def _from_column(fill: Fill, k: int) -> Fill:
    """The fill of a tensor's columns from k on, as a fill of that slice."""
    if fill.axis != 1 or fill.positions is None:
        return fill
    return replace(fill, positions=fill.positions[fill.positions >= k] - k)


def _wire_input(
    graph: onnx.GraphProto, node: onnx.NodeProto, pos: int | None, name: str, inits: dict, layer_id: str
) -> onnx.NodeProto | None:
    """Make the created tensor `name` the node's input `pos`; for a MatMul's bias (pos None), the
    Add to insert after the node, which then writes an intermediate output."""
    if pos is None:
        out = node.output[0]
        mid = _unique_name(inits, out + "_nobias")
        node.output[0] = mid
        node_name = _unique_name({n.name for n in graph.node}, f"{node.name or layer_id}_bias")
        return helper.make_node("Add", [mid, name], [out], name=node_name)
    while len(node.input) <= pos:
        node.input.append("")
    node.input[pos] = name
    return None


def _maps_key(maps: list, tp: TensorPlan) -> tuple:
    """What a remap does, as bytes: two uses of a tied tensor agree when their keys are equal."""
    return tuple(m.tobytes() for m in maps) + tuple(s.divisors.tobytes() for s in tp.share)


def _share_and_perturb(out: np.ndarray, roles: tuple[str, ...], tp: TensorPlan, noise: float, rows) -> None:
    """--init clone: divide the weights that read cloned units by their number of copies, and with
    `noise` add noise of that relative size to the copies' own weights. rows=(axis, first row) when
    `out` holds only some rows along that axis (a slab)."""
    for s in tp.share:
        axis, d = s.axis, s.divisors
        if not s.divide:
            continue
        if rows is not None and rows[0] == axis:
            d = d[rows[1] : rows[1] + out.shape[axis]]
        shape = [1] * out.ndim
        shape[axis] = len(d)
        out /= d.reshape(shape).astype(out.dtype)
    if tp.noisy is None:
        return
    axis = roles.index("out")
    pos = tp.noisy
    lo = 0
    if rows is not None and rows[0] == axis:
        lo = rows[1]
        pos = pos[(pos >= lo) & (pos < lo + out.shape[axis])] - lo
    if not len(pos):
        return
    block = np.take(out, pos, axis=axis)
    rng = np.random.default_rng([zlib.crc32(tp.name.encode()), lo])
    scale = float(block.std()) or 1.0
    out[along(axis, pos)] = block + (noise * scale * rng.standard_normal(block.shape)).astype(out.dtype)


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is b
    return a[1] == b[1] and a[2] == b[2]


def _unique_name(existing, base: str) -> str:
    name, n = base, 1
    while name in existing:
        n += 1
        name = f"{base}_{n}"
    return name


@dataclass(frozen=True)
class Applied:
    """What apply found, beside the weights it wrote: its notes (a list that tensors computed later,
    slab by slab, still add their NaN notes to) and the plan amended with what it learnt (tied
    tensors whose remaps disagree, names of the tensors it created). The plan it read is unchanged."""

    notes: list[str]
    plan: Plan


def apply_plan(plan: Plan, out_model: onnx.ModelProto, data: dict | None = None) -> Applied:
    """Write the plan's remaps into `out_model` (a model the caller owns: the new model's copy).

    With `data` (a dict), the new values of initializers go there instead, by name: arrays, or for
    large tensors RemappedTensor that compute them slab by slab when written (io.save(..., data=data))."""
    applier = Applier(plan, out_model, data)
    applier.run()
    notes = applier.notes + [_nan_note(name, n) for name, n in applier.nan_counts.items()]
    applier.notes_out = notes  # tensors computed later (slabs) add their NaN notes here
    found = tuple(applier.disagree)
    amended = plan.amended(reasons=found, notes=found, created=applier.created) if found or applier.created else plan
    return Applied(notes, amended)


def _nan_note(name: str, n: int) -> str:
    return f"old tensor {name!r} holds {n} NaN or Inf value(s), copied as they are"


SLAB_BYTES = 1 << 26  # with a data dict, remapped tensors above this are computed slab by slab when written
LAZY_BYTES = 1 << 20  # and those above this too, when their slabs add up to the whole (see Applier._compute)


def _nonfinite(a: np.ndarray, release=None) -> int:
    """NaN and Inf values in `a`, counted slab by slab (a sum first: no temporary of a's size);
    `release()` after each slab lets memory-mapped pages go."""
    bad = 0
    for s in iter_chunks(a, SLAB_BYTES):
        # NaN and Inf propagate into a sum (one pass; an overflow only leads to the exact count below)
        if not (np.isfinite(s.sum()) if s.itemsize >= 4 else np.isfinite(s.min()) and np.isfinite(s.max())):
            bad += int(s.size - np.count_nonzero(np.isfinite(s)))
        if release is not None:
            release()
    return bad


def _run(sel: np.ndarray):
    """A slice for an ascending run of consecutive positions, else None."""
    if len(sel) and int(sel[-1]) - int(sel[0]) + 1 == len(sel) and (len(sel) < 2 or bool((np.diff(sel) == 1).all())):
        return slice(int(sel[0]), int(sel[-1]) + 1)
    return None


def _block_copy(out: np.ndarray, old: np.ndarray, sel_new: list, sel_old: list) -> None:
    """out[np.ix_(*sel_new)] = old[np.ix_(*sel_old)], as strided copies of blocks: an axis whose
    positions are a few runs on both sides (units added at the end, or a width cloned n times:
    [0..k, 0..k]) is cut into those runs, so that only an axis of scattered positions is gathered."""
    pieces = [_runs(sn, so) for sn, so in zip(sel_new, sel_old)]
    while math.prod(len(p) for p in pieces if p is not None) > MAX_BLOCKS:  # the most cut axis is gathered
        pieces[max((a for a, p in enumerate(pieces) if p is not None), key=lambda a: len(pieces[a]))] = None
    fancy = [a for a, p in enumerate(pieces) if p is None]
    for a in fancy:
        pieces[a] = [(sel_new[a], sel_old[a])]
    if len(fancy) > 1:  # scattered on several axes: an outer product of index arrays (np.ix_)
        for k, a in enumerate(fancy):
            shape = [1] * len(fancy)
            shape[k] = -1
            pieces[a] = [(sel_new[a].reshape(shape), sel_old[a].reshape(shape))]
    # the same index structure on both sides: broadcast axes of several index arrays move alike
    for combo in itertools.product(*pieces):
        out[tuple(c[0] for c in combo)] = old[tuple(c[1] for c in combo)]


MAX_RUNS = 16  # an axis cut into more runs than this is gathered whole instead
MAX_BLOCKS = 64  # and at most this many blocks per copy


def _runs(sn: np.ndarray, so: np.ndarray):
    """The (new slice, old slice) pairs of the maximal runs where both step by one; None when there
    are more than MAX_RUNS of them."""
    if not len(sn):
        return None
    breaks = np.flatnonzero((np.diff(sn) != 1) | (np.diff(so) != 1)) + 1
    if len(breaks) >= MAX_RUNS:
        return None
    bounds = [0, *breaks.tolist(), len(sn)]
    return [
        (slice(int(sn[lo]), int(sn[lo]) + hi - lo), slice(int(so[lo]), int(so[lo]) + hi - lo))
        for lo, hi in zip(bounds[:-1], bounds[1:])
    ]
