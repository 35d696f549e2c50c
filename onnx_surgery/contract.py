"""The annotation contract: the metadata keys users, converters and the core agree on.

Everything the tool reads from a model besides its graph and weights is one of these
``metadata_props`` entries (DESIGN.md, "Terms and the annotation contract"):

- layer id:   ``node.metadata_props["onnx_surgery.layer_id"]``.  Old and new layers with the
              same id are paired.  Where absent, a default is derived from what the exporter
              left (see ``ids.py``).  With ``"onnx_surgery.layer_id_from" = "name"`` the id is
              the framework's own layer name, copied by a converter: evidence for pairing by
              name, not an id a user chose (see ``pairing.py``).
- unit ids:   ``model.metadata_props["onnx_surgery.units.<tensor>"]``: a JSON list of strings,
              one id per position along the feature axis of a graph input or output.  Where
              absent: positional, ``"0"``, ``"1"``, ... (appending at the end needs no annotation).
- unit axis:  ``model.metadata_props["onnx_surgery.axis.<tensor>"]``: an integer, the feature
              axis of a graph input when the one inferred from the graph is not the one meant.
- out units:  ``node.metadata_props["onnx_surgery.out_units"]``: a JSON list of strings, a
              layer's own output unit ids (else unit k of a paired layer stays unit k).
- rename:     ``model.metadata_props["onnx_surgery.rename.<new name>"] = <old name>``: a graph
              input or output that was renamed between the two models.
- param map:  ``model.metadata_props["onnx_surgery.param_map"]``: written by the converters,
              how each framework tensor became an initializer, so that weights can be loaded
              back (the schema below).

The parameter map
-----------------
A JSON object::

    {"format": 1, "framework": "torch", "exporter": "dynamo",
     "params": [ENTRY, ...]}

with one ENTRY per framework tensor (torch parameter or float buffer, Keras variable)::

    {"param": "fc1.weight",          # torch state_dict key / Keras variable path
     "kind": "parameter",            # "parameter" | "buffer" | "variable"
     "module": "fc1",                # owning module / layer
     "layer": "fc1",                 # onnx_surgery.layer_id of the node using it
     "shape": [8, 4],                # framework shape at export time
     "initializer": "onnx::MatMul_106",   # null when the exporter dropped it
     "copies": [],                   # further initializers holding the same data
     "transposed_copies": [],        # (optional) initializers holding its transpose (a tied
                                     # weight read transposed, folded by the exporter)
     "transform": "transpose"}       # how the framework tensor became the initializer

Transforms:

``identity``
    initializer == tensor.
``transpose``
    initializer == tensor.T (a 2-D weight read by MatMul).
``reshape``
    initializer == tensor reshaped (C order) to the initializer's shape; read back to the
    entry's ``shape`` (Keras MultiHeadAttention kernels [d, heads, head_dim] -> [d, heads*head_dim]).
``permute`` (+ ``perm``, optional ``expand``)
    initializer == tensor.transpose(perm) (Keras Conv kernels HWIO -> OIHW); with
    ``expand`` the tensor first gets a size-1 axis there (a Keras Conv1D kernel
    [W, I, O] that tf2onnx runs as a 2-D conv: [O, I, 1, W]).
``depthwise`` (+ ``perm``)
    Keras DepthwiseConv kernel [*K, I, M] -> ONNX [I*M, 1, *K].
``rnn`` (+ ``op``, ``slot``, ``direction``, ``gates``, ``gate_perm``, ``layout``)
    one slice of an ONNX LSTM/GRU/RNN input.  ``slot`` "W"/"R": the tensor is
    ``W[direction]``/``R[direction]`` after reordering its gate blocks
    (ONNX block j = framework block ``gate_perm[j]``) and, for layout
    ``in_out`` (Keras kernels [I, G*H]), a transpose.  "Wb"/"Rb": the first /
    second half of ``B[direction]`` (torch ``bias_ih`` / ``bias_hh``).
    "B_sum": a single framework bias written as Wb with Rb = 0; read back as
    Wb + Rb (Keras LSTM, Keras GRU with reset_after=False).  "B_rows": a
    framework bias [2, G*H] whose rows are Wb and Rb (Keras GRU reset_after).

This module holds names only (standard library, no logic beyond building a key), so that
anything, the core, a converter, a benchmark, can import it.
"""

from __future__ import annotations

LAYER_ID = "onnx_surgery.layer_id"
LAYER_ID_FROM = "onnx_surgery.layer_id_from"
# the value of LAYER_ID_FROM when a converter copied the framework's layer name
FROM_NAME = "name"
OUT_UNITS = "onnx_surgery.out_units"
UNITS_PREFIX = "onnx_surgery.units."
AXIS_PREFIX = "onnx_surgery.axis."
RENAME_PREFIX = "onnx_surgery.rename."

PARAM_MAP_KEY = "onnx_surgery.param_map"
PARAM_MAP_FORMAT = 1
PARAM_KINDS = ("parameter", "buffer", "variable")
PARAM_TRANSFORMS = ("identity", "transpose", "reshape", "permute", "depthwise", "rnn")
# the fields every ENTRY has ("transposed_copies" and each transform's own fields are optional)
PARAM_ENTRY_FIELDS = ("param", "kind", "module", "layer", "shape", "initializer", "copies", "transform")


def units_key(tensor: str) -> str:
    """The model metadata key holding the unit ids of graph input or output ``tensor``."""
    return UNITS_PREFIX + tensor


def axis_key(tensor: str) -> str:
    """The model metadata key holding the unit axis of graph input ``tensor``."""
    return AXIS_PREFIX + tensor


def rename_key(new_name: str) -> str:
    """The model metadata key naming the old graph input or output that ``new_name`` was."""
    return RENAME_PREFIX + new_name
