"""torch.onnx.export(..., dynamo=True): layer ids from module scopes and from call names.

The dynamo exporter writes each node's module scopes in its metadata, and it names a fused
recurrent node after the call it came from ('node_lstm__2').
"""

from __future__ import annotations

import ast
import re

from ..graph import GraphIndex
from .registry import Findings, normalisation

TORCH_SCOPES = "pkg.torch.onnx.name_scopes"
RECURRENT_OPS = ("LSTM", "GRU", "RNN")
_CALL = re.compile(r"^node_([A-Za-z_][A-Za-z0-9_]*?)__\d+$")
# the exporter's usual entry, a list of plain quoted names: read without ast (every node has one)
_PLAIN_LIST = re.compile(r"^\[\s*(?:'[^'\\]*'\s*(?:,\s*'[^'\\]*'\s*)*)?\]$")
_PLAIN_NAME = re.compile(r"'([^'\\]*)'")


def scope_of(text: str) -> str | None:
    """The module a node belongs to, from its name-scopes entry: "['', 'head', 'head.0', 'linear_1']"
    -> 'head.0' (the last entry names the call, the one before it the module)."""
    if _PLAIN_LIST.match(text):
        scopes = _PLAIN_NAME.findall(text)
    else:
        try:
            scopes = ast.literal_eval(text)
        except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
            return None
    if not isinstance(scopes, (list, tuple)) or not all(isinstance(s, str) for s in scopes):
        return None  # not the exporter's list of module names: ignore it
    scopes = [s for s in scopes if s]
    if len(scopes) >= 2:
        return scopes[-2]
    return scopes[0] if scopes else None


@normalisation("torch-dynamo-scopes")
def module_scopes(gi: GraphIndex, found: Findings) -> list[str]:
    """A node's module scope is its default layer id, ahead of any id read from names."""
    lines = []
    for k, node in enumerate(gi.graph.node):
        texts = [p.value for p in node.metadata_props if p.key == TORCH_SCOPES]
        text = texts[-1] if texts else None  # (the last entry wins, as in ids.props)
        scope = scope_of(text) if text is not None else None
        if scope:
            found.scoped_ids[k] = scope
            lines.append(f"{gi.node_label(k)} is in module {scope!r}")
    return lines


@normalisation("torch-dynamo-recurrent-names")
def recurrent_call_names(gi: GraphIndex, found: Findings) -> list[str]:
    """'node_lstm__2' -> 'lstm'. Without the name scopes (dropped when the exporter converts to an older
    opset) the call's name is the module's nearest trace; the '__2' would change with the decomposition."""
    lines = []
    for k, node in enumerate(gi.graph.node):
        call = _CALL.match(node.name) if node.op_type in RECURRENT_OPS else None
        if call:
            found.named_ids.setdefault(k, call.group(1))
            lines.append(f"{gi.node_label(k)} comes from the call {call.group(1)!r}")
    return lines
