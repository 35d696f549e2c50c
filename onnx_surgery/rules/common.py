"""Small helpers the rule families share."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import SurgeryError
from ..graph import attr
from ..units import TU
from .registry import Walk


def prod(dims) -> int | None:
    """The product of `dims`, or None when one is not a known integer."""
    n = 1
    for d in dims:
        if not isinstance(d, int):
            return None
        n *= d
    return n


def int_list(p: Walk, node: Any, input_index: int, attr_name: str) -> list[int] | None:
    """Integers given as a constant input (newer opsets) or as an attribute (older ones)."""
    if len(node.input) > input_index and node.input[input_index]:
        v = p.gi.const(node.input[input_index])
        if v is not None and not np.issubdtype(
            np.asarray(v).dtype, np.integer
        ):  # (the checker leaves input types alone)
            raise SurgeryError(
                f"{p.gi.where}: {node.op_type} {node.name!r}: its input {node.input[input_index]!r} "
                f"({attr_name}) holds {np.asarray(v).dtype} values; {node.op_type} takes integers there"
            )
        return None if v is None else [int(x) for x in np.asarray(v).ravel()]
    v = attr(node, attr_name)
    return None if v is None else [int(x) for x in v]


def aligned(tu: TU, rank: int) -> int:
    """The unit axis of `tu` once broadcast to `rank` (axes are added in front)."""
    return tu.axis + (rank - tu.rank)


def no_rule(p: Walk, k: int, node: Any, ins: list) -> SurgeryError:
    """The refusal of an op that reads units and has no rule (or a rule that does not cover this use)."""
    carried = next(i for i, t in zip(node.input, ins) if t)
    return SurgeryError(
        f"{p.gi.where}: {p.gi.node_label(k)} ({node.op_type}) reads unit-carrying tensor {carried!r} "
        "and onnx-surgery has no rule for this op; see 'Layers and ops' in docs/concepts.md"
    )
