"""torch.onnx.export(..., dynamo=False): weights outside the initializers, modules in weight names.

With constant folding off the legacy exporter keeps trainable tensors (BatchNorm statistics) in
float Constant nodes, and it stores equal tensors once and reads the copies through Identity nodes
(`onnx::LSTM_133 = Identity(lstm.weight_ih_l0)`). Both become weights of the analysis view; the
written model keeps its nodes as they are. Its initializers keep the parameters' names, which are
often the only trace of the module (the dynamo exporter keeps them too, beside its module scopes).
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
        if node.op_type != "Identity" or not node.input:
            continue
        if node.input[0] in gi.weights and node.output[0] not in gi.weights:
            gi.add_weight(node.output[0], gi.weights[node.input[0]], alias_of=node.input[0])
            lines.append(f"{node.output[0]!r} reads weight {node.input[0]!r}")
    return lines


PARAMETER_SUFFIXES = (".weight", ".weight_ih_l0", ".in_proj_weight")


@normalisation("torch-parameter-names")
def parameter_names(gi: GraphIndex, found: Findings) -> list[str]:
    """A weight named after a module's parameter ('fc1.weight', 'lstm.weight_ih_l0') names the module."""
    lines = []
    for name in gi.weights:
        for suffix in PARAMETER_SUFFIXES:
            if name.endswith(suffix) and len(name) > len(suffix):
                found.param_modules[name] = name[: -len(suffix)]
                lines.append(f"weight {name!r} belongs to module {found.param_modules[name]!r}")
                break
    return lines
