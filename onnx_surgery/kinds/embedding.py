"""Embeddings: a Gather of rows of a 2-D table by indices computed at run time, or by a constant
list of distinct positions (a position table under static shapes: `wpe(arange(T))` folded to
Gather(wpe, [0..T-1]), or GatherND over [[0], [1], ...])."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx

from ..graph import FLOAT_TYPES, GraphIndex, attr
from .base import Layer, LayerAttrs, LayerKind, Slot, init_shape, is_weight


@dataclass(frozen=True)
class EmbeddingAttrs(LayerAttrs):
    vocab: int = 0


class Embedding(LayerKind):
    name = "embedding"
    ops = ("Gather", "GatherND")
    slots = {"table": ("vocab", "out")}
    reads_indices = True  # rows are copied where both vocabularies have them; no input units

    def find(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        if len(node.input) < 2:
            return None
        table, indices = node.input[0], node.input[1]
        if not is_weight(gi, table) or (gi.is_const(indices) and not positions(gi, node)):
            return None
        shape = init_shape(gi, table)
        if len(shape) != 2 or attr(node, "axis", 0) != 0:
            return None
        # GatherND over [..., 1] row numbers reads rows like Gather (Whisper's decoder positions, computed
        # from the sequence length under dynamo)
        if node.op_type == "GatherND" and (attr(node, "batch_dims", 0) != 0 or (gi.shape(indices) or [None])[-1] != 1):
            return None
        rank = len(gi.shape(indices) or [0]) - (node.op_type == "GatherND")  # GatherND's last index axis: 1
        slots = {"table": Slot("table", table, ("vocab", "out"), shape=tuple(shape))}
        return Layer(
            "",
            self.name,
            k,
            [k],
            indices,
            None,
            [(node.output[0], rank)],
            slots,
            attrs=EmbeddingAttrs(shape[0], shape[1], shape[0]),
        )

    def index_rows(self, layer: Layer) -> int:
        assert isinstance(layer.attrs, EmbeddingAttrs)
        return layer.attrs.vocab


def positions(gi: GraphIndex, node: onnx.NodeProto) -> bool:
    """Does the node read a float table's rows through a constant list of distinct row numbers?
    (A gather that repeats rows, like a relative position bias, is left to the op rules.)"""
    table = gi.inits.get(node.input[0])
    idx = gi.const(node.input[1])
    if table is None or table.data_type not in FLOAT_TYPES or idx is None or not np.issubdtype(idx.dtype, np.integer):
        return False
    if node.op_type == "GatherND":
        if idx.ndim < 1 or idx.shape[-1] != 1:
            return False
        idx = idx[..., 0]
    flat = np.ravel(idx)
    rows = int(table.dims[0]) if table.dims else 0
    return (
        idx.ndim <= 2
        and flat.size > 1
        and len(np.unique(flat)) == flat.size
        and bool((flat >= 0).all() and (flat < rows).all())
    )
