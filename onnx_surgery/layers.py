"""Layer kinds and their weight layouts, stated once.

A layer is a node whose trainable tensors are initializers. For every tensor
(a *slot*) the layout names the role of each axis:

  in       input units (columns of a dense weight, input channels of a conv)
  out      the layer's output units; with `gates=G` the axis holds G blocks of H
  self     the layer's own units read back (columns of a recurrent weight R)
  dir      direction of a recurrent layer (1 or 2)
  vocab    rows of an embedding table (token ids, positional)
  k0, k1.. kernel taps (spatial): a kernel-size change copies the centred overlap
  none     an axis without units (size-1 broadcast axes, a baked batch dimension)
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import onnx

from . import ids as idmod
from .errors import SurgeryError
from .graph import GraphIndex, attr
from .normalise import Findings, normalise

# Ops that carry trainable weights but that this tool does not transfer.
UNSUPPORTED = {
    "QLinearConv": "quantized convolution",
    "QLinearMatMul": "quantized matrix multiplication",
    "MatMulInteger": "quantized integer matrix multiplication",
    "ConvInteger": "quantized integer convolution",
    "DynamicQuantizeLSTM": "quantized LSTM",
}


@dataclass
class Slot:
    name: str                 # weight, bias, recurrence, scale, mean, var, initial_h, initial_c, peephole, table
    tensor: str               # initializer name; "" when the model has none (a dropped bias)
    roles: tuple[str, ...]
    gates: int = 1            # blocks on the 'out' axis
    shape: tuple[int, ...] = ()


@dataclass
class Layer:
    id: str
    kind: str                 # dense, conv, convtranspose, lstm, gru, rnn, batchnorm, layernorm, instancenorm, embedding,
                              # scale (Mul/Add by a per-unit vector: a norm's gain or bias exported in pieces)
    node: int                 # index of the main node
    nodes: list[int]          # main node plus the Add of a MatMul's bias
    data_input: str           # tensor carrying the input units
    in_axis: int | None       # axis of data_input carrying units (None: embedding indices)
    out_tensors: list[tuple[str, int]]
    slots: dict[str, Slot]
    tied: bool = False        # output units are the input units (norms, depthwise conv)
    attrs: dict = field(default_factory=dict)
    out_units_override: list[str] | None = None
    # filled by propagation:
    in_ids: list[str] | None = None
    out_ids: list[str] | None = None
    identity: bool = False    # a new layer initialised as identity (its output units are its input units)
    units_key: str | None = None  # what its hidden unit ids are named after (its old partner's id); default: id

    @property
    def key(self) -> str:
        return self.units_key or self.id

    @property
    def out_size(self) -> int:
        return int(self.attrs["out_size"])


# --------------------------------------------------------------------------
# layouts: one function per layer kind family

def _dense_slots(weight: str, w_shape, trans_b: bool, bias: str, b_shape) -> dict[str, Slot]:
    slots = {"weight": Slot("weight", weight, ("out", "in") if trans_b else ("in", "out"), shape=tuple(w_shape))}
    slots["bias"] = Slot("bias", bias, _bias_roles(b_shape), shape=tuple(b_shape) if bias else ())
    return slots


def _bias_roles(shape) -> tuple[str, ...]:
    if not shape:
        return ("out",)
    return tuple("none" for _ in shape[:-1]) + ("out",)


def _kernel_roles(rank: int) -> tuple[str, ...]:
    return tuple(f"k{i}" for i in range(rank))


def recurrent_gates(kind: str) -> int:
    return {"lstm": 4, "gru": 3, "rnn": 1}[kind]


class LayerFinder:
    def __init__(self, gi: GraphIndex, found: Findings):
        self.gi = gi
        self.found = found   # what the exporter normalisations found (layer-id sources, Tensordots)

    def _init_shape(self, name: str):
        return [int(d) for d in self.gi.weights[name].dims]

    def _is_weight(self, name: str) -> bool:
        return bool(name) and name in self.gi.weights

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
            if (op in UNSUPPORTED and any(self._is_weight(i) for i in node.input)) or (
                    op == "DequantizeLinear" and self._is_weight(node.input[0]) and len(self._init_shape(node.input[0])) >= 2):
                what = UNSUPPORTED.get(op, "quantized weight (QDQ)")
                raise SurgeryError(f"{gi.where}: {gi.node_label(k)} is a {what}; quantized layers are not supported, "
                                   "run the surgery on the float model and quantize afterwards")
            layer = None
            if op == "Gemm":
                layer = self._gemm(k, node)
            elif op == "MatMul":
                layer = self._matmul(k, node)
            elif op in ("Conv", "ConvTranspose"):
                layer = self._conv(k, node)
            elif op in ("LSTM", "GRU", "RNN"):
                layer = self._recurrent(k, node)
            elif op in ("BatchNormalization", "InstanceNormalization", "LayerNormalization"):
                layer = self._norm(k, node)
            elif op == "Gather":
                layer = self._embedding(k, node)
            elif op in ("Mul", "Add"):
                layer = (self._table(k, node) if op == "Add" else None) or self._scale(k, node)
            elif op in ("Loop", "Scan", "If", "SequenceMap"):
                self._refuse_weights_in_subgraph(k, node)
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
            found = self.found
            lid = idmod.default_layer_id(node, tensor, found.scoped_ids.get(layer.node), found.param_modules.get(tensor or ""),
                                         found.named_ids.get(layer.node))
            explicit[id(layer)] = idmod.LAYER_ID in meta
            if idmod.OUT_UNITS in meta:
                layer.out_units_override = idmod.parse_id_list(meta[idmod.OUT_UNITS], f"{gi.where}: {gi.node_label(layer.node)} out_units")
            if lid in seen:
                other = seen[lid]
                if explicit[id(layer)] and explicit[id(other)]:
                    raise SurgeryError(f"{gi.where}: layer id {lid!r} is given to two layers "
                                       f"({gi.node_label(other.node)} and {gi.node_label(layer.node)}); layer ids must be unique")
                # a derived default that repeats (a module called twice) gets a suffix
                n = 2
                while f"{lid}#{n}" in seen:
                    n += 1
                lid = f"{lid}#{n}"
            layer.id = lid
            seen[lid] = layer

    # -- kinds -----------------------------------------------------------------
    def _bias_add(self, out: str, size: int):
        """The Add right after a MatMul whose other operand is a 1-D (or [1, M]) constant of the output size."""
        gi = self.gi
        users = gi.consumers.get(out, [])
        if len(users) != 1:
            return None, None
        j = users[0]
        node = gi.node(j)
        reshaped = self.found.tensordot.get(out)   # a Tensordot's Reshape between MatMul and bias (normalise)
        if reshaped is not None and (gi.shape(reshaped) or [None])[-1] == size:
            out, j = reshaped, gi.consumers[reshaped][0]
            node = gi.node(j)
        if node.op_type != "Add" or len(node.input) != 2:
            return None, None
        other = node.input[1] if node.input[0] == out else node.input[0]
        if other == out or not self._is_weight(other):
            return None, None
        shape = self._init_shape(other)
        if not shape or shape[-1] != size or any(d != 1 for d in shape[:-1]):
            return None, None
        return j, other

    def _gemm(self, k, node) -> Layer | None:
        if len(node.input) < 2 or not self._is_weight(node.input[1]):
            return None
        w = node.input[1]
        shape = self._init_shape(w)
        if len(shape) != 2:
            return None
        trans_b = bool(attr(node, "transB", 0))
        trans_a = bool(attr(node, "transA", 0))
        out_size = shape[0] if trans_b else shape[1]
        in_size = shape[1] if trans_b else shape[0]
        bias = node.input[2] if len(node.input) > 2 and self._is_weight(node.input[2]) else ""
        if len(node.input) > 2 and node.input[2] and not bias:
            return None  # a bias computed at run time: not a layer we can own
        b_shape = self._init_shape(bias) if bias else []
        slots = _dense_slots(w, shape, trans_b, bias, b_shape)
        if bias and (not b_shape or b_shape[-1] != out_size):  # a scalar or [M, 1] bias: broadcast, copied as is
            slots["bias"].roles = tuple("none" for _ in b_shape)
        return Layer("", "dense", k, [k], node.input[0], 0 if trans_a else 1, [(node.output[0], 1)], slots,
                     attrs={"out_size": out_size, "in_size": in_size, "op": "Gemm",
                            "alpha": attr(node, "alpha", 1.0), "beta": attr(node, "beta", 1.0)})

    def _matmul(self, k, node) -> Layer | None:
        a, b = node.input[0], node.input[1]
        if not self._is_weight(b) or self._is_weight(a):
            return None
        shape = self._init_shape(b)
        if len(shape) != 2:
            return None
        in_rank = len(self.gi.shape(a) or [0, 0])
        j, bias = self._bias_add(node.output[0], shape[1])
        nodes = [k] if j is None else [k, j]
        out = node.output[0] if j is None else self.gi.node(j).output[0]
        slots = _dense_slots(b, shape, False, bias or "", self._init_shape(bias) if bias else [])
        out_rank = len(self.gi.shape(out) or [0] * in_rank)   # a Tensordot's Reshape sits between MatMul and bias
        return Layer("", "dense", k, nodes, a, in_rank - 1, [(out, out_rank - 1)], slots,
                     attrs={"out_size": shape[1], "in_size": shape[0], "op": "MatMul", "bias_node": j})

    def _conv(self, k, node) -> Layer | None:
        if len(node.input) < 2 or not self._is_weight(node.input[1]):
            return None
        w = node.input[1]
        shape = self._init_shape(w)
        if len(shape) < 3:
            return None
        group = attr(node, "group", 1)   # at least 1 (attributes.py)
        spatial = _kernel_roles(len(shape) - 2)
        transpose = node.op_type == "ConvTranspose"
        if transpose:
            in_size, out_size = shape[0], shape[1] * group
        else:
            out_size, in_size = shape[0], shape[1] * group
        tied = False
        if group == 1:
            roles = ("in", "out") + spatial if transpose else ("out", "in") + spatial
        elif not transpose and group == in_size and out_size == in_size:
            roles = ("out", "none") + spatial  # depthwise: filter c reads channel c only
            tied = True
        else:
            roles = None  # grouped convolution: see plan
        bias = node.input[2] if len(node.input) > 2 and self._is_weight(node.input[2]) else ""
        if bias and self._init_shape(bias) != [out_size]:
            raise SurgeryError(f"{self.gi.where}: {self.gi.node_label(k)}: its bias {bias!r} has shape {self._init_shape(bias)}; "
                               f"{node.op_type} takes a 1-D bias of its {out_size} output channels")
        slots = {"weight": Slot("weight", w, roles or tuple("none" for _ in shape), shape=tuple(shape)),
                 "bias": Slot("bias", bias, ("out",) if tied or roles else ("none",), shape=tuple(self._init_shape(bias)) if bias else ())}
        return Layer("", "convtranspose" if transpose else "conv", k, [k], node.input[0], 1, [(node.output[0], 1)], slots,
                     tied=tied, attrs={"out_size": out_size, "in_size": in_size, "group": group,
                                       "grouped": roles is None, "kernel": shape[2:],
                                       "pads": attr(node, "pads"), "strides": attr(node, "strides"),
                                       "dilations": attr(node, "dilations"), "auto_pad": attr(node, "auto_pad", b"NOTSET")})

    def _recurrent(self, k, node) -> Layer | None:
        if len(node.input) < 3 or not (self._is_weight(node.input[1]) and self._is_weight(node.input[2])):
            return None
        kind = node.op_type.lower()
        gates = recurrent_gates(kind)
        w_shape = self._init_shape(node.input[1])
        r_shape = self._init_shape(node.input[2])
        if len(w_shape) != 3 or len(r_shape) != 3 or w_shape[1] % gates or r_shape[:2] != w_shape[:2] \
                or r_shape[2] * gates != w_shape[1]:
            raise SurgeryError(f"{self.gi.where}: {self.gi.node_label(k)}: weights of shapes {w_shape} and {r_shape} do not make "
                               f"a {node.op_type} (W [directions, {gates}*hidden, inputs], R [directions, {gates}*hidden, hidden])")
        hidden = attr(node, "hidden_size", w_shape[1] // gates)
        if hidden != w_shape[1] // gates:
            raise SurgeryError(f"{self.gi.where}: {self.gi.node_label(k)}: hidden_size {hidden!r} does not match its weights "
                               f"({w_shape[1] // gates} units)")
        if attr(node, "layout", 0) != 0:
            raise SurgeryError(f"{self.gi.where}: {self.gi.node_label(k)} uses layout=1 (batch-first); only layout 0 is supported")
        slots = {
            "weight": Slot("weight", node.input[1], ("dir", "out", "in"), gates, tuple(w_shape)),
            "recurrence": Slot("recurrence", node.input[2], ("dir", "out", "self"), gates, tuple(self._init_shape(node.input[2]))),
        }
        names = {3: ("bias", ("dir", "out"), 2 * gates), 5: ("initial_h", ("dir", "none", "out"), 1)}
        if kind == "lstm":
            names[6] = ("initial_c", ("dir", "none", "out"), 1)
            names[7] = ("peephole", ("dir", "out"), 3)
        for idx, (name, roles, g) in names.items():
            if len(node.input) > idx and self._is_weight(node.input[idx]):
                shape = self._init_shape(node.input[idx])
                if len(shape) != len(roles) or shape[0] != w_shape[0] or shape[-1] != g * hidden:
                    raise SurgeryError(f"{self.gi.where}: {self.gi.node_label(k)}: its {name} {node.input[idx]!r} has shape "
                                       f"{shape}; {node.op_type} needs [{w_shape[0]}, {'batch, ' if len(roles) == 3 else ''}"
                                       f"{g * hidden}]")
                slots[name] = Slot(name, node.input[idx], roles, g, tuple(shape))
            elif name == "bias":
                slots[name] = Slot(name, "", roles, g)
        outs = []
        if len(node.output) > 0 and node.output[0]:
            outs.append((node.output[0], 3))
        for o in node.output[1:3]:
            if o:
                outs.append((o, 2))
        direction = attr(node, "direction", b"forward")
        direction = direction.decode() if isinstance(direction, bytes) else direction
        return Layer("", kind, k, [k], node.input[0], 2, outs, slots,
                     attrs={"out_size": hidden, "in_size": w_shape[2], "direction": direction,
                            "num_directions": w_shape[0], "linear_before_reset": attr(node, "linear_before_reset", 0)})

    def _norm(self, k, node) -> Layer | None:
        op = node.op_type
        n_params = {"BatchNormalization": 5, "InstanceNormalization": 3, "LayerNormalization": 3}[op]
        params = [i for i in node.input[1:n_params]]
        if not params or not all(self._is_weight(p) for p in params if p):
            return None
        names = {"BatchNormalization": ("scale", "bias", "mean", "var"),
                 "InstanceNormalization": ("scale", "bias"), "LayerNormalization": ("scale", "bias")}[op]
        slots = {}
        size = None
        for name, tensor in zip(names, params):
            shape = self._init_shape(tensor) if tensor else []
            if tensor and len(shape) != 1:
                if op == "LayerNormalization":
                    return None  # normalised over several axes: not a per-unit layer
                raise SurgeryError(f"{self.gi.where}: {self.gi.node_label(k)}: its {name} {tensor!r} has shape {shape}; "
                                   f"{op} takes one value per channel (a 1-D tensor)")
            if size is not None and shape and shape[0] != size:
                raise SurgeryError(f"{self.gi.where}: {self.gi.node_label(k)}: its parameters hold {size} and {shape[0]} "
                                   "values; one per channel each")
            size = size or (shape[0] if shape else None)
            slots[name] = Slot(name, tensor, ("out",), shape=tuple(shape))
        if op == "LayerNormalization":
            axis = attr(node, "axis", -1)
            kind, in_axis = "layernorm", axis
        else:
            kind, in_axis = ("batchnorm" if op == "BatchNormalization" else "instancenorm"), 1
        rank = len(self.gi.shape(node.input[0]) or [])
        if in_axis < 0:
            if not rank:
                in_axis = -1
            else:
                in_axis += rank
        return Layer("", kind, k, [k], node.input[0], in_axis, [(node.output[0], in_axis)], slots, tied=True,
                     attrs={"out_size": size, "in_size": size, "epsilon": attr(node, "epsilon", 1e-5)})

    def _embedding(self, k, node) -> Layer | None:
        table, indices = node.input[0], node.input[1]
        if not self._is_weight(table) or self._is_weight(indices) or self.gi.is_const(indices):
            return None
        shape = self._init_shape(table)
        if len(shape) != 2 or attr(node, "axis", 0) != 0:
            return None
        rank = len(self.gi.shape(indices) or [0])
        slots = {"table": Slot("table", table, ("vocab", "out"), shape=tuple(shape))}
        return Layer("", "embedding", k, [k], indices, None, [(node.output[0], rank)], slots,
                     attrs={"out_size": shape[1], "in_size": shape[0], "vocab": shape[0]})

    def _scale(self, k, node) -> Layer | None:
        """A norm's gain or bias exported in pieces (RMSNorm's `weight * x`, tf2onnx's LayerNormalization):
        Mul or Add of a tensor whose last axis has n values by a 1-D float initializer of n > 1 values."""
        if len(node.input) != 2:
            return None
        consts = [i for i in node.input if self._is_weight(i) or self.gi.is_const(i)]
        if len(consts) != 1 or consts[0] not in self.gi.inits:
            return None
        w = consts[0]
        t = self.gi.inits[w]
        shape = self._init_shape(w)
        if len(shape) != 1 or shape[0] < 2 or t.data_type not in (onnx.TensorProto.FLOAT, onnx.TensorProto.DOUBLE,
                                                                   onnx.TensorProto.FLOAT16, onnx.TensorProto.BFLOAT16):
            return None
        data = node.input[1] if node.input[0] == w else node.input[0]
        in_shape, out_shape = self.gi.shape(data), self.gi.shape(node.output[0])
        # the data must hold the units already (not broadcast from 1: rotary `positions * inv_freq` is no norm)
        if not in_shape or not out_shape or in_shape[-1] != shape[0] or out_shape[-1] != shape[0]:
            return None
        name = "scale" if node.op_type == "Mul" else "bias"
        return Layer("", "scale", k, [k], data, len(in_shape) - 1, [(node.output[0], len(out_shape) - 1)],
                     {name: Slot(name, w, ("out",), shape=tuple(shape))},
                     tied=True, attrs={"out_size": shape[0], "in_size": shape[0], "op": node.op_type})

    def _table(self, k, node) -> Layer | None:
        """A learned table added to activations: position embeddings [T, d] (an exporter folds
        `pos.weight[:T]` or `pos(arange(T))` into such a constant). Rows are positions, copied where
        both tables have them; columns are the units of the stream it is added to."""
        if len(node.input) != 2:
            return None
        for j in (0, 1):
            w, x = node.input[j], node.input[1 - j]
            nodes = [k]
            sliced = self._leading_rows(w)   # `pos.weight[:T]` with T read from the input's shape
            if sliced is not None:
                nodes, w = [self.gi.producer[w], k], sliced
            if not self._is_weight(w) or self._is_weight(x) or self.gi.is_const(x):
                continue
            shape = self._init_shape(w)
            if len(shape) not in (2, 3) or shape[-2] < 2 or (len(shape) == 3 and shape[0] != 1):
                continue
            values = self.gi.array(w) if np.prod(shape) <= 1 << 20 else None
            # a float mask (0 / -inf) added to attention scores is not a table
            if values is None or not np.isfinite(values).all() or np.all((values == 0) | (values <= -1e4)):
                continue
            x_shape = self.gi.shape(x)
            if not x_shape or x_shape[-1] != shape[-1]:
                continue
            rank = len(x_shape)
            roles = ("none",) * (len(shape) - 1) + ("out",)
            return Layer("", "table", k, nodes, x, rank - 1, [(node.output[0], rank - 1)],
                         {"table": Slot("table", w, roles, shape=tuple(shape))}, tied=True,
                         attrs={"out_size": shape[-1], "in_size": shape[-1], "rows": shape[-2]})
        return None

    def _leading_rows(self, name: str) -> str | None:
        """The 2-D weight of which `name` is the first rows (a Slice from 0 on axis 0, to a length
        computed at run time), else None."""
        gi = self.gi
        if name not in gi.producer:
            return None
        node = gi.node(gi.producer[name])
        if node.op_type != "Slice" or len(node.input) < 3 or not self._is_weight(node.input[0]):
            return None
        starts = gi.const(node.input[1])
        axes = gi.const(node.input[3]) if len(node.input) > 3 and node.input[3] else np.array([0])
        steps = gi.const(node.input[4]) if len(node.input) > 4 and node.input[4] else np.array([1])
        if starts is None or axes is None or steps is None or len(self._init_shape(node.input[0])) != 2:
            return None
        if np.ravel(starts).tolist() != [0] or np.ravel(axes).tolist() not in ([0], [-2]) or np.ravel(steps).tolist() != [1]:
            return None
        return node.input[0]

    def _refuse_weights_in_subgraph(self, k, node) -> None:
        gi = self.gi
        uses = []
        for a in node.attribute:
            if a.type == onnx.AttributeProto.GRAPH:
                uses += [t for t in _outer_names(a.g) if t in gi.inits and gi.inits[t].ByteSize() > 64]
                uses += _own_weights(a.g)
        uses += [i for i in node.input if i in gi.inits and len(gi.inits[i].dims) >= 2]
        if uses:
            raise SurgeryError(
                f"{gi.where}: {gi.node_label(k)} holds weights inside its body ({uses[0]!r}); layers inside Loop, Scan and If "
                "are not supported (tf2onnx turns Keras GRU into a Loop: use converters.keras.export, or LSTM)")


    def _refuse_weights_in_custom_op(self, k, node) -> None:
        """A node of another domain (a model-local function, an onnxruntime contrib op) that holds weights."""
        gi = self.gi
        funcs = {(f.domain, f.name): f for f in gi.model.functions}
        uses = [i for i in node.input if self._is_weight(i) and len(self._init_shape(i)) >= 2]
        fn = funcs.get((node.domain, node.op_type))
        if fn is not None:
            uses += _own_weights(fn)
            if uses:
                raise SurgeryError(f"{gi.where}: {gi.node_label(k)} calls the model-local function {node.domain}.{node.op_type} "
                                   f"with weights ({uses[0]!r}); layers inside model-local functions are not supported "
                                   "(export with functions inlined)")
        elif uses:
            raise SurgeryError(f"{gi.where}: {gi.node_label(k)} of domain {node.domain!r} holds weights ({uses[0]!r}); "
                               "onnx-surgery transfers only standard ONNX layers (export without fused or custom ops)")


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


def _outer_names(g: onnx.GraphProto) -> set[str]:
    """Names a subgraph reads from its enclosing scope."""
    local = {i.name for i in g.input} | {t.name for t in g.initializer}
    for n in g.node:
        local.update(n.output)
    used = set()
    for n in g.node:
        used.update(i for i in n.input if i and i not in local)
        for a in n.attribute:
            if a.type == onnx.AttributeProto.GRAPH:
                used |= _outer_names(a.g) - local
    return used


def find_layers(gi: GraphIndex, found: Findings | None = None) -> list[Layer]:
    """The layers of a normalised graph (`found`: what `normalise(gi)` returned; run here when None)."""
    return LayerFinder(gi, normalise(gi) if found is None else found).find()
