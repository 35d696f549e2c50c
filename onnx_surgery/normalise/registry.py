"""The registry of exporter normalisations and the facts they record.

A normalisation is a named pass over one graph that recognises how an exporter left it (torch's
legacy exporter, its dynamo exporter, tf2onnx). It never changes the model that is written: it
records facts that analysis reads (`Findings`), or adds to the analysis-side view of the graph
(`GraphIndex.add_weight`). Each pass returns one line per thing it found.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from ..graph import GraphIndex


@dataclass
class Findings:
    """What the passes found in one graph, for layer finding to read."""
    # node index -> layer id from the exporter's module scopes; outranks ids derived from names
    scoped_ids: dict[int, str] = field(default_factory=dict)
    # weight -> the module its name gives ('fc1.weight' -> 'fc1'); after scopes, before node names
    param_modules: dict[str, str] = field(default_factory=dict)
    # node index -> layer id the exporter's name of a fused node implies; used when names give none
    named_ids: dict[int, str] = field(default_factory=dict)
    # MatMul output -> output of the Reshape between that MatMul and its bias Add (a Tensordot)
    tensordot: dict[str, str] = field(default_factory=dict)
    # pass name -> what it found, one line each (passes that found nothing are absent)
    by_pass: dict[str, list[str]] = field(default_factory=dict)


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
