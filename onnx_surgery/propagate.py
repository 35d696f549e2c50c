"""The propagation: one walk over the graph, in topological order, that runs each node's op rule
(`onnx_surgery.rules`) or its layer. Its main mode follows unit ids from the graph inputs to the
outputs (`Propagation`); its axis mode follows the axes of one graph input, to tell which of
them the first layer reading it takes as units (`input_axis`).

A rule gets the node and the units of its inputs (a TU or None for each) and returns the units of
its outputs. An op that is not in the registry is an error when one of its inputs carries units,
and ignored otherwise (shape arithmetic)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, overload

from .errors import SurgeryError
from .graph import GraphIndex
from .ids import check_count
from .kinds import Layer
from .rules import AXIS_RULES, RULES, no_rule, props, same_axes
from .shapes import RuntimeShapes
from .units import TU, UnitTable


def walk(gi: GraphIndex, values: dict[str, Any], step: Callable[[int, Any, list], list]) -> None:
    """The one walk over the graph: each node in topological order gets the values of its inputs
    (None where there is none) and `step` gives those of its outputs, stored under their names."""
    for k in gi.order:
        node = gi.node(k)
        ins = [values.get(i) if i else None for i in node.input]
        for name, value in zip(node.output, step(k, node, ins)):
            if name:
                values[name] = value


# -- unit mode ---------------------------------------------------------------------------------


class Propagation:
    def __init__(self, gi: GraphIndex, layers: list[Layer], inputs: dict[str, TU | None], table: UnitTable):
        self.gi = gi
        self.table = table
        self.units: dict[str, TU | None] = dict(inputs)
        self.layer_of: dict[int, Layer] = {k: layer for layer in layers for k in layer.nodes}
        self.mixers: list[tuple[str, list[str]]] = []  # (where, ids) of ops that mix all units of an axis
        self.notes: list[str] = []
        self.head_dims: dict[str, int] = {}  # layer whose units an attention contracts -> head_dim
        self.unbound: list[Layer] = []  # layers found by shape whose units were not where they expected
        self.shapes = RuntimeShapes(gi)

    def rename(self, names: dict[str, str] | None) -> None:
        """Give units the names of their place in a head split (both models name them alike)."""
        for old, new in (names or {}).items():
            self.table.rename(old, new)

    @overload
    def rank(self, name: str, fallback: int) -> int: ...
    @overload
    def rank(self, name: str, fallback: None = None) -> int | None: ...

    def rank(self, name: str, fallback: int | None = None) -> int | None:
        s = self.gi.shape(name)
        return len(s) if s is not None else fallback

    def new_ids(self, prefix: str, n: int) -> list[str]:
        check_count(n, self.gi.where)
        return [self.table.add(f"{prefix}:{k}") for k in range(n)]

    def run(self) -> None:
        walk(self.gi, self.units, self.step)

    def step(self, k: int, node, ins: list) -> list:
        """The units of one node's outputs: its layer's, or its op rule's."""
        layer = self.layer_of.get(k)
        if layer is not None and k == layer.node and not layer.kind_spec.bind(layer, self.units.get(layer.data_input)):
            self.unbound.append(layer)
            layer = None
        if layer is not None:
            outs = self._layer(k, node, layer, ins)
        elif not any(ins):
            outs = [None] * len(node.output)
        else:
            fn = RULES.get(node.op_type)
            if fn is None or node.domain not in ("", "ai.onnx"):
                raise no_rule(self, k, node, ins)
            if not props(node.op_type).grid and any(t is not None and t.grid for t in ins):
                raise SurgeryError(
                    f"{self.gi.where}: {self.gi.node_label(k)} ({node.op_type}) reads attention heads (units spread "
                    "over several axes) and onnx-surgery has no rule for this op on them"
                )
            outs = fn(self, k, node, ins)
        for name, tu in zip(node.output, outs):
            if name and tu is not None and isinstance(tu.rank, int) and not 0 <= tu.axis < tu.rank:
                raise SurgeryError(
                    f"{self.gi.where}: {self.gi.node_label(k)}: output {name!r} is declared with rank "
                    f"{tu.rank} but carries units on axis {tu.axis}; the model's shapes contradict each other"
                )
        return outs

    # -- layers ----------------------------------------------------------------
    def _layer(self, k, node, layer: Layer, ins) -> list:
        where = f"{self.gi.where}: layer {layer.id!r} ({self.gi.node_label(k)})"
        if k != layer.node:  # the bias Add of a MatMul: units pass (a table's Slice: none yet)
            data = next((t for t in ins if t), None)
            return [data] + [None] * (len(node.output) - 1)
        if layer.kind_spec.reads_indices:
            layer.in_ids = None
        else:
            tu = self.units.get(layer.data_input)
            rank = self.rank(layer.data_input, tu.rank if tu else None)
            axis = layer.in_axis
            if axis is not None and axis < 0 and rank:
                axis += rank
                layer.in_axis = axis
            if tu is None:
                layer.in_ids = self.new_ids(f"{layer.key}.in", layer.in_size)
            else:
                if axis is None:  # only a kind that reads indices has no input axis, and it took the branch above
                    raise SurgeryError(
                        f"{where} reads its input units on axis None, but they are on axis {tu.axis} "
                        "of its input; state the axis with onnx_surgery.axis.<input>"
                    )
                if tu.grid and axis != 0 and all(g[0] == 0 for g in tu.grid):
                    # units a reshape folded into the samples and never took out again (channels into the
                    # batch axis): they cannot be followed, so what reads them is initialised, not copied
                    self.notes.append(
                        f"{where}: its input mixes the unit axis with the batch axis (a reshape folded "
                        "the units into the samples); its inputs have no partner and are initialised, "
                        "not copied"
                    )
                    fresh = self.new_ids(f"?{self.gi.where}:{layer.key}.in", layer.in_size)
                    tu = TU(axis, fresh, self.rank(layer.data_input, tu.rank))
                if tu.grid:
                    raise SurgeryError(
                        f"{where} reads units spread over several axes (attention heads not merged back)"
                    )
                if tu.axis != axis:
                    raise SurgeryError(
                        f"{where} reads its input units on axis {axis}, but they are on axis {tu.axis} "
                        "of its input; state the axis with onnx_surgery.axis.<input>"
                    )
                if len(tu.ids) != layer.attrs.in_size:
                    raise SurgeryError(
                        f"{where} has {layer.attrs.in_size} inputs but its input carries {len(tu.ids)} unit ids"
                    )
                layer.in_ids = tu.ids
        if layer.tied or layer.identity:
            if layer.in_ids is None:
                raise SurgeryError(f"{where}: its output units are its input units, but it reads indices, not units")
            out = list(layer.in_ids)
            if layer.out_size is not None and len(out) != layer.out_size:
                raise SurgeryError(f"{where}: {layer.out_size} parameters per unit but {len(out)} input units")
        elif layer.out_units_override is not None:
            if len(layer.out_units_override) != layer.out_size:
                raise SurgeryError(
                    f"{where}: out_units lists {len(layer.out_units_override)} ids for {layer.out_size} units"
                )
            out = [self.table.add(f"{layer.key}:{u}") for u in layer.out_units_override]
        else:
            out = self.new_ids(layer.key, layer.out_size)
        layer.out_ids = out
        if layer.kind_spec.mixer:
            self.mixers.append((f"{layer.kind_spec.mixer} of layer {layer.id!r}", out))
        by_name = dict(layer.out_tensors)
        if layer.kind_spec.units_before_bias(layer) and layer.in_axis is not None:
            # MatMul then Add: the MatMul's output carries the units too (a MatMul always has an input axis)
            by_name[node.output[0]] = self.rank(node.output[0], layer.in_axis + 1) - 1
        return [TU(by_name[n], out, self.rank(n, by_name[n] + 1)) if n in by_name else None for n in node.output]


# -- axis mode ---------------------------------------------------------------------------------


class AxisMap(NamedTuple):
    """How a tensor's axes are a graph input's: `axes[i]` is the input's axis that axis i holds (None
    for one it does not), and `path` the consumer positions that lead there from the input, so that
    (len(path), path) orders tensors breadth first, nearest the input first."""

    axes: list
    path: tuple


def input_axes(gi: GraphIndex, name: str, rank: int) -> dict[str, AxisMap | None]:
    """The walk in axis mode: each tensor that keeps the axes of graph input `name` (of rank `rank`)
    through the ops' axis rules (Transposes, position-by-position ops, size-1 reshapes, scaling by
    a constant), with its map."""
    values: dict[str, AxisMap | None] = {name: AxisMap(list(range(rank)), ())}

    def step(k: int, node: Any, ins: list) -> list:
        outs: list[AxisMap | None] = [None] * len(node.output)
        maps = [m.axes if m is not None else None for m in ins]
        fn = AXIS_RULES.get(node.op_type) or (same_axes if props(node.op_type).passes_axis else None)
        if fn is None or not node.output or all(m is None for m in maps):
            return outs
        followed = fn(gi, k, node, maps)
        if followed is not None:
            i, axes = followed
            outs[0] = AxisMap(axes, ins[i].path + (gi.consumers[node.input[i]].index(k),))
        return outs

    walk(gi, values, step)
    return values


def input_axis(gi: GraphIndex, layers: list[Layer], name: str, rank: int) -> int | None:
    """The axis of a graph input that its first layer reads as units, followed through Transposes
    and elementwise ops (tf2onnx's NHWC-to-NCHW Transpose in front of a Conv): the layer nearest the
    input (breadth first) whose input axis is one of the input's decides; an embedding reads none."""
    by_input: dict[str, list[Layer]] = {}
    for layer in layers:
        by_input.setdefault(layer.data_input, []).append(layer)
    maps = {t: m for t, m in input_axes(gi, name, rank).items() if m is not None}
    for tensor in sorted(maps, key=lambda t: (len(maps[t].path), maps[t].path)):
        mapping = maps[tensor].axes
        for layer in by_input.get(tensor, []):
            if layer.kind_spec.reads_indices:
                return None
            axis = layer.in_axis
            if axis is not None and axis < 0:
                axis += len(mapping)
            if axis is not None and 0 <= axis < len(mapping) and mapping[axis] is not None:
                return mapping[axis]
    return rank - 1 if rank else None
