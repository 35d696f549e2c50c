"""Exporter normalisations: named passes that run on a graph before analysis (see registry.py).

One file per exporter; `ORDER` is the one order they run in. Later passes may read what earlier
ones added (the Identity aliases of torch's legacy exporter can read its Constant weights; the
dynamo exporter's names of fused nodes outrank tf2onnx's neighbour scopes).
"""

from __future__ import annotations

import onnx

from ..graph import Findings, GraphIndex
from . import strided, tf2onnx, torch_dynamo, torch_legacy, transposed  # noqa: F401  (they register their passes)
from .registry import PASSES, Normalisation, normalisation

ORDER = (
    "torch-legacy-constants",
    "torch-legacy-aliases",
    "torch-parameter-names",
    "torch-dynamo-scopes",
    "torch-dynamo-recurrent-names",
    "torch-dynamo-strided-views",
    "tf2onnx-fused-names",
    "tf2onnx-tensordot",
    "runtime-transposed-weights",
)
assert set(ORDER) == set(PASSES), "every registered normalisation has a place in ORDER"


def normalise(graph: GraphIndex | onnx.ModelProto) -> Findings:
    """Run every pass in ORDER on the graph (a ModelProto is indexed first) and return what they found
    (also kept as the index's `found`, where layer finding reads it)."""
    gi = graph if isinstance(graph, GraphIndex) else GraphIndex(graph)
    found = gi.found = Findings()
    for name in ORDER:
        lines = PASSES[name].run(gi, found)
        if lines:
            found.by_pass[name] = lines
    return found


__all__ = ["ORDER", "PASSES", "Findings", "Normalisation", "normalisation", "normalise"]
