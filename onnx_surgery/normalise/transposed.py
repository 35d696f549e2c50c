"""A weight transposed at run time: Transpose(W) read by a MatMul as its weight.

onnxscript's optimizer (torch's dynamo exporter) folds constants only up to 8,192 elements, so a
tied head `logits = h @ wte.T` at any real vocabulary keeps its Transpose of the embedding table as
a runtime op; an ONNX graph written by hand may do the same. The MatMul is a dense layer whose
weight is W read as [out, in] (Gemm's transB).
"""

from __future__ import annotations

from ..graph import GraphIndex, attr
from .registry import Findings, normalisation


@normalisation("runtime-transposed-weights")
def transposed_weights(gi: GraphIndex, found: Findings) -> list[str]:
    """A Transpose that swaps the two axes of a 2-D weight and feeds only MatMuls' second input."""
    lines = []
    for k, node in enumerate(gi.graph.node):
        if node.op_type != "Transpose" or not node.input or node.input[0] not in gi.weights:
            continue
        if len(gi.weights[node.input[0]].dims) != 2 or list(attr(node, "perm", [1, 0])) != [1, 0]:
            continue
        out = node.output[0]
        users = [gi.node(j) for j in gi.consumers.get(out, [])]
        if users and all(u.op_type == "MatMul" and len(u.input) == 2 and u.input[1] == out for u in users):
            found.transposed[out] = node.input[0]
            lines.append(f"{gi.node_label(k)} transposes weight {node.input[0]!r} for a MatMul")
    return lines
