"""Finding the layers of a graph: the walk over its nodes, asking the registered kinds
(onnx_surgery/kinds/) about each node, then the layer ids. Layouts and what each kind
means live in its own file there."""

from __future__ import annotations

import onnx

from . import contract
from . import ids as idmod
from .errors import SurgeryError
from .graph import GraphIndex
from .io.tensors import outer_reads
from .kinds import Layer, kinds_for_op
from .kinds.base import init_shape, is_weight
from .normalise import normalise

# Ops that carry trainable weights but that this tool does not transfer.
UNSUPPORTED = {
    "QLinearConv": "quantized convolution",
    "QLinearMatMul": "quantized matrix multiplication",
    "MatMulInteger": "quantized integer matrix multiplication",
    "ConvInteger": "quantized integer convolution",
    "DynamicQuantizeLSTM": "quantized LSTM",
}


class LayerFinder:
    def __init__(self, gi: GraphIndex):
        self.gi = gi

    def find(self) -> list[Layer]:
        gi = self.gi
        layers: list[Layer] = []
        claimed: set[int] = set()
        for k in gi.order:
            node = gi.node(k)
            if node.domain not in ("", "ai.onnx"):
                self._refuse_weights_in_custom_op(k, node)
                continue
            op = node.op_type
            if (op in UNSUPPORTED and any(is_weight(gi, i) for i in node.input)) or (
                op == "DequantizeLinear" and is_weight(gi, node.input[0]) and len(init_shape(gi, node.input[0])) >= 2
            ):
                what = UNSUPPORTED.get(op, "quantized weight (QDQ)")
                raise SurgeryError(
                    f"{gi.where}: {gi.node_label(k)} is a {what}; quantized layers are not supported, "
                    "run the surgery on the float model and quantize afterwards"
                )
            layer = None
            if op in ("Loop", "Scan", "If", "SequenceMap"):
                self._refuse_weights_in_subgraph(k, node)
            for kind in kinds_for_op(op):
                layer = kind.find(gi, k, node)
                if layer is not None:
                    break
            if layer is not None and k not in claimed:
                claimed.update(layer.nodes)
                layers.append(layer)
        self._assign_ids(layers)
        return layers

    # -- layer ids -------------------------------------------------------------
    def _assign_ids(self, layers: list[Layer]) -> None:
        gi = self.gi
        seen: dict[str, Layer] = {}
        explicit = {}
        for layer in layers:
            node = gi.node(layer.node)
            meta = idmod.props(node)
            weight = layer.slots.get("weight") or layer.slots.get("table") or layer.slots.get("scale")
            tensor = weight.tensor if weight else None
            found = gi.found  # what the exporter normalisations found (normalise.normalise)
            lid = idmod.default_layer_id(
                node,
                tensor,
                layer.kind_spec.default_id(layer) or found.scoped_ids.get(layer.node),
                found.param_modules.get(tensor or ""),
                found.named_ids.get(layer.node),
            )
            explicit[id(layer)] = contract.LAYER_ID in meta
            if contract.OUT_UNITS in meta:
                layer.out_units_override = idmod.parse_id_list(
                    meta[contract.OUT_UNITS], f"{gi.where}: {gi.node_label(layer.node)} out_units"
                )
            if lid in seen:
                other = seen[lid]
                if explicit[id(layer)] and explicit[id(other)] and not tied_uses(layer, other):
                    raise SurgeryError(
                        f"{gi.where}: layer id {lid!r} is given to two layers "
                        f"({gi.node_label(other.node)} and {gi.node_label(layer.node)}); layer ids must be unique"
                    )
                # a derived default that repeats (a module called twice), or one table read by two layers
                # (T5's encoder and decoder embeddings: a converter gives both its module's id), gets a suffix
                n = 2
                while f"{lid}#{n}" in seen:
                    n += 1
                lid = f"{lid}#{n}"
            layer.id = lid
            seen[lid] = layer

    # -- refusals ------------------------------------------------------------
    def _refuse_weights_in_subgraph(self, k, node) -> None:
        gi = self.gi
        uses = []
        for a in node.attribute:
            if a.type == onnx.AttributeProto.GRAPH:
                uses += [t for t in outer_reads(a.g) if t in gi.inits and gi.inits[t].ByteSize() > 64]
                uses += _own_weights(a.g)
        uses += [i for i in node.input if i in gi.inits and len(gi.inits[i].dims) >= 2]
        if uses:
            raise SurgeryError(
                f"{gi.where}: {gi.node_label(k)} holds weights inside its body ({uses[0]!r}); layers inside Loop, Scan and If "
                "are not supported (tf2onnx turns Keras GRU into a Loop: use onnx_surgery.converters.keras.export, or LSTM)"
            )

    def _refuse_weights_in_custom_op(self, k, node) -> None:
        """A node of another domain (a model-local function, an onnxruntime contrib op) that holds weights."""
        gi = self.gi
        funcs = {(f.domain, f.name): f for f in gi.model.functions}
        uses = [i for i in node.input if is_weight(gi, i) and len(init_shape(gi, i)) >= 2]
        fn = funcs.get((node.domain, node.op_type))
        if fn is not None:
            uses += _own_weights(fn)
            if uses:
                raise SurgeryError(
                    f"{gi.where}: {gi.node_label(k)} calls the model-local function {node.domain}.{node.op_type} "
                    f"with weights ({uses[0]!r}); layers inside model-local functions are not supported "
                    "(export with functions inlined)"
                )
        elif uses:
            raise SurgeryError(
                f"{gi.where}: {gi.node_label(k)} of domain {node.domain!r} holds weights ({uses[0]!r}); "
                "onnx-surgery transfers only standard ONNX layers (export without fused or custom ops)"
            )


def tied_uses(a: Layer, b: Layer) -> bool:
    """Are two layers of one kind two uses of the same weight (one tied parameter)?"""
    tensors = [{s.tensor for s in layer.slots.values() if s.tensor} for layer in (a, b)]
    return a.kind == b.kind and bool(tensors[0]) and tensors[0] == tensors[1]


def _own_weights(g) -> list[str]:
    """Weights a subgraph or function holds itself: its initializers and 2-D-or-more Constants, at any depth."""
    out = [t.name for t in getattr(g, "initializer", ()) if len(t.dims) >= 2]
    for n in g.node:
        for a in n.attribute:
            if a.type == onnx.AttributeProto.TENSOR and len(a.t.dims) >= 2:
                out.append(n.output[0] if n.output else a.t.name)
            elif a.type == onnx.AttributeProto.GRAPH:
                out += _own_weights(a.g)
            elif a.type == onnx.AttributeProto.GRAPHS:
                for sub in a.graphs:
                    out += _own_weights(sub)
    return out


def find_layers(gi: GraphIndex) -> list[Layer]:
    """The layers of a graph, once the exporter normalisations have recorded what finding them reads."""
    normalise(gi)
    return LayerFinder(gi).find()
