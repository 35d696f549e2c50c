"""The initializers no layer holds: the plan writes the new model's own values there, so each one
that differs from the old model's and reaches a shared output is a reason the old function may not
survive (issue 21: the planner never expects preservation while it keeps a new value there).

Exporters fold many constants (an attention scale, a mask, a rotary table): those are the same in
both models where the change does not touch them, and an equal constant in the old model (by name,
else by value) clears them. What is left is a trained tensor no layer kind recognised, or a constant
the change altered; either way the new model's value is what the result computes with.
"""

from __future__ import annotations

import numpy as np

from .analyse import ModelView
from .graph import FLOAT_TYPES, GraphIndex
from .rules import ops_with

READS_SHAPE = ops_with("reads_shape")


def held(view: ModelView) -> set[str]:
    """The initializers a layer's slot holds (under any alias the normalisations gave them)."""
    gi = view.gi
    return {gi.weight_alias.get(s.tensor, s.tensor) for layer in view.layers for s in layer.slots.values() if s.tensor}


def free_initializers(view: ModelView) -> list[str]:
    """Float initializers no layer holds, in the graph's order."""
    taken = held(view)
    return [t.name for t in view.model.graph.initializer if t.data_type in FLOAT_TYPES and t.name not in taken]


def reaching(gi: GraphIndex, outputs: set[str]) -> set[str]:
    """Every tensor whose values flow into one of `outputs` (not through an op that reads only shapes):
    one walk back from the outputs."""
    todo, seen = list(outputs), set(outputs)
    while todo:
        k = gi.producer.get(todo.pop())
        if k is None:
            continue
        node = gi.node(k)
        if node.op_type in READS_SHAPE:
            continue
        for i in node.input:
            if i and i not in seen:
                seen.add(i)
                todo.append(i)
    return seen


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and bool(np.array_equal(a, b, equal_nan=True))


def kept_values(old: ModelView, new: ModelView) -> list[str]:
    """One plan reason per initializer of the new model that no layer holds, that has no equal in the
    old model and whose values reach an output both models have."""
    shared = {p.name for p in new.outputs.values() if p.canonical in old.outputs}
    old_free = free_initializers(old)
    by_shape: dict[tuple, list[str]] = {}
    for name in old_free:
        by_shape.setdefault(tuple(old.gi.inits[name].dims), []).append(name)
    reasons = []
    reach = reaching(new.gi, shared)
    for name in free_initializers(new):
        if name not in reach:
            continue
        dims = tuple(new.gi.inits[name].dims)
        candidates = by_shape.get(dims, [])
        if name in candidates:
            candidates = [name] + [c for c in candidates if c != name]
        values = new.gi.array(name)
        if any(_same(values, old.gi.array(c)) for c in candidates[:8]):
            continue
        what = "differs from the old model's" if name in old.gi.inits else "has no equal in the old model"
        reasons.append(
            f"initializer {name!r} {list(dims)} is in no layer and {what}: it keeps the new model's values, "
            "which reach the shared outputs"
        )
    return reasons
