"""One step of a Flax ``nnx.OptimizedLSTMCell`` as one ONNX LSTM node (framework-free: onnx, numpy).

jax2onnx traces ``cell((c, h), x)`` into its arithmetic: ``Gemm(x, dense_i) + Gemm(h, dense_h)``,
a Split into the gate blocks (Flax's order i, f, g, o), Sigmoid / Tanh, and the products
``c' = f*c + i*g``, ``h' = o*tanh(c')``.  The core sees two dense layers whose 4H outputs the
gate products tie to the H units of ``c``, so a surgery cannot change that cell.  Rewritten as
``LSTM(X=x[None], initial_h=h[None], initial_c=c[None])`` with one time step, it is the
recurrent kind the core knows (gate-aware: input and hidden widening).  The parameter map says
``rnn``: ``dense_i.kernel`` [I, 4H] -> ``W[0]`` and ``dense_h.kernel`` [H, 4H] -> ``R[0]``
(layout ``in_out``, gate blocks i, f, g, o -> ONNX i, o, f, c), ``dense_h.bias`` -> ``B[0]`` as
``B_sum`` (the input projection has no bias).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import onnx
from onnx import helper, numpy_helper

from . import _common as C


def rnn_fields(slot: str, layer: str) -> dict[str, Any]:
    """The param-map fields of one OptimizedLSTMCell tensor held by the fused LSTM node.

    Args:
        slot: which of the LSTM node's initializers holds the tensor (``W``, ``R``, ``B_sum``).
        layer: the cell's layer id.

    Returns:
        The entry's fields (transform ``rnn``, gates and their order, layout, slot, layer).

    Examples:
        >>> rnn_fields("W", "cell")["gate_perm"] == C.LSTM_GATE_PERM
        True
    """
    return {
        "transform": "rnn",
        "op": "LSTM",
        "gates": 4,
        "gate_perm": C.LSTM_GATE_PERM,
        "layout": "in_out",
        "direction": 0,
        "slot": slot,
        "layer": layer,
    }


def onnx_block(fields: Mapping[str, Any], value: np.ndarray) -> np.ndarray:
    """The initializer the fused node holds for ``value`` (one direction, leading axis 1).

    Args:
        fields: the entry's fields, from ``rnn_fields``.
        value: the Flax variable's value.

    Returns:
        The ONNX initializer's value: gates reordered to ONNX's i,o,f,c; a bias as ``[Wb, Rb]``
        with a zero recurrent half.

    Examples:
        >>> onnx_block(rnn_fields("B_sum", "cell"), np.zeros(4 * 8, np.float32)).shape
        (1, 64)
    """
    if fields["slot"] == "B_sum":
        blk = C.reorder_gates(value, fields["gate_perm"])
        return np.concatenate([blk, np.zeros_like(blk)])[None]
    return C.rnn_block(fields, value)[None]


class _Graph:
    def __init__(self, graph: onnx.GraphProto) -> None:
        self.graph = graph
        self.producer = {o: n for n in graph.node for o in n.output}
        self.consumers: dict[str, list[onnx.NodeProto]] = {}
        for n in graph.node:
            for i in n.input:
                self.consumers.setdefault(i, []).append(n)

    def only(self, tensor: str, op: str) -> onnx.NodeProto | None:
        users = self.consumers.get(tensor, [])
        return users[0] if len(users) == 1 and users[0].op_type == op else None

    def binary(self, a: str, op: str) -> tuple[onnx.NodeProto, str] | None:
        """The single ``op`` node reading ``a`` and its other input."""
        node = self.only(a, op)
        if node is None or len(node.input) != 2:
            return None
        other = node.input[1] if node.input[0] == a else node.input[0]
        return node, other


def _gemm_of(g: _Graph, init: str) -> onnx.NodeProto | None:
    users = g.consumers.get(init, [])
    if len(users) != 1 or users[0].op_type != "Gemm" or list(users[0].input[1:2]) != [init]:
        return None
    attrs = {a.name: helper.get_attribute_value(a) for a in users[0].attribute}
    if attrs.get("transA", 0) or attrs.get("transB", 0) or attrs.get("alpha", 1.0) != 1.0:
        return None
    return users[0]


def _step(g: _Graph, gi: onnx.NodeProto, gh: onnx.NodeProto) -> dict[str, Any] | None:
    """x, h, c, h', c' and the nodes of one traced cell step, or None when it is not the pattern."""
    add = g.only(gi.output[0], "Add")
    if add is None or set(add.input) != {gi.output[0], gh.output[0]}:
        return None
    split = g.only(add.output[0], "Split")
    if split is None or len(split.output) != 4:
        return None
    acts = []
    for out, op in zip(split.output, ("Sigmoid", "Sigmoid", "Tanh", "Sigmoid")):
        node = g.only(out, op)
        if node is None:
            return None
        acts.append(node)
    i, f, gg, o = (a.output[0] for a in acts)
    fc = g.binary(f, "Mul")
    ig = g.binary(i, "Mul")
    if fc is None or ig is None or ig[1] != gg:
        return None
    new_c = g.binary(fc[0].output[0], "Add")
    if new_c is None or new_c[1] != ig[0].output[0]:
        return None
    c_out = new_c[0].output[0]
    tanh = next((n for n in g.consumers.get(c_out, []) if n.op_type == "Tanh"), None)
    if tanh is None:
        return None
    new_h = g.binary(tanh.output[0], "Mul")
    if new_h is None or new_h[1] != o:
        return None
    nodes = [gi, gh, add, split, *acts, fc[0], ig[0], new_c[0], tanh, new_h[0]]
    inner = {t for n in nodes for t in n.output} - {c_out, new_h[0].output[0]}
    if any(u not in nodes for t in inner for u in g.consumers.get(t, [])):
        return None  # an intermediate (a gate) is read outside the step
    if any(u is not tanh for u in g.consumers.get(c_out, []) if u in nodes):
        return None
    return {"x": gi.input[0], "h": gh.input[0], "c": fc[1], "h_out": new_h[0].output[0], "c_out": c_out, "nodes": nodes}


def _topo_sort(graph: onnx.GraphProto) -> None:
    """Order the nodes so each comes after the producers of its inputs (stable otherwise)."""
    known = {i.name for i in graph.input} | {i.name for i in graph.initializer} | {""}
    pending, order = list(graph.node), []
    while pending:
        rest = []
        for n in pending:
            if all(i in known for i in n.input):
                order.append(n)
                known.update(n.output)
            else:
                rest.append(n)
        if len(rest) == len(pending):  # a cycle or an outer-scope name: keep what is left as it was
            order += rest
            break
        pending = rest
    del graph.node[:]
    graph.node.extend(order)


def fuse_steps(
    model: onnx.ModelProto, cells: Mapping[str, str], randoms: Mapping[str, np.ndarray], index: C.InitializerIndex
) -> dict[str, dict[str, Any]]:
    """Rewrite each traced OptimizedLSTMCell step into one ONNX LSTM node.

    A cell whose graph is not the pattern keeps its Gemms (and maps as two dense layers).

    Args:
        model: the model jax2onnx wrote, rewritten in place.
        cells: the state path of each cell -> its layer id.
        randoms: the values the variables held while jax2onnx traced (they identify the cell's
            initializers).
        index: the model's initializers by name.

    Returns:
        Per fused variable name, the param-map fields of its entry.

    Examples:
        >>> fused = fuse_steps(model, {"cell": "cell"}, randoms, C.InitializerIndex(model))
    """
    g = _Graph(model.graph)
    fused: dict[str, dict[str, Any]] = {}
    for path, layer in cells.items():
        prefix = f"{path}." if path else ""
        names = {k: f"{prefix}{k}" for k in ("dense_i.kernel", "dense_h.kernel", "dense_h.bias")}
        if any(n not in randoms for n in names.values()) or f"{prefix}dense_i.bias" in randoms:
            continue
        ki, kh = (index.find(randoms[names[k]]) for k in ("dense_i.kernel", "dense_h.kernel"))
        if len(ki) != 1 or len(kh) != 1:
            continue
        gi, gh = _gemm_of(g, ki[0]), _gemm_of(g, kh[0])
        if gi is None or gh is None or len(gi.input) > 2 and gi.input[2]:
            continue
        step = _step(g, gi, gh)
        if step is None:
            continue
        hidden = randoms[names["dense_h.kernel"]].shape[0]
        tag = (path or layer).replace(".", "_")
        inits = {}
        for key, slot in (("dense_i.kernel", "W"), ("dense_h.kernel", "R"), ("dense_h.bias", "B_sum")):
            fields = rnn_fields(slot, layer)
            fused[names[key]] = fields
            inits[slot] = numpy_helper.from_array(onnx_block(fields, randoms[names[key]]), f"{tag}.lstm.{slot}")
        model.graph.initializer.extend(inits.values())
        axes = numpy_helper.from_array(np.array([0], np.int64), f"{tag}.lstm.axes")
        model.graph.initializer.append(axes)
        seq = [f"{tag}.lstm.{t}" for t in ("X", "H0", "C0", "Y", "Y_h", "Y_c")]
        new = [
            helper.make_node("Unsqueeze", [step["x"], axes.name], [seq[0]]),
            helper.make_node("Unsqueeze", [step["h"], axes.name], [seq[1]]),
            helper.make_node("Unsqueeze", [step["c"], axes.name], [seq[2]]),
            helper.make_node(
                "LSTM",
                [seq[0], inits["W"].name, inits["R"].name, inits["B_sum"].name, "", seq[1], seq[2]],
                seq[3:],
                name=f"{tag}.lstm",
                hidden_size=hidden,
            ),
            helper.make_node("Squeeze", [seq[4], axes.name], [step["h_out"]]),
            helper.make_node("Squeeze", [seq[5], axes.name], [step["c_out"]]),
        ]
        drop = {id(n) for n in step["nodes"]}
        keep = [n for n in model.graph.node if id(n) not in drop]
        del model.graph.node[:]
        model.graph.node.extend(keep + new)
        used = {i for n in model.graph.node for i in n.input}
        for name in (ki[0], kh[0], *(gh.input[2:3])):
            if name not in used:
                model.graph.initializer.remove(next(i for i in model.graph.initializer if i.name == name))
        g = _Graph(model.graph)
    if fused:
        _topo_sort(model.graph)
    return fused
