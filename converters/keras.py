"""Keras 3 (TensorFlow backend) <-> annotated ONNX, through tf2onnx.

``export(model, path, ...)`` wraps the model in a ``tf.function`` with a
dynamic batch dimension and converts it with ``tf2onnx.convert.from_function``
(``tf2onnx.convert.from_keras`` fails on Keras 3: KeyError 'keras_tensor_...').
Graph inputs are named ``input_names`` (default: the Keras input names),
outputs ``output_names`` (default ``output_0``, ...) instead of tf2onnx's
``Identity:0``.  It writes the onnx-surgery annotations:

* ``onnx_surgery.layer_id`` = the Keras layer name on every trainable node
  (tf2onnx names nodes ``functional/fc1/MatMul`` but fused LSTMs ``LSTM__72``
  with weights ``W0__69``, so ids come from value matching, not names).
  Name your layers: auto names (``dense_3``) differ between two models built
  in one session, and layers are paired by id.
* ``onnx_surgery.units.<tensor>`` from ``units=``.
* ``onnx_surgery.param_map`` with, per Keras variable (``v.path``), the
  initializer and the transform:

  - Dense kernel [in, out] -> MatMul weight [in, out]: ``identity``; bias
    -> the Add's initializer: ``identity``.
  - Conv kernel [*K, I, O] (HWIO) -> ONNX [O, I, *K] (OIHW): ``permute``
    with ``perm`` (3, 2, 0, 1) for Conv2D (and Conv2DTranspose [H, W, O, I] ->
    [I, O, H, W]); Conv1D runs as a 2-D conv, kernel [W, I, O] -> [O, I, 1, W]
    (``permute`` with ``expand``; its bias Add is folded back into the Conv);
    DepthwiseConv / SeparableConv depthwise kernel [*K, I, M] -> [I*M, 1, *K]
    (``depthwise``).
  - BatchNormalization gamma, beta, moving_mean, moving_variance ->
    BatchNormalization scale, B, mean, var: ``identity``.
  - LSTM kernel [I, 4H] / recurrent_kernel [H, 4H] -> W [1, 4H, I] /
    R [1, 4H, H]: ``rnn`` with layout ``in_out`` (transpose) and gate blocks
    Keras i,f,c,o -> ONNX i,o,f,c; the single bias [4H] -> B = [bias, 0]
    (``B_sum``; read back as W_bias + R_bias).
  - GRU (see below) kernel/recurrent_kernel likewise, gate order z,r,h
    unchanged; reset_after=True bias [2, 3H] -> B = [bias[0], bias[1]]
    (``B_rows``) with ``linear_before_reset=1``; reset_after=False: ``B_sum``.
  - Bidirectional(LSTM): tf2onnx fuses both directions into one node; the
    ``forward_lstm`` tensors are ``direction`` 0, the ``backward_lstm`` ones 1.
  - Embedding table -> Gather: ``identity``.

tf2onnx quirks handled here:

* it drops all-zero biases and merges equal tensors: every variable is
  temporarily given unique random values for the conversion (values identify
  the initializers), then the real values are written into them.
* Keras 3 BatchNormalization is traced as mul/add, which tf2onnx folds into
  the preceding Conv (``.../convolution/merged_input``).  During conversion
  BN is traced as ``FusedBatchNormV3`` (channels-last only) and tf2onnx's
  Conv+BatchNormalization fusion is disabled, so it stays a
  BatchNormalization node (for 2-D inputs the Reshapes around it are removed).
* tf2onnx 1.17 converts a Keras 3 GRU into an ONNX ``Loop`` whose body holds
  the weights: its Keras-GRU pattern expects Keras 2's BiasAdd and fails on
  Keras 3's AddV2/strided-slice cell; ``unroll=True`` gives an unrolled
  MatMul/Split graph and ``reset_after=False`` another Loop, neither a GRU.
  With ``fuse_gru=True`` (default) the converter replaces the Loop of every
  plain GRU layer (forward, not stateful, no mask, no returned state,
  tanh/sigmoid/relu activations) by one ONNX GRU node; other GRUs stay
  Loops, which the core refuses.

Not layers for the core: LayerNormalization (tf2onnx decomposes it into
ReduceMean/Mul/Add; its gamma/beta are still in the map and load back),
SimpleRNN and Bidirectional(GRU) (Loops).  ``inputs_as_nchw=["img"]`` makes an
image input channels-first in ONNX, as a torch CNN's.

``load_weights(model, path_or_model)`` reads the map back into the Keras
model with ``set_weights``, all or nothing.
"""

from __future__ import annotations

import contextlib
import os
import threading
import warnings
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import keras  # noqa: E402
import numpy as np  # noqa: E402
import onnx  # noqa: E402
import tensorflow as tf  # noqa: E402
from onnx import helper, numpy_helper  # noqa: E402

from . import ConversionError  # noqa: E402
from . import _common as C  # noqa: E402
from .quiet import tf_info_silenced  # noqa: E402

__all__ = ["export", "load_weights", "ConversionError"]

_LOCK = threading.Lock()
_ACTIVATIONS = {"tanh": "Tanh", "sigmoid": "Sigmoid", "relu": "Relu"}


# --------------------------------------------------------------------------
# model walking
# --------------------------------------------------------------------------


def _check_model(model: Any) -> None:
    if not isinstance(model, keras.Model):
        raise ConversionError(f"expected a keras.Model, got {type(model).__name__}")
    if not model.built or not getattr(model, "inputs", None):
        raise ConversionError("the Keras model has no defined inputs; build it with keras.Input(...) first")


def _owners(model: keras.Model) -> dict[int, keras.layers.Layer]:
    """id(variable) -> the (innermost non-model) layer that owns it."""
    owners: dict[int, keras.layers.Layer] = {}

    def walk(layer: keras.layers.Layer) -> None:
        subs = getattr(layer, "layers", None)
        if isinstance(layer, keras.Model) and subs:
            for sub in subs:
                walk(sub)
            return
        for v in layer.weights:
            owners.setdefault(id(v), layer)

    walk(model)
    return owners


def _is_float(v: Any) -> bool:
    return "float" in str(v.dtype)


def _variables(model: keras.Model) -> list[Any]:
    return [v for v in model.weights if _is_float(v)]


@contextlib.contextmanager
def _randomized(model: keras.Model, seed: int = 20240613) -> Iterator[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    saved = [(v, np.array(v.numpy())) for v in _variables(model)]
    randoms: dict[str, np.ndarray] = {}
    try:
        for v, orig in saved:
            positive = v.path.endswith("moving_variance")
            vals = C.unique_values(orig.shape, rng, positive=positive, dtype=orig.dtype)
            v.assign(vals)
            randoms[v.path] = vals
        yield randoms
    finally:
        for v, orig in saved:
            v.assign(orig)


@contextlib.contextmanager
def _fused_batchnorm() -> Iterator[None]:
    """Trace Keras BatchNormalization as FusedBatchNormV3 and keep Conv+BN apart."""
    import keras.src.backend.tensorflow.ops.nn as knn
    from tf2onnx.optimizer import back_to_back_optimizer as b2b

    original = knn.batch_normalization

    def batch_normalization(x, mean, variance, axis, offset=None, scale=None, epsilon=1e-3):
        rank = len(x.shape)
        if axis not in (-1, rank - 1) or rank < 2 or x.dtype != tf.float32 or epsilon < 1.001e-5:
            return original(x, mean, variance, axis, offset, scale, epsilon)
        channels = x.shape[-1]
        if offset is None:
            offset = tf.zeros([channels], x.dtype)
        if scale is None:
            scale = tf.ones([channels], x.dtype)
        y = x if rank == 4 else tf.reshape(x, [-1, 1, 1, channels])
        y, _, _ = tf.compat.v1.nn.fused_batch_norm(
            y, scale, offset, mean=mean, variance=variance, epsilon=epsilon, is_training=False, data_format="NHWC"
        )
        if rank == 4:
            return y
        return tf.reshape(y, [-1, channels] if rank == 2 else tf.shape(x))

    key = ("Conv", "BatchNormalization")
    fusion = b2b._func_map.pop(key, None)
    knn.batch_normalization = batch_normalization
    try:
        yield
    finally:
        knn.batch_normalization = original
        if fusion is not None:
            b2b._func_map[key] = fusion


# --------------------------------------------------------------------------
# ONNX graph edits
# --------------------------------------------------------------------------


def _producers(graph: onnx.GraphProto) -> dict[str, onnx.NodeProto]:
    return {o: n for n in graph.node for o in n.output}


def _consumers(graph: onnx.GraphProto) -> dict[str, list[onnx.NodeProto]]:
    out: dict[str, list[onnx.NodeProto]] = {}
    for n in graph.node:
        for i in n.input:
            out.setdefault(i, []).append(n)
    return out


def _const_value(graph: onnx.GraphProto, name: str) -> np.ndarray | None:
    for init in graph.initializer:
        if init.name == name:
            return numpy_helper.to_array(init)
    return None


def _drop_unused_initializers(graph: onnx.GraphProto) -> None:
    used: set[str] = set()

    def collect(g: onnx.GraphProto) -> None:
        for n in g.node:
            used.update(n.input)
            for a in n.attribute:
                if a.type == onnx.AttributeProto.GRAPH:
                    collect(a.g)
                elif a.type == onnx.AttributeProto.GRAPHS:
                    for s in a.graphs:
                        collect(s)

    collect(graph)
    used.update(o.name for o in graph.output)
    keep = [i for i in graph.initializer if i.name in used]
    del graph.initializer[:]
    graph.initializer.extend(keep)


def _unwrap_2d_batchnorm(graph: onnx.GraphProto) -> None:
    """Reshape([N,C] -> [N,C,1,1]) -> BatchNormalization -> Reshape(-> [N,C]): drop the Reshapes."""
    prod = _producers(graph)
    cons = _consumers(graph)
    remove: list[onnx.NodeProto] = []
    for bn in graph.node:
        if bn.op_type != "BatchNormalization":
            continue
        pre = prod.get(bn.input[0])
        after = cons.get(bn.output[0], [])
        if (
            pre is None
            or pre.op_type != "Reshape"
            or len(after) != 1
            or after[0].op_type != "Reshape"
            or len(cons.get(pre.output[0], [])) != 1
        ):
            continue
        post = after[0]
        shape_in = _const_value(graph, pre.input[1])
        shape_out = _const_value(graph, post.input[1])
        if (
            shape_in is None
            or shape_out is None
            or len(shape_in) != 4
            or list(shape_in[2:]) != [1, 1]
            or len(shape_out) != 2
            or int(shape_out[1]) != int(shape_in[1])
        ):
            continue
        bn.input[0] = pre.input[0]
        bn.output[0] = post.output[0]
        remove += [pre, post]
    for n in remove:
        graph.node.remove(n)
    if remove:
        _drop_unused_initializers(graph)


def _fold_conv1d_bias(graph: onnx.GraphProto) -> None:
    """Conv -> Squeeze -> Add(bias [1, C, 1]) (tf2onnx's Conv1D) becomes Conv(bias) -> Squeeze."""
    prod = _producers(graph)
    cons = _consumers(graph)
    inits = {i.name: i for i in graph.initializer}
    remove = []
    for add in graph.node:
        if add.op_type != "Add" or len(add.input) != 2:
            continue
        for k in (0, 1):
            bias_name, data = add.input[k], add.input[1 - k]
            sq = prod.get(data)
            if bias_name not in inits or sq is None or sq.op_type != "Squeeze":
                continue
            conv = prod.get(sq.input[0])
            if (
                conv is None
                or conv.op_type != "Conv"
                or len(conv.input) > 2
                or conv.input[1] not in inits
                or len(cons.get(conv.output[0], [])) != 1
                or len(cons.get(sq.output[0], [])) != 1
            ):
                continue
            dims = list(inits[bias_name].dims)
            out_channels = inits[conv.input[1]].dims[0]
            if len(dims) < 2 or dims[0] != 1 or dims[1] != out_channels or any(d != 1 for d in dims[2:]):
                continue
            bias = numpy_helper.to_array(inits[bias_name]).reshape(-1)
            new_name = f"{conv.name}/bias"
            graph.initializer.append(numpy_helper.from_array(bias, new_name))
            conv.input.append(new_name)
            sq.output[0] = add.output[0]
            remove.append(add)
            break
    for n in remove:
        graph.node.remove(n)
    if remove:
        _drop_unused_initializers(graph)


def _gain_last(graph: onnx.GraphProto) -> None:
    """tf2onnx's LayerNormalization computes `x_centred * (rsqrt(var) * gamma)`; make it
    `(x_centred * rsqrt(var)) * gamma`, so that the gain multiplies the features themselves (a per-unit
    layer for the core, like RMSNorm's weight)."""
    prod = _producers(graph)
    cons = _consumers(graph)
    inits = {i.name: i for i in graph.initializer}
    for outer in graph.node:
        if outer.op_type != "Mul" or len(outer.input) != 2:
            continue
        for k in (0, 1):
            inner = prod.get(outer.input[k])
            if inner is None or inner.op_type != "Mul" or len(cons.get(inner.output[0], [])) != 1:
                continue
            gains = [i for i in inner.input if i in inits and len(inits[i].dims) == 1 and inits[i].dims[0] > 1]
            if len(gains) != 1 or inner.input[0] == inner.input[1]:
                continue
            scale = inner.input[1] if inner.input[0] == gains[0] else inner.input[0]
            data = outer.input[1 - k]
            # inner: data * scale -> t ; outer: t * gain (same names, same order in the graph)
            inner.input[:] = [data, scale]
            outer.input[:] = [inner.output[0], gains[0]]
            break


def _hoist_head_bias(graph: onnx.GraphProto) -> None:
    """MatMul -> Reshape([.., d] -> [.., heads, head_dim]) -> Add(bias [heads, head_dim]) (a Keras
    MultiHeadAttention projection) becomes MatMul -> Add(bias [heads*head_dim]) -> Reshape: the
    bias of a dense layer, where the core finds it. Separate from the attention rules of the core."""
    prod = _producers(graph)
    cons = _consumers(graph)
    inits = {i.name: i for i in graph.initializer}
    before: dict[int, onnx.NodeProto] = {}  # id(Reshape) -> the Add that now runs before it
    for add in graph.node:
        if add.op_type != "Add" or len(add.input) != 2:
            continue
        for k in (0, 1):
            bias_name, data = add.input[k], add.input[1 - k]
            rs = prod.get(data)
            if bias_name not in inits or rs is None or rs.op_type != "Reshape":
                continue
            mm = prod.get(rs.input[0])
            if (
                mm is None
                or mm.op_type != "MatMul"
                or mm.input[1] not in inits
                or len(inits[mm.input[1]].dims) != 2
                or len(cons.get(mm.output[0], [])) != 1
                or len(cons.get(rs.output[0], [])) != 1
                or len(cons.get(bias_name, [])) != 1
            ):
                continue
            dims = list(inits[bias_name].dims)
            if len(dims) != 2 or dims[0] * dims[1] != inits[mm.input[1]].dims[1]:
                continue
            bias = numpy_helper.to_array(inits[bias_name]).reshape(-1)
            inits[bias_name].CopyFrom(numpy_helper.from_array(bias, bias_name))
            flat = f"{mm.output[0]}__biased"
            add.input[:] = [mm.output[0], bias_name]
            add.output[0], rs.output[0], rs.input[0] = flat, add.output[0], flat
            before[id(rs)] = add
            break
    if not before:
        return
    moved = {id(a) for a in before.values()}
    nodes = []
    for n in graph.node:  # keep the order topological: each Add just before its Reshape
        if id(n) in moved:
            continue
        if id(n) in before:
            nodes.append(_copy_node(before[id(n)]))
        nodes.append(_copy_node(n))
    del graph.node[:]
    graph.node.extend(nodes)


def _copy_node(n: onnx.NodeProto) -> onnx.NodeProto:
    c = onnx.NodeProto()
    c.CopyFrom(n)
    return c


def _activation_name(fn: Any) -> str | None:
    try:
        name = keras.activations.serialize(fn)
    except Exception:
        name = getattr(fn, "__name__", None)
    if isinstance(name, dict):
        name = name.get("config", name.get("class_name"))
    return _ACTIVATIONS.get(str(name))


def _gru_fusable(layer: Any) -> str | None:
    """Why the layer can't be fused, or None."""
    if layer.go_backwards:
        return "go_backwards=True"
    if layer.stateful:
        return "stateful=True"
    if layer.return_state:
        return "return_state=True"
    if _activation_name(layer.activation) is None or _activation_name(layer.recurrent_activation) is None:
        return "an activation other than tanh/sigmoid/relu"
    return None


def _fuse_gru(model: onnx.ModelProto, layer: Any, values: Mapping[str, np.ndarray], opset: int) -> str | None:
    """Replace the tf2onnx Loop of Keras GRU ``layer`` by an ONNX GRU node.

    ``values`` are the (randomized) Keras variable values by path.  Returns None
    on success, else the reason the layer was left alone.
    """
    graph = model.graph
    why = _gru_fusable(layer)
    if why:
        return why
    tag = f"/{layer.name}/"
    inits = {i.name for i in graph.initializer}
    consts = _constant_tensors(graph)
    # constant-only nodes (loop conditions) may be shared between layers by
    # tf2onnx's merge_duplication: keep them out of the group, DCE removes them
    group = [n for n in graph.node if tag in n.name and not all(o in consts for o in n.output)]
    if not any(n.op_type == "Loop" for n in group):
        return None if any(n.op_type == "GRU" for n in group) else "no Loop node found"
    produced = {o for n in group for o in n.output}
    ext_in = []
    for n in group:
        for i in _node_inputs(n):
            if i and i not in produced and i not in inits and i not in consts and i not in ext_in:
                ext_in.append(i)
    in_group = {id(n) for n in group}
    graph_outputs = {o.name for o in graph.output}
    ext_out = []
    for n in graph.node:
        if id(n) in in_group:
            continue
        for i in _node_inputs(n):
            if i in produced and i not in ext_out:
                ext_out.append(i)
    ext_out += [o for o in produced if o in graph_outputs and o not in ext_out]
    if len(ext_in) != 1 or len(ext_out) != 1:
        return f"its subgraph has {len(ext_in)} inputs and {len(ext_out)} outputs (mask?)"
    x, y = ext_in[0], ext_out[0]
    cell = layer.cell
    kernel = values[cell.kernel.path]
    units = kernel.shape[1] // 3
    prefix = next(n.name for n in group if n.op_type == "Loop").rsplit(tag, 1)[0] + tag
    w = kernel.T[None]
    r = values[cell.recurrent_kernel.path].T[None]
    if cell.use_bias:
        bias = values[cell.bias.path]
        if layer.reset_after:
            b = np.concatenate([bias[0], bias[1]])[None]
        else:
            b = np.concatenate([bias, np.zeros_like(bias)])[None]
    else:
        b = np.zeros((1, 6 * units), kernel.dtype)
    names = {k: f"{prefix}GRU/{k}" for k in ("W", "R", "B", "xt", "Y", "Y_h", "sq", "axes")}
    new_inits = [
        numpy_helper.from_array(np.ascontiguousarray(w), names["W"]),
        numpy_helper.from_array(np.ascontiguousarray(r), names["R"]),
        numpy_helper.from_array(np.ascontiguousarray(b), names["B"]),
    ]
    nodes = [helper.make_node("Transpose", [x], [names["xt"]], name=f"{prefix}GRU/transpose_in", perm=[1, 0, 2])]
    nodes.append(
        helper.make_node(
            "GRU",
            [names["xt"], names["W"], names["R"], names["B"]],
            [names["Y"], names["Y_h"]],
            name=f"{prefix}GRU",
            hidden_size=units,
            direction="forward",
            linear_before_reset=1 if layer.reset_after else 0,
            activations=[_activation_name(layer.recurrent_activation), _activation_name(layer.activation)],
        )
    )
    axis = 1 if layer.return_sequences else 0
    src = names["Y"] if layer.return_sequences else names["Y_h"]
    if opset >= 13:
        new_inits.append(numpy_helper.from_array(np.array([axis], np.int64), names["axes"]))
        squeeze = helper.make_node(
            "Squeeze", [src, names["axes"]], [names["sq"] if layer.return_sequences else y], name=f"{prefix}GRU/squeeze"
        )
    else:
        squeeze = helper.make_node(
            "Squeeze", [src], [names["sq"] if layer.return_sequences else y], name=f"{prefix}GRU/squeeze", axes=[axis]
        )
    nodes.append(squeeze)
    if layer.return_sequences:
        nodes.append(
            helper.make_node("Transpose", [names["sq"]], [y], name=f"{prefix}GRU/transpose_out", perm=[1, 0, 2])
        )
    # insert where the first node reading x was, so the order stays topological
    position = next(i for i, n in enumerate(graph.node) if id(n) in in_group and x in _node_inputs(n))
    kept = [n for n in graph.node if id(n) not in in_group]
    before = sum(1 for n in list(graph.node)[:position] if id(n) not in in_group)
    rebuilt = kept[:before] + nodes + kept[before:]
    del graph.node[:]
    graph.node.extend(rebuilt)
    graph.initializer.extend(new_inits)
    dropped = produced - {y}
    keep_vi = [v for v in graph.value_info if v.name not in dropped]
    del graph.value_info[:]
    graph.value_info.extend(keep_vi)
    _remove_dead_nodes(graph)
    _drop_unused_initializers(graph)
    return None


def _node_inputs(node: onnx.NodeProto) -> list[str]:
    """Explicit inputs plus the outer-scope names its subgraphs read."""
    names = list(node.input)
    for a in node.attribute:
        subs = (
            [a.g]
            if a.type == onnx.AttributeProto.GRAPH
            else list(a.graphs)
            if a.type == onnx.AttributeProto.GRAPHS
            else []
        )
        for g in subs:
            local = {i.name for i in g.input} | {i.name for i in g.initializer}
            for n in g.node:
                for i in _node_inputs(n):
                    if i and i not in local:
                        names.append(i)
                local.update(n.output)
    return names


def _constant_tensors(graph: onnx.GraphProto) -> set[str]:
    """Tensors computed from initializers only (no graph input upstream)."""
    consts = {i.name for i in graph.initializer}
    for n in graph.node:
        ins = [i for i in _node_inputs(n) if i]
        if all(i in consts for i in ins):
            consts.update(o for o in n.output if o)
    return consts


def _remove_dead_nodes(graph: onnx.GraphProto) -> None:
    while True:
        used = {o.name for o in graph.output}
        for n in graph.node:
            used.update(_node_inputs(n))
        dead = [n for n in graph.node if not any(o in used for o in n.output if o)]
        if not dead:
            return
        for n in dead:
            graph.node.remove(n)


# --------------------------------------------------------------------------
# matching
# --------------------------------------------------------------------------


def _conv_perm(ndim: int) -> list[int]:
    return [ndim - 1, ndim - 2, *range(ndim - 2)]


_RNN_LAYERS = (keras.layers.LSTM, keras.layers.GRU, keras.layers.SimpleRNN)


def _rnn_fields(rnn: Any, v: Any, value: np.ndarray) -> tuple[dict, np.ndarray] | None:
    """(entry fields, the ONNX block of one direction) for a variable of an RNN layer."""
    cell = rnn.cell
    op = "LSTM" if isinstance(rnn, keras.layers.LSTM) else "GRU" if isinstance(rnn, keras.layers.GRU) else "RNN"
    perm = C.LSTM_GATE_PERM if op == "LSTM" else C.KERAS_GRU_GATE_PERM if op == "GRU" else [0]
    base = {"transform": "rnn", "op": op, "gates": len(perm), "gate_perm": perm, "layout": "in_out", "direction": 0}
    if v is cell.kernel or v is cell.recurrent_kernel:
        e = {**base, "slot": "W" if v is cell.kernel else "R"}
        return e, C.rnn_block(e, value)
    if getattr(cell, "bias", None) is not None and v is cell.bias:
        if value.ndim == 2:  # GRU reset_after: [2, 3H]
            return {**base, "slot": "B_rows"}, np.concatenate(
                [C.reorder_gates(value[0], perm), C.reorder_gates(value[1], perm)]
            )
        blk = C.reorder_gates(value, perm)
        return {**base, "slot": "B_sum"}, np.concatenate([blk, np.zeros_like(blk)])
    return None


def _candidates(layer: Any, v: Any, value: np.ndarray, randoms: Mapping[str, np.ndarray]) -> list[dict]:
    """Possible (entry fields, expected initializer array) for one variable."""
    out: list[dict] = []
    if isinstance(layer, _RNN_LAYERS):
        got = _rnn_fields(layer, v, value)
        if got:
            out.append({"fields": got[0], "expected": got[1][None]})
    if isinstance(layer, keras.layers.Bidirectional) and isinstance(layer.forward_layer, _RNN_LAYERS):
        # tf2onnx fuses both directions into one node: W [2, G*H, I], B [2, 2*G*H]
        fw, bw = layer.forward_layer, layer.backward_layer
        mine, other = (fw, bw) if any(v is w for w in fw.weights) else (bw, fw)
        index = next(i for i, w in enumerate(mine.weights) if w is v)
        twin = other.weights[index]
        got = _rnn_fields(mine, v, value)
        twin_got = _rnn_fields(other, twin, randoms[twin.path]) if got else None
        if got and twin_got:
            d = 0 if mine is fw else 1
            blocks = [got[1], twin_got[1]] if d == 0 else [twin_got[1], got[1]]
            out.append({"fields": {**got[0], "direction": d}, "expected": np.stack(blocks)})
            out.append({"fields": got[0], "expected": got[1][None]})
    out.append({"fields": {"transform": "identity"}, "expected": value})
    if value.ndim == 2:
        out.append({"fields": {"transform": "transpose"}, "expected": np.ascontiguousarray(value.T)})
    if value.ndim >= 3:
        perm = _conv_perm(value.ndim)
        out.append(
            {"fields": {"transform": "permute", "perm": perm}, "expected": np.ascontiguousarray(value.transpose(perm))}
        )
        out.append({"fields": {"transform": "depthwise"}, "expected": C.depthwise_to_onnx(value)})
    if value.ndim >= 2:
        # MultiHeadAttention: kernels [d, heads, head_dim] / [heads, head_dim, d] and biases
        # [heads, head_dim], which tf2onnx folds into the 2-D MatMul weight or a flat bias
        for shape in ((value.shape[0], -1), (-1, value.shape[-1]), (-1,)):
            flat = value.reshape(shape)
            if flat.shape != value.shape:
                out.append({"fields": {"transform": "reshape"}, "expected": np.ascontiguousarray(flat)})
    if value.ndim == 3:  # Conv1D through ExpandDims + Conv2D
        out.append(
            {
                "fields": {"transform": "permute", "perm": [3, 2, 0, 1], "expand": 0},
                "expected": np.ascontiguousarray(value[None].transpose(3, 2, 0, 1)),
            }
        )
    return out


def _match(model: keras.Model, randoms: Mapping[str, np.ndarray], index: C.InitializerIndex) -> list[dict]:
    owners = _owners(model)
    entries = []
    for i, v in enumerate(model.weights):
        if not _is_float(v):
            continue
        layer = owners.get(id(v))
        lname = layer.name if layer is not None else v.path.split("/")[0]
        if isinstance(layer, keras.layers.MultiHeadAttention) and v.path.count("/") >= 2:
            lname = v.path.rsplit("/", 1)[0]  # one layer per projection: mha/query, mha/key, ...
        value = randoms[v.path]
        entry: dict[str, Any] = {
            "param": v.path,
            "kind": "variable",
            "index": i,
            "module": lname,
            "layer": lname,
            "shape": list(value.shape),
        }
        for cand in _candidates(layer, v, value, randoms):
            hits = index.find(cand["expected"])
            if hits:
                entry.update(cand["fields"], initializer=hits[0], copies=hits[1:])
                break
        else:
            entry.update(
                initializer=None,
                transform="identity",
                reason="not an initializer of the converted graph (unused, folded by tf2onnx, or inside a Loop body)",
            )
        entries.append(entry)
    return entries


# --------------------------------------------------------------------------
# export
# --------------------------------------------------------------------------


def _default_input_names(model: keras.Model) -> list[str]:
    names = []
    for i, t in enumerate(model.inputs):
        name = getattr(t, "name", None) or ""
        name = name.split(":")[0]
        if not name or name.startswith("keras_tensor"):
            name = f"input_{i}"
        names.append(name)
    return names


def _example_inputs(model: keras.Model, batch: int = 2) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    out = []
    for t in model.inputs:
        shape = [batch] + [d if d is not None else 3 for d in t.shape[1:]]
        dtype = np.dtype(str(t.dtype))
        if np.issubdtype(dtype, np.integer):
            out.append(rng.integers(0, 2, size=shape).astype(dtype))
        else:
            out.append(rng.standard_normal(shape).astype(dtype))
    return out


def _as_list(x: Any) -> list:
    if isinstance(x, dict):
        return [x[k] for k in x]
    if isinstance(x, (list, tuple)):
        return list(x)
    return [x]


def export(
    model: Any,
    path: Any = None,
    *,
    units: Mapping[str, Sequence[Any]] | None = None,
    input_names: Sequence[str] | None = None,
    output_names: Sequence[str] | None = None,
    opset: int = 17,
    fuse_gru: bool = True,
    inputs_as_nchw: Sequence[str] | None = None,
    example_inputs: Sequence[np.ndarray] | None = None,
    check: bool = True,
) -> onnx.ModelProto:
    """Convert a built Keras model to an annotated ONNX model (saved to ``path`` if given).

    Through tf2onnx; every trainable node gets its Keras layer name as layer id, so name the
    layers you want to pair (Keras default names come from a per-process counter).

    Args:
        model: a built Keras 3 model.
        path: where to save the model; None to only return it.
        units: unit ids per graph input/output name; positional when absent.
        input_names: the graph inputs' names (default: the Keras inputs' names).
        output_names: the graph outputs' names (default: the Keras outputs' names).
        opset: the ONNX opset tf2onnx writes.
        fuse_gru: rewrite a plain GRU, which tf2onnx turns into a Loop, into one ONNX GRU node.
        inputs_as_nchw: input names whose ONNX input is channels-first (NCHW, as torch's)
            although the Keras model reads NHWC; tf2onnx adds the Transpose. Useful when the
            other model of a surgery is a torch CNN.
        example_inputs: arrays (Keras layout) that feed the onnxruntime check; by default
            random normal data.
        check: run onnxruntime on the example inputs and require the model's outputs.

    Returns:
        The annotated model.

    Raises:
        ConversionError: the model cannot be converted, or its conversion does not compute its outputs.

    Examples:
        >>> from onnx_surgery.converters import keras as ck
        >>> inp = keras.Input((4,), name="obs")
        >>> old = keras.Model(inp, keras.layers.Dense(3, name="q")(inp))
        >>> model = ck.export(old, "old.onnx", output_names=["q"])
    """
    import tf2onnx

    _check_model(model)
    C.check_units(units)
    input_names, output_names = C.check_names(input_names, "input_names="), C.check_names(output_names, "output_names=")
    C.check_names(inputs_as_nchw, "inputs_as_nchw=")
    C.check_opset(opset, "opset=")
    C.check_flag(fuse_gru, "fuse_gru=")
    C.check_flag(check, "check=")
    n_in = len(model.inputs)
    input_names = list(input_names) if input_names is not None else _default_input_names(model)
    if len(input_names) != n_in:
        raise ConversionError(f"{len(input_names)} input_names for {n_in} model inputs")
    n_out = len(model.outputs)
    output_names = list(output_names) if output_names is not None else [f"output_{i}" for i in range(n_out)]
    if len(output_names) != n_out:
        raise ConversionError(f"{len(output_names)} output_names for {n_out} model outputs")
    examples = list(example_inputs) if example_inputs is not None else _example_inputs(model)
    reference = [np.asarray(o) for o in _as_list(model(examples if n_in > 1 else examples[0], training=False))]
    specs = [tf.TensorSpec((None, *t.shape[1:]), t.dtype, name=n) for t, n in zip(model.inputs, input_names)]
    nchw = [n for n in (inputs_as_nchw or [])]
    unknown = [n for n in nchw if n not in input_names]
    if unknown:
        raise ConversionError(f"inputs_as_nchw names {unknown}, not inputs {input_names}")

    def call(*xs: Any) -> Any:
        out = model(list(xs) if len(xs) > 1 else xs[0], training=False)
        return tuple(_as_list(out))

    fn = tf.function(call, input_signature=specs)
    originals = {v.path: np.array(v.numpy()) for v in _variables(model)}
    grus = []
    with _LOCK, _randomized(model) as randoms:
        with warnings.catch_warnings(), _fused_batchnorm(), tf_info_silenced():
            warnings.simplefilter("ignore")
            try:
                onnx_model, _ = tf2onnx.convert.from_function(
                    fn, input_signature=specs, opset=opset, inputs_as_nchw=list(nchw) or None
                )
            except Exception as exc:
                raise ConversionError(
                    f"tf2onnx could not convert {model.name}: {type(exc).__name__}: "
                    f"{str(exc).splitlines()[0] if str(exc) else ''}"
                ) from exc
        if fuse_gru:
            owners = _owners(model)
            layers = {id(owned): owned for owned in owners.values()}
            for layer in layers.values():
                if isinstance(layer, keras.layers.GRU):
                    why = _fuse_gru(onnx_model, layer, randoms, opset)
                    if why:
                        warnings.warn(f"Keras GRU layer '{layer.name}' stays an ONNX Loop: {why}", stacklevel=2)
                    grus.append(layer.name)
        _unwrap_2d_batchnorm(onnx_model.graph)
        _fold_conv1d_bias(onnx_model.graph)
        _hoist_head_bias(onnx_model.graph)
        _gain_last(onnx_model.graph)
        loops = [n.name for n in onnx_model.graph.node if n.op_type == "Loop"]
        if loops:
            warnings.warn(
                f"the converted graph has ONNX Loop nodes {loops} (a recurrent layer tf2onnx did "
                f"not fuse); onnx-surgery cannot change the layers inside them",
                stacklevel=2,
            )
        index = C.InitializerIndex(onnx_model)
        entries = _match(model, randoms, index)
    C.write_values(onnx_model, entries, originals, index)
    missing = [e["param"] for e in entries if e.get("initializer") is None]
    if missing:
        warnings.warn(
            f"Keras model {model.name}: no initializer holds {missing}; "
            f"load_weights(strict=True) will refuse this file",
            stacklevel=2,
        )
    graph = onnx_model.graph
    for vi, name in zip(list(graph.input), input_names):
        C.rename_tensor(graph, vi.name, name)
    for vi in graph.input:
        C.set_batch_dim(vi, 0)
    for vi, name in zip(list(graph.output), output_names):
        C.rename_tensor(graph, vi.name, name)
    init_layer: dict[str, str] = {}
    for e in entries:
        if e.get("initializer") is not None:
            for init in [e["initializer"], *e.get("copies", [])]:
                init_layer.setdefault(init, e["layer"])
    C.annotate_layers(onnx_model, init_layer)
    C.write_units(onnx_model, units)
    C.write_param_map(onnx_model, "keras", entries, exporter="tf2onnx")
    if check:
        feeds = {}
        for name, x in zip(input_names, examples):
            x = np.asarray(x)
            feeds[name] = np.moveaxis(x, -1, 1) if name in nchw else x
        got = C.run_onnx(onnx_model, feeds)
        C.compare_outputs(reference, got, output_names, f"export of Keras model {model.name}")
    if path is not None:
        C.save_model(onnx_model, path)
    return onnx_model


# --------------------------------------------------------------------------
# load back
# --------------------------------------------------------------------------


def load_weights(model: Any, path_or_model: Any, *, strict: bool = True, param_map: Any = None) -> list[str]:
    """Put the initializers of an ONNX model back into a Keras model (``set_weights``).

    Variables are matched by path (``fc1/kernel``); when the paths differ only
    because Keras auto-named the layers differently (``dense`` vs ``dense_3``)
    and the model has the same number of variables, by position.  All shapes
    are validated first; on error the model is untouched.

    Args:
        model: the Keras model to load into.
        path_or_model: a path, an ``onnx.ModelProto`` or the ``Result`` of
            ``onnx_surgery.surgery`` (the same in every converter's ``load_weights``).
        strict: a variable without a value, or a mapped one the model lacks, raises ConversionError.
        param_map: the parameter map to use (an exported ONNX file / ModelProto / the JSON
            object) instead of the model's own.

    Returns:
        The paths of the variables that were loaded.

    Raises:
        ConversionError: a tensor that does not fit, named (nothing is assigned).

    Examples:
        >>> result = onnx_surgery.surgery("old.onnx", "new.onnx")
        >>> ck.load_weights(new_keras_model, result)
        ['fc1/kernel', 'fc1/bias', 'q/kernel', 'q/bias']
    """
    _check_model(model)
    C.check_flag(strict, "strict=")
    onnx_model = C.load_model(path_or_model)
    entries = [dict(e) for e in C.read_param_map(onnx_model, "keras", param_map)]
    weights = list(model.weights)
    floats = [v for v in weights if _is_float(v)]
    paths = {v.path for v in floats}
    if (
        any(e["param"] not in paths for e in entries)
        and len(entries) == len(floats)
        and all(isinstance(e.get("index"), int) and e["index"] < len(weights) for e in entries)
    ):
        for e in entries:
            e["param"] = weights[e["index"]].path
    wanted = {v.path: tuple(v.shape) for v in floats}
    values = C.extract(entries, onnx_model, wanted=wanted, strict=strict, framework="keras")
    new = []
    for v in weights:
        if v.path in values:
            new.append(np.asarray(values[v.path], dtype=str(v.dtype)))
        else:
            new.append(np.array(v.numpy()))
    model.set_weights(new)
    return list(values)
