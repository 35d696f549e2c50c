"""Embeddings: a Gather of rows of a 2-D table by indices computed at run time."""

from __future__ import annotations

from dataclasses import dataclass

import onnx

from ..graph import GraphIndex, attr
from .base import Layer, LayerAttrs, LayerKind, Slot, init_shape, is_weight


@dataclass(frozen=True)
class EmbeddingAttrs(LayerAttrs):
    vocab: int = 0


class Embedding(LayerKind):
    name = "embedding"
    ops = ("Gather",)
    slots = {"table": ("vocab", "out")}
    reads_indices = True  # rows are copied where both vocabularies have them; no input units

    def find(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        table, indices = node.input[0], node.input[1]
        if not is_weight(gi, table) or is_weight(gi, indices) or gi.is_const(indices):
            return None
        shape = init_shape(gi, table)
        if len(shape) != 2 or attr(node, "axis", 0) != 0:
            return None
        rank = len(gi.shape(indices) or [0])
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
