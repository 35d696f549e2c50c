"""tf2onnx (Keras): fused nodes named without a scope, and Tensordot's MatMul-Reshape-Add."""

from __future__ import annotations

from ..graph import GraphIndex
from ..ids import scope_from_name
from .registry import Findings, normalisation


@normalisation("tf2onnx-fused-names")
def neighbour_scopes(gi: GraphIndex, found: Findings) -> list[str]:
    """A node whose name has no scope ('LSTM__72', a fused LSTM) takes the Keras layer of a neighbour
    ('sequential/lstm/transpose'): the producer of its first input, then the readers of its first output."""
    lines = []
    for k, node in enumerate(gi.graph.node):
        if k in found.named_ids or scope_from_name(node.name):
            continue
        neighbours = [gi.node(gi.producer[t]).name for t in node.input[:1] if t in gi.producer]
        for t in node.output[:1]:
            neighbours += [gi.node(j).name for j in gi.consumers.get(t, ())]
        scope = next((s for s in map(scope_from_name, neighbours) if s), None)
        if scope:
            found.named_ids[k] = scope
            lines.append(f"{gi.node_label(k)} takes the scope {scope!r} of a neighbour")
    return lines


@normalisation("tf2onnx-tensordot")
def tensordot(gi: GraphIndex, found: Findings) -> list[str]:
    """A Keras Dense on a 3-D input: MatMul on [N*T, in], a Reshape back to [N, T, out], then the bias
    Add. The bias belongs to the MatMul's layer; the Reshape keeps the output axis last."""
    lines = []
    for node in gi.graph.node:
        if node.op_type != "MatMul" or not node.output:
            continue
        users = gi.consumers.get(node.output[0], [])
        if len(users) != 1:
            continue
        reshape = gi.node(users[0])
        if reshape.op_type != "Reshape" or reshape.input[0] != node.output[0]:
            continue
        after = gi.consumers.get(reshape.output[0], [])
        if len(after) == 1 and gi.node(after[0]).op_type == "Add":
            found.tensordot[node.output[0]] = reshape.output[0]
            lines.append(f"MatMul {node.name!r} reaches its bias Add through Reshape {reshape.name!r}")
    return lines
