"""The op registry: for each op type, how unit ids flow through it (its rule), how the axes of a
graph input flow through it (its axis rule, for input-axis inference), and what it is (its
properties). Analysis, clone, pairing and planning ask `props` and `ops_with` instead of keeping
op lists of their own.

Import `onnx_surgery.rules`, not this module: the rule families register themselves on import."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Any, Protocol, overload

from ..graph import GraphIndex
from ..shapes import RuntimeShapes
from ..units import TU, UnitTable


class Walk(Protocol):
    """What a rule sees of the propagation running it (propagate.Propagation)."""

    gi: GraphIndex
    table: UnitTable
    units: dict[str, TU | None]
    mixers: list[tuple[str, list[str]]]  # (where, ids) of ops that mix all units of an axis
    notes: list[str]
    head_dims: dict[str, int]
    shapes: RuntimeShapes

    def rename(self, names: dict[str, str] | None) -> None: ...
    @overload
    def rank(self, name: str, fallback: int) -> int: ...
    @overload
    def rank(self, name: str, fallback: None = None) -> int | None: ...
    def new_ids(self, prefix: str, n: int) -> list[str]: ...


# (propagation, node index, node, the units of its inputs) -> the units of its outputs
Rule = Callable[[Walk, int, Any, list], list]
# (graph, node index, node, for each input: axis of it -> axis of the graph input, or None)
#   -> (the input followed, the output's map) or None when the axes are lost
AxisRule = Callable[[GraphIndex, int, Any, list], "tuple[int, list] | None"]


@dataclass(frozen=True)
class OpProps:
    """What an op is, as the phases after propagation need to know it. Each property is declared on
    the ops that have it where their rule is registered; an op declares only what some phase asks."""

    grid: bool = False  # its rule also follows units spread over several axes (attention heads)
    passes_axis: bool = False  # unary, position by position: input 0's axes are the output's
    shape_only: bool = False  # moves values without changing them (a reshape through to a residual Add)
    permutes: bool = False  # reorders axes (a shape-only op that is not position by position)
    arithmetic: bool = False  # + - * /: with a constant of no higher rank it keeps the axes of x (x / 255)
    sums: bool = False  # adds its operands: with two computed ones, a residual `x + f(x)`
    even_mixer: bool = False  # over the unit axis, unchanged when every unit has the same number of copies
    activation: bool = False  # may be a layer's own activation (the no-op ones included)
    no_op: bool = False  # computes its input unchanged at inference
    nonnegative: bool = False  # its output is never negative
    keeps_sign: bool = False  # a non-negative input gives a non-negative output
    reads_shape: bool = False  # reads only its input's shape, none of its values
    from_shape: bool = False  # builds a new tensor from a shape (its input's, or a shape tensor)


PROPERTIES = tuple(f.name for f in fields(OpProps))
NONE = OpProps()

RULES: dict[str, Rule] = {}
AXIS_RULES: dict[str, AxisRule] = {}
PROPS: dict[str, OpProps] = {}


def declare(*op_types: str, **properties: bool) -> None:
    """Give ops properties (added to any they already have)."""
    unknown = set(properties) - set(PROPERTIES)
    if unknown:
        raise TypeError(f"unknown op properties {sorted(unknown)}; known: {list(PROPERTIES)}")
    for op in op_types:
        PROPS[op] = replace(PROPS.get(op, NONE), **properties)


def rule(*op_types: str, axes: AxisRule | None = None, **properties: bool) -> Callable[[Rule], Rule]:
    """Register `fn` as the unit rule of `op_types`, with their axis rule and properties. One rule
    per op: a second registration of an op is a mistake, not an override."""

    def register(fn: Rule) -> Rule:
        for op in op_types:
            if op in RULES:
                raise ValueError(f"op {op!r} has a rule already ({RULES[op].__name__})")
            RULES[op] = fn
            if axes is not None:
                AXIS_RULES[op] = axes
        declare(*op_types, **properties)
        return fn

    return register


def props(op_type: str) -> OpProps:
    return PROPS.get(op_type, NONE)


def ops_with(*properties: str, without: tuple[str, ...] = ()) -> frozenset[str]:
    """The op types that have every property in `properties` and none in `without`."""
    for name in properties + without:
        if name not in PROPERTIES:
            raise ValueError(f"unknown op property {name!r}; known: {list(PROPERTIES)}")
    return frozenset(
        op
        for op, p in PROPS.items()
        if all(getattr(p, n) for n in properties) and not any(getattr(p, n) for n in without)
    )


def covered_ops() -> list[str]:
    """The op types that have a unit rule: the ops unit ids flow through.

    Returns:
        The op types, sorted.

    Examples:
        >>> "Relu" in onnx_surgery.covered_ops()
        True
    """
    return sorted(RULES)


def same_axes(gi: GraphIndex, k: int, node: Any, ins: list) -> tuple[int, list] | None:
    """The axis rule of a `passes_axis` op: input 0's map, when input 0 is what is followed."""
    return (0, ins[0]) if ins and ins[0] is not None else None
