"""One model as the tool sees it: layers, graph inputs and outputs with their unit ids,
and the ids propagated through the whole graph."""
from __future__ import annotations

from dataclasses import dataclass, field

import onnx

from . import attributes
from . import contract
from . import ids as idmod
from .errors import SurgeryError
from .graph import GraphIndex, attr
from .kinds import Layer
from .layers import find_layers
from .propagate import Propagation, size1_moves
from .units import TU, UnitTable

INDEX_TYPES = {onnx.TensorProto.INT64, onnx.TensorProto.INT32}
PASS_AXIS = {"Cast", "Identity", "Dropout", "Relu", "Tanh", "Sigmoid", "Neg", "Abs", "Clip", "LeakyRelu", "Elu", "Selu"}


@dataclass
class Port:
    """A graph input or output: its name, the name it pairs with, its unit axis and declared unit ids."""
    name: str
    canonical: str
    axis: int | None
    units: list[str] | None     # declared or positional, not namespaced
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
    pairing: object = None      # pairing.Pairing of the new model's layers with the old model's

    def resolve(self, ids):
        return None if ids is None else self.table.resolve(ids)


def _infer_input_axis(gi: GraphIndex, layers: list[Layer], name: str, rank: int) -> int | None:
    """The axis of a graph input that its first layer reads as units, followed through
    Transposes and elementwise ops (tf2onnx's NHWC-to-NCHW Transpose in front of a Conv)."""
    by_input: dict[str, list[Layer]] = {}
    for layer in layers:
        by_input.setdefault(layer.data_input, []).append(layer)
    frontier = [(name, list(range(rank)))]  # tensor, mapping: axis of tensor -> axis of the graph input
    seen = set()
    while frontier:
        tensor, mapping = frontier.pop(0)
        if tensor in seen:
            continue
        seen.add(tensor)
        for layer in by_input.get(tensor, []):
            if layer.kind_spec.reads_indices:
                return None
            axis = layer.in_axis
            if axis is not None and axis < 0:
                axis += len(mapping)
            if axis is not None and 0 <= axis < len(mapping) and mapping[axis] is not None:
                return mapping[axis]
        for j in gi.consumers.get(tensor, []):
            node = gi.node(j)
            if node.op_type == "Transpose":
                perm = attributes.perm(attr(node, "perm"), len(mapping), f"{gi.where}: {gi.node_label(j)}")
                frontier.append((node.output[0], [mapping[p] for p in perm]))
            elif node.op_type in PASS_AXIS and node.input[0] == tensor:
                frontier.append((node.output[0], mapping))
            elif node.op_type in ("Reshape", "Squeeze", "Unsqueeze") and node.input[0] == tensor:
                # tf2onnx's NHWC-to-NCHW Reshape of a one-channel image: size-1 axes move, the others stay
                moves = size1_moves(gi.shape(tensor) or [], gi.shape(node.output[0]) or [])
                if moves is not None and len(gi.shape(tensor)) == len(mapping):
                    out = [None] * len(gi.shape(node.output[0]))
                    for i, o in moves.items():
                        out[o] = mapping[i]
                    frontier.append((node.output[0], out))
            elif _scales_by_constant(gi, node, tensor, len(mapping)):
                frontier.append((node.output[0], mapping))
    return rank - 1 if rank else None


SCALE_OPS = {"Div", "Mul", "Add", "Sub"}


def _scales_by_constant(gi: GraphIndex, node, tensor: str, rank: int) -> bool:
    """x / 255 and the like (SB3's image preprocessing): an elementwise op with a constant of no
    higher rank keeps the axes of x."""
    if node.op_type not in SCALE_OPS or len(node.input) != 2 or tensor not in node.input:
        return False
    other = node.input[1] if node.input[0] == tensor else node.input[0]
    if other == tensor or other not in gi.constants:
        return False
    return len(gi.constants[other].dims) <= rank


def analyse(model: onnx.ModelProto, where: str, *, rename: dict[str, str] | None = None,
            new_layers_of: set[str] | None = None, data=None, pair=None) -> ModelView:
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
        if vi.name in gi.inits:
            continue
        shape = gi.shape(vi.name)
        rank = len(shape) if shape is not None else None
        axis = idmod.declared_axis(meta, vi.name, where)
        if axis is None and rank is not None and rank >= 2 and vi.type.tensor_type.elem_type not in INDEX_TYPES:
            # (a rank-0 or rank-1 input, like RecurrentPPO's episode_start, is one value per sample: no units;
            # integer inputs are indices, like a language model's token ids [batch, seq])
            axis = _infer_input_axis(gi, layers, vi.name, rank)
        elif axis is not None and rank is not None:
            if not -rank <= axis < rank:
                raise SurgeryError(f"{where}: {contract.axis_key(vi.name)} = {axis} is outside the rank {rank} of that input")
            axis %= rank
        declared = idmod.declared_units(meta, vi.name, where)
        canonical = rename.get(vi.name, vi.name)
        port = Port(vi.name, canonical, axis, None, rank, shape, vi.type.tensor_type.elem_type)
        if axis is not None:
            size = shape[axis] if shape is not None else None
            if declared is not None:
                if isinstance(size, int) and len(declared) != size:
                    raise SurgeryError(f"{where}: input {vi.name!r} has {size} units along axis {axis}, "
                                       f"but its unit list has {len(declared)} ids")
                port.units = declared
            elif isinstance(size, int):
                port.units = idmod.positional(size, f"{where}: input {vi.name!r}")
            else:
                raise SurgeryError(f"{where}: input {vi.name!r} has no static size on its unit axis {axis}; "
                                   f"declare its units with onnx_surgery.units.{vi.name}")
            seeds[vi.name] = TU(axis, [table.add(port.uid(u), fixed=True) for u in port.units], rank)
        else:
            seeds[vi.name] = None
        inputs[vi.name] = port

    pairing = pair(gi, layers) if pair is not None else None
    if pairing is not None:
        from .pairing import units_key
        for layer in layers:
            layer.units_key = units_key(layer.id, pairing)
        for layer in layers:
            if layer.id not in pairing.pairs:
                layer.identity = identity_possible(gi, layer)
    # new layers that can start as an identity pass their input units through
    elif new_layers_of is not None:
        for layer in layers:
            if layer.id not in new_layers_of:
                layer.identity = identity_possible(gi, layer)

    prop = Propagation(gi, layers, seeds, table)
    prop.run()

    outputs: dict[str, Port] = {}
    for vi in model.graph.output:
        tu = prop.units.get(vi.name)
        shape = gi.shape(vi.name)
        canonical = rename.get(vi.name, vi.name)
        declared = idmod.declared_units(meta, vi.name, where)
        port = Port(vi.name, canonical, tu.axis if tu else None, None, tu.rank if tu else (len(shape) if shape else None),
                    shape, vi.type.tensor_type.elem_type)
        if tu is not None:
            if declared is not None and len(declared) != len(tu.ids):
                raise SurgeryError(f"{where}: output {vi.name!r} has {len(tu.ids)} units, but its unit list has {len(declared)} ids")
            port.units = declared if declared is not None else idmod.positional(len(tu.ids))
            for raw, unit in zip(tu.ids, port.units):
                if not table.is_fixed(raw):
                    table.union(raw, table.add(port.uid(unit), fixed=True))
        elif declared is not None:
            raise SurgeryError(f"{where}: output {vi.name!r} carries no unit axis, but units are declared for it")
        outputs[vi.name] = port

    for layer in layers:
        layer.in_ids = table.resolve(layer.in_ids) if layer.in_ids is not None else None
        layer.out_ids = table.resolve(layer.out_ids) if layer.out_ids is not None else None
    view = ModelView(model, gi, layers, inputs, outputs, table, prop, where, pairing=pairing)
    view.layer_by_id = {layer.id: layer for layer in layers}
    return view


SHAPE_ONLY = {"Reshape", "Transpose", "Identity", "Dropout", "Squeeze", "Unsqueeze", "Cast", "Flatten"}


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
        if node.op_type in ("Add", "Sum"):
            others = [i for i in node.input if i and i != t]
            return bool(others) and all(not gi.is_const(i) for i in others)
        if node.op_type not in SHAPE_ONLY:
            return False
        t = node.output[0]


def identity_possible(gi: GraphIndex, layer: Layer) -> bool:
    """Can this new layer be initialised so that it computes its input unchanged?"""
    return not writes_residual(gi, layer) and layer.kind_spec.identity_possible(layer)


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
