"""The registry of exporter normalisations and the facts they record.

A normalisation is a named pass over one graph that recognises how an exporter left it (torch's
legacy exporter, its dynamo exporter, tf2onnx). It never changes the model that is written: it
records facts that layer finding reads (`graph.Findings`, kept as `GraphIndex.found`), or adds to
the analysis-side view of the graph (`GraphIndex.add_weight`). Each pass returns one line per
thing it found.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from ..graph import Findings, GraphIndex

Pass = Callable[[GraphIndex, Findings], list[str]]


@dataclass(frozen=True)
class Normalisation:
    name: str
    run: Pass

    @property
    def doc(self) -> str:
        return (self.run.__doc__ or "").strip()


PASSES: dict[str, Normalisation] = {}


def normalisation(name: str) -> Callable[[Pass], Pass]:
    """Register a pass under `name` (its place in the order is `normalise.ORDER`)."""

    def register(fn: Pass) -> Pass:
        if name in PASSES:
            raise ValueError(f"normalisation {name!r} is registered twice")
        PASSES[name] = Normalisation(name, fn)
        return fn

    return register
