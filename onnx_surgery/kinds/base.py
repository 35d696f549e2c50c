"""What every layer kind states, the layer it finds, and the registry of kinds.

A layer is a node whose trainable tensors are initializers. For every tensor
(a *slot*) the layout names the role of each axis:

  in       input units (columns of a dense weight, input channels of a conv)
  out      the layer's output units; with `gates=G` the axis holds G blocks of H
  self     the layer's own units read back (columns of a recurrent weight R)
  dir      direction of a recurrent layer (1 or 2)
  vocab    rows of an embedding table (token ids, positional)
  k0, k1.. kernel taps (spatial): a kernel-size change copies the centred overlap
  none     an axis without units (size-1 broadcast axes, a baked batch dimension)

A kind is one `LayerKind` object registered by name (`register`); a `Layer`
keeps its kind's name (reports and JSON print it) and reaches the object
through `layer.kind_spec`. The defaults below are those of a kind that is
only copied: no identity start, nothing to check between old and new.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
import onnx

from ..graph import GraphIndex
from ..units import TU

ROLES = ("in", "out", "self", "dir", "vocab", "none")  # and k0, k1, ... for kernel taps


@dataclass(frozen=True)
class LayerAttrs:
    """A kind's typed attributes; every kind has the sizes, its subclass adds its own."""

    in_size: int | None = None
    out_size: int | None = None

    def __getitem__(self, key: str):
        # read access by key, kept for callers that indexed the former attrs dict
        if key not in {f.name for f in fields(self)}:
            raise KeyError(key)
        return getattr(self, key)


@dataclass
class Slot:
    name: str  # weight, bias, recurrence, scale, mean, var, initial_h, initial_c, peephole, table
    tensor: str  # initializer name; "" when the model has none (a dropped bias)
    roles: tuple[str, ...]
    gates: int = 1  # blocks on the 'out' axis
    shape: tuple[int, ...] = ()


@dataclass
class Layer:
    id: str
    kind: str  # the registered kind's name (kinds/__init__.py lists them)
    node: int  # index of the main node
    nodes: list[int]  # main node plus the Add of a MatMul's bias
    data_input: str  # tensor carrying the input units
    in_axis: int | None  # axis of data_input carrying units (None: embedding indices)
    out_tensors: list[tuple[str, int]]
    slots: dict[str, Slot]
    tied: bool = False  # output units are the input units (norms, depthwise conv)
    attrs: LayerAttrs = field(default_factory=LayerAttrs)
    out_units_override: list[str] | None = None
    # filled by propagation:
    in_ids: list[str] | None = None
    out_ids: list[str] | None = None
    identity: bool = False  # a new layer initialised as identity (its output units are its input units)
    units_key: str | None = None  # what its hidden unit ids are named after (its old partner's id); default: id

    @property
    def key(self) -> str:
        return self.units_key or self.id

    @property
    def in_size(self) -> int:
        return _size(self, "in", self.attrs.in_size)

    @property
    def out_size(self) -> int:
        return _size(self, "out", self.attrs.out_size)

    @property
    def kind_spec(self) -> LayerKind:
        return kind_of(self.kind)


def _size(layer: Layer, side: str, n: int | None) -> int:
    if n is None:  # every kind finds both sizes; int(None) raised this same TypeError before
        raise TypeError(f"layer {layer.id!r} ({layer.kind}) has no {side}put size")
    return int(n)


class LayerKind:
    """One layer kind: how it is found, and what the phases after finding ask of it."""

    name: str = ""
    ops: tuple[str, ...] = ()  # op types whose nodes `find` looks at
    slots: dict[str, tuple[str, ...]] = {}  # the slots it may hold -> the roles their axes may take ("k": taps)
    gates: int = 1  # blocks of units on the 'out' axis of its weights
    reads_indices: bool = False  # its input is indices, not units (an embedding)
    recurrent: bool = False  # reads its own units back (a 'self' axis)
    zero_in_residual: bool = False  # a new one writing into `x + f(x)` starts at zero
    new_starts_at_zero: str = ""  # non-empty: a new one always starts at zero, and why
    mixer: str = ""  # non-empty: it mixes its units (what to call it in a clone check)
    fallback: bool = False  # asked after every other kind, even one registered later (kinds/free.py)

    def find(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        """The layer node `k` is the main node of, or None."""
        raise NotImplementedError

    def identity_possible(self, layer: Layer) -> bool:
        """Can a new one be initialised so that it computes its input unchanged?"""
        return False

    def why_not_identity(self, layer: Layer) -> str:
        return f"a new {layer.kind} layer cannot start as an identity"

    def identity_init(self, layer: Layer, slot: str, roles: tuple[str, ...], out: np.ndarray) -> None:
        """Fill `out`, the new model's tensor of `slot`, with the values that make the layer an identity."""

    def pairable(self, old: Layer, new: Layer) -> bool:
        """Can pairing match these two layers of this kind at all?"""
        return True

    def incompatible(self, new: Layer, old: Layer) -> str | None:
        """Why the old layer's weights cannot be copied into the new one, or None."""
        return None

    def shape_change(self, new: Layer, old: Layer) -> tuple[str, str] | None:
        """(note, reason) for a change the copy handles only in part (a kernel size), or None."""
        return None

    def regroup(self, new: Layer, old: Layer, in_map: np.ndarray, out_map: np.ndarray) -> np.ndarray | str | None:
        """A layer whose weight reads its inputs in groups (a grouped conv): the map over the inputs of one
        group that serves every copied output (its 'in' axis then), or why there is none; None for the others."""
        return None

    def gain_for_tied(self, layer: Layer) -> bool:
        """Is it a per-unit gain that can take the 1/n share of units cloned into a tied projection?"""
        return False

    def index_rows(self, layer: Layer) -> int:
        """Rows its indices select (the vocabulary of an embedding); 0 for a kind that reads units."""
        return 0

    def units_before_bias(self, layer: Layer) -> bool:
        """Does the main node's output carry the units too (a MatMul whose bias is a separate Add)?"""
        return False

    def slot_input(self, layer: Layer, slot: str) -> int | None:
        """The main node's input that holds `slot`; None: the slot is added by an Add after the node."""
        raise NotImplementedError(f"a {self.name} layer cannot have its {slot} added")

    def created_values(self, layer: Layer, values: np.ndarray) -> np.ndarray:
        """A created slot's values (one per output unit and gate) in the layout the node reads."""
        return values

    def default_id(self, layer: Layer) -> str | None:
        """Its id where the node has none of its own; None: the usual defaults (ids.default_layer_id)."""
        return None

    def bind(self, layer: Layer, tu: TU | None) -> bool:
        """Given the units propagation brings to its input: is it a layer? A kind found by shapes alone
        says no where the units are not where it expects them, and the node's op rule runs instead."""
        return True


_REGISTRY: dict[str, LayerKind] = {}


def register(kind: LayerKind) -> LayerKind:
    """Add a kind; for an op several kinds look at, the one registered first is asked first."""
    if not kind.name or kind.name in _REGISTRY:
        raise ValueError(f"layer kind {kind.name!r} is unnamed or registered twice")
    _REGISTRY[kind.name] = kind
    return kind


def unregister(name: str) -> None:
    del _REGISTRY[name]


def kind_of(name: str) -> LayerKind:
    return _REGISTRY[name]


def all_kinds() -> list[LayerKind]:
    return list(_REGISTRY.values())


def kinds_for_op(op: str) -> list[LayerKind]:
    kinds = [k for k in _REGISTRY.values() if op in k.ops]
    return [k for k in kinds if not k.fallback] + [k for k in kinds if k.fallback]


# -- helpers the kinds' `find` share -------------------------------------------


def init_shape(gi: GraphIndex, name: str) -> list[int]:
    return [int(d) for d in gi.weights[name].dims]


def is_weight(gi: GraphIndex, name: str) -> bool:
    return bool(name) and name in gi.weights


def bias_roles(shape) -> tuple[str, ...]:
    if not shape:
        return ("out",)
    return tuple("none" for _ in shape[:-1]) + ("out",)
