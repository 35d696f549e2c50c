"""torch.onnx.export(..., dynamo=False): weights outside the initializers.

With constant folding off the legacy exporter keeps trainable tensors (BatchNorm statistics) in
float Constant nodes, and it stores equal tensors once and reads the copies through Identity nodes
(`onnx::LSTM_133 = Identity(lstm.weight_ih_l0)`). Both become weights of the analysis view; the
written model keeps its nodes as they are.
"""
from __future__ import annotations

from ..graph import FLOAT_TYPES, GraphIndex
from .registry import Findings, normalisation


@normalisation("torch-legacy-constants")
def constant_weights(gi: GraphIndex, found: Findings) -> list[str]:
    """Float Constant nodes of rank 1 or more hold trainable tensors."""
    lines = []
    for name, t in gi.constants.items():
        if name not in gi.inits and t.data_type in FLOAT_TYPES and len(t.dims) >= 1:
            gi.add_weight(name, t)
            lines.append(f"Constant {name!r} is a weight")
    return lines


@normalisation("torch-legacy-aliases")
def identity_aliases(gi: GraphIndex, found: Findings) -> list[str]:
    """An Identity that reads a weight is another name for it (its alias, in stored node order)."""
    lines = []
    for node in gi.graph.node:
        if node.op_type == "Identity" and node.input and node.input[0] in gi.weights and node.output[0] not in gi.weights:
            gi.add_weight(node.output[0], gi.weights[node.input[0]], alias_of=node.input[0])
            lines.append(f"{node.output[0]!r} reads weight {node.input[0]!r}")
    return lines
