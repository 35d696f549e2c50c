"""The op rules: how unit ids flow through each op type, and what each op is.

`registry` holds the registry and its queries; the families register their rules on import:
elementwise (unary and broadcasting ops), shape_ops (transpose, concat, split, slice, gather,
expand, pad), reshape (reshape, flatten, squeeze), reductions (reductions, norms, softmax, global
pools), attention (MatMul of computed operands, Attention, Hugging Face patterns), einsum (an
Einsum that is a batched matrix product). The walk over
the graph that runs them is `onnx_surgery.propagate`."""

from __future__ import annotations

from . import attention, einsum, elementwise, reductions, reshape, shape_ops  # noqa: F401  (they register their rules)
from .common import no_rule
from .registry import (
    AXIS_RULES,
    RULES,
    OpProps,
    covered_ops,
    ops_with,
    props,
    rule,
    same_axes,
)

__all__ = ["AXIS_RULES", "RULES", "OpProps", "covered_ops", "no_rule", "ops_with", "props", "rule", "same_axes"]
