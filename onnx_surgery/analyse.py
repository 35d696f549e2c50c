"""One model as the tool sees it: layers, graph inputs and outputs with their unit ids,
and the ids propagated through the whole graph."""

from __future__ import annotations

from dataclasses import dataclass, field

import onnx

from . import contract
from . import ids as idmod
from .errors import SurgeryError
from .graph import GraphIndex
from .kinds import Layer
from .layers import find_layers
from .propagate import Propagation, input_axis
from .rules import ops_with
from .units import TU, UnitTable

INDEX_TYPES = {onnx.TensorProto.INT64, onnx.TensorProto.INT32}


@dataclass
class Port:
    """A graph input or output: its name, the name it pairs with, its unit axis and declared unit ids."""

    name: str
    canonical: str
    axis: int | None
    units: list[str] | None  # declared or positional, not namespaced
    rank: int | None
    shape: list | None
    elem_type: int

    def uid(self, unit: str) -> str:
        return f"{self.canonical}/{unit}"


@dataclass
class ModelView:
    model: onnx.ModelProto
    gi: GraphIndex
    layers: list[Layer]
    inputs: dict[str, Port]
    outputs: dict[str, Port]
    table: UnitTable
    prop: Propagation
    where: str
    layer_by_id: dict[str, Layer] = field(default_factory=dict)
    pairing: object = None  # pairing.Pairing of the new model's layers with the old model's


def analyse(
    model: onnx.ModelProto,
    where: str,
    *,
    rename: dict[str, str] | None = None,
    new_layers_of: set[str] | None = None,
    data=None,
    pair=None,
) -> ModelView:
    """Read one model. For the new model, `rename` maps its port names to the old model's and
    `new_layers_of` is the old model's layer ids (layers missing there may become identities).
    `data`: the memory-mapped values of the model's large tensors (io.MappedData), if it was loaded so.
    `pair(gi, layers)`: pairs the new model's layers with the old model's (a pairing.Pairing); it replaces
    `new_layers_of`, and each layer's hidden units are named after its partner."""
    gi = GraphIndex(model, where, data)
    layers = find_layers(gi)
    meta = idmod.props(model)
    rename = rename or {}
    table = UnitTable()

    inputs: dict[str, Port] = {}
    seeds: dict[str, TU | None] = {}
    for vi in model.graph.input:
        if vi.name not in gi.inits:
            inputs[vi.name], seeds[vi.name] = _input_port(gi, layers, vi, meta, rename.get(vi.name, vi.name), table)

    pairing = pair(gi, layers) if pair is not None else None
    _mark_identities(gi, layers, pairing, new_layers_of)

    prop = Propagation(gi, layers, seeds, table)
    prop.run()
    if prop.unbound:  # found by shape, but the units were elsewhere: no layer (kinds/free.py)
        unbound = {id(layer) for layer in prop.unbound}
        layers = [layer for layer in layers if id(layer) not in unbound]
        for layer in prop.unbound:
            if pairing is not None:
                pairing.pairs.pop(layer.id, None)
    outputs = {
        vi.name: _output_port(gi, vi, prop, meta, rename.get(vi.name, vi.name), table) for vi in model.graph.output
    }

    for layer in layers:
        layer.in_ids = table.resolve(layer.in_ids) if layer.in_ids is not None else None
        layer.out_ids = table.resolve(layer.out_ids) if layer.out_ids is not None else None
    by_id = {layer.id: layer for layer in layers}
    return ModelView(model, gi, layers, inputs, outputs, table, prop, where, by_id, pairing)


def _input_port(
    gi: GraphIndex, layers: list[Layer], vi: onnx.ValueInfoProto, meta: dict[str, str], canonical: str, table: UnitTable
) -> tuple[Port, TU | None]:
    """A graph input, its unit axis (declared, else inferred from what reads it) and the unit ids it
    seeds propagation with (None: no unit axis)."""
    where = gi.where
    shape = gi.shape(vi.name)
    rank = len(shape) if shape is not None else None
    axis = idmod.declared_axis(meta, vi.name, where)
    if axis is None and rank is not None and rank >= 2 and vi.type.tensor_type.elem_type not in INDEX_TYPES:
        # (a rank-0 or rank-1 input, like RecurrentPPO's episode_start, is one value per sample: no units;
        # integer inputs are indices, like a language model's token ids [batch, seq])
        axis = input_axis(gi, layers, vi.name, rank)
    elif axis is not None and rank is not None:
        if not -rank <= axis < rank:
            raise SurgeryError(
                f"{where}: {contract.axis_key(vi.name)} = {axis} is outside the rank {rank} of that input"
            )
        axis %= rank
    declared = idmod.declared_units(meta, vi.name, where)
    port = Port(vi.name, canonical, axis, None, rank, shape, vi.type.tensor_type.elem_type)
    if axis is None:
        return port, None
    size = shape[axis] if shape is not None else None
    if declared is not None:
        if isinstance(size, int) and len(declared) != size:
            raise SurgeryError(
                f"{where}: input {vi.name!r} has {size} units along axis {axis}, "
                f"but its unit list has {len(declared)} ids"
            )
        port.units = declared
    elif isinstance(size, int):
        port.units = idmod.positional(size, f"{where}: input {vi.name!r}")
    else:
        raise SurgeryError(
            f"{where}: input {vi.name!r} has no static size on its unit axis {axis}; "
            f"declare its units with onnx_surgery.units.{vi.name}"
        )
    if rank is None:  # declared units on an input of unknown rank: every op rule needs the rank
        raise SurgeryError(f"{where}: input {vi.name!r} has declared units but no static rank; give it a shape")
    return port, TU(axis, [table.add(port.uid(u), fixed=True) for u in port.units], rank)


def _mark_identities(gi: GraphIndex, layers: list[Layer], pairing, new_layers_of: set[str] | None) -> None:
    """Name each layer's hidden units after its partner, and let new layers that can start as an
    identity pass their input units through (new: unpaired, or missing from `new_layers_of`)."""
    if pairing is not None:
        for layer in layers:
            layer.units_key = pairing.units_key(layer.id)
        new = [layer for layer in layers if layer.id not in pairing.pairs]
    elif new_layers_of is not None:
        new = [layer for layer in layers if layer.id not in new_layers_of]
    else:
        new = []
    for layer in new:
        layer.identity = identity_possible(gi, layer)


def _output_port(
    gi: GraphIndex, vi: onnx.ValueInfoProto, prop: Propagation, meta: dict[str, str], canonical: str, table: UnitTable
) -> Port:
    """A graph output with the units propagation brought it, joined to its declared (or positional) ids."""
    where = gi.where
    tu = prop.units.get(vi.name)
    shape = gi.shape(vi.name)
    declared = idmod.declared_units(meta, vi.name, where)
    rank = tu.rank if tu else (len(shape) if shape else None)
    port = Port(vi.name, canonical, tu.axis if tu else None, None, rank, shape, vi.type.tensor_type.elem_type)
    if tu is not None:
        if declared is not None and len(declared) != len(tu.ids):
            raise SurgeryError(
                f"{where}: output {vi.name!r} has {len(tu.ids)} units, but its unit list has {len(declared)} ids"
            )
        port.units = declared if declared is not None else idmod.positional(len(tu.ids))
        for raw, unit in zip(tu.ids, port.units):
            if not table.is_fixed(raw):
                table.union(raw, table.add(port.uid(unit), fixed=True))
    elif declared is not None:
        raise SurgeryError(f"{where}: output {vi.name!r} carries no unit axis, but units are declared for it")
    return port


SHAPE_ONLY = ops_with("shape_only")
SUMS = ops_with("sums")


def writes_residual(gi: GraphIndex, layer: Layer) -> bool:
    """Does the layer's output go (through reshapes only) into an Add with another computed tensor:
    the last projection of a block `x + f(x)`? Such a new layer starts at zero, not as an identity."""
    if not layer.kind_spec.zero_in_residual:
        return False
    t = gi.node(layer.nodes[-1]).output[0]
    while True:
        users = [j for j in gi.consumers.get(t, []) if gi.node(j).op_type != "Shape"]
        if len(users) != 1:
            return False
        node = gi.node(users[0])
        if node.op_type in SUMS:
            others = [i for i in node.input if i and i != t]
            return bool(others) and all(not gi.is_const(i) for i in others)
        if node.op_type not in SHAPE_ONLY:
            return False
        t = node.output[0]


def identity_possible(gi: GraphIndex, layer: Layer) -> bool:
    """Can this new layer be initialised so that it computes its input unchanged?"""
    return not writes_residual(gi, layer) and layer.kind_spec.identity_possible(layer)


ACTIVATIONS, NO_OPS = ops_with("activation"), ops_with("no_op")
NONNEGATIVE, KEEPS_SIGN = ops_with("nonnegative"), ops_with("keeps_sign")


def identity_is_exact(gi: GraphIndex, layer: Layer) -> bool:
    """An identity layer is exact when nothing non-idempotent follows it: directly into the next op,
    or through a ReLU whose input was already non-negative (a layer inserted after a ReLU)."""
    out = gi.node(layer.nodes[-1]).output[0]
    after = []
    t = out
    while True:
        users = gi.consumers.get(t, [])
        if len(users) != 1 or gi.node(users[0]).op_type not in ACTIVATIONS:
            break
        node = gi.node(users[0])
        after.append(node.op_type)
        t = node.output[0]
    if any(op != "Relu" and op not in NO_OPS for op in after):
        return False
    if "Relu" not in after:
        return True
    t = layer.data_input
    while t in gi.producer:
        node = gi.node(gi.producer[t])
        if node.op_type in NONNEGATIVE:
            return True
        if node.op_type not in KEEPS_SIGN or not node.input:
            return False
        t = node.input[0]
    return False


def pair_ports(old: list[str], new: list[str], explicit: dict[str, str], kind: str) -> dict[str, str]:
    """new name -> old name: explicit renames, then equal names, then a lone pair of differing names."""
    mapping = {}
    for n in new:
        if n in explicit:
            if explicit[n] not in old:
                raise SurgeryError(f"rename {n}={explicit[n]}: the old model has no {kind} named {explicit[n]!r}")
            mapping[n] = explicit[n]
        elif n in old:
            mapping[n] = n
    free_new = [n for n in new if n not in mapping]
    free_old = [o for o in old if o not in mapping.values()]
    if len(free_new) == 1 and len(free_old) == 1 and len(new) == 1 and len(old) == 1:
        mapping[free_new[0]] = free_old[0]
    return mapping
