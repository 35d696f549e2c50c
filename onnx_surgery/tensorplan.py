"""Index maps per axis: where each position of a new tensor comes from in the old one.

A map is an int64 array over the positions of one axis of the new tensor: the old position it
copies, or -1 (uncovered: filled as the tensor's plan says). Planning builds them; apply, the
optimiser-state remap and perturb only read them."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import Field, dataclass, fields, is_dataclass
from typing import Any, TypeVar

import numpy as np

# slots whose uncovered input columns (and kernel taps) `preserve` zeroes, so new inputs have no influence
WEIGHT_SLOTS = ("weight", "recurrence", "table")


def centred_map(new: int, old: int) -> np.ndarray:
    """A kernel axis: the old taps centred in the new ones (3 -> 5 puts them at 1..3)."""
    off = (new - old) // 2
    m = np.arange(new, dtype=np.int64) - off
    m[(m < 0) | (m >= old)] = -1
    return m


def overlap_map(new: int, old: int) -> np.ndarray:
    """An axis without unit ids (a vocabulary, a size-only axis): the first min(new, old) positions."""
    m = np.arange(new, dtype=np.int64)
    m[m >= old] = -1
    return m


def gated(base: np.ndarray, gates: int, old_h: int) -> np.ndarray:
    """Repeat a per-unit map for each gate block of an axis holding `gates` blocks."""
    if gates == 1:
        return base
    return np.concatenate([np.where(base >= 0, base + g * old_h, -1) for g in range(gates)])


def core_axes(roles: Sequence[str], shape: Sequence[int]) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """Roles and shape without size-1 'none' axes (a bias stored as [M] or [1, M] is the same tensor)."""
    keep = [i for i, r in enumerate(roles) if not (r == "none" and shape[i] == 1)]
    return tuple(roles[i] for i in keep), tuple(int(shape[i]) for i in keep)


def axis_map(
    role: str, new_n: int, old_n: int, in_map: np.ndarray | None, out_map: np.ndarray | None, gates: int
) -> np.ndarray | None:
    """The map of one axis by its role, from the layer's unit maps; None when it cannot be mapped
    (a recurrent layer's direction axis whose size changed)."""
    if role in ("in", "vocab"):
        return in_map
    if role == "out":
        return None if out_map is None else gated(out_map, gates, old_n // gates)
    if role == "self":
        return out_map
    if role == "dir":
        return np.arange(new_n) if new_n == old_n else None
    if role.startswith("k"):
        return centred_map(new_n, old_n)
    return overlap_map(new_n, old_n)  # none


# the slots whose values --init clone divides by the number of copies, per axis role
SHARED_SLOTS = {"in": WEIGHT_SLOTS, "self": WEIGHT_SLOTS, "out": ("scale", "bias")}


def frozen(a: Any) -> np.ndarray:
    """A read-only copy: a plan's arrays are values, not buffers a later phase may edit."""
    out = np.array(a)
    out.flags.writeable = False
    return out


def maybe_frozen(a: Any) -> np.ndarray | None:
    return None if a is None else frozen(a)


@dataclass(frozen=True, eq=False)
class Fill:
    """What fills positions of one axis that the map leaves uncovered, and why."""

    axis: int  # core axis of the new tensor
    value: str  # zero | mean (of the old units the axis copies)
    positions: np.ndarray | None  # None: every position whose map is -1
    why: str


@dataclass(frozen=True, eq=False)
class Share:
    """--init clone: per position of one axis, its number of copies."""

    axis: int  # core axis of the new tensor
    divisors: np.ndarray
    divide: bool  # this tensor's values are divided by them (they read cloned units)


@dataclass(frozen=True, eq=False)
class TensorPlan:
    """Where every position of one use of a new initializer comes from (a tensor tied between
    layers has one per use: apply checks that they agree)."""

    name: str  # the new tensor; "" for one apply creates (an exporter dropped it)
    layer: str  # layer id
    slot: str  # weight, bias, recurrence, ...
    source: str | None  # the old tensor it copies from; None: nothing is copied
    roles: tuple[str, ...]  # axis roles of the new tensor, every axis
    old_roles: tuple[str, ...]  # of the old tensor (as the slot declares them)
    gates: int  # blocks on the out axis
    shape: tuple[int, ...] | None  # the new tensor's shape; None: not a weight of the graph
    old_shape: tuple[int, ...] | None
    maps: tuple[np.ndarray | None, ...] | None  # per core axis (core_axes): old position or -1
    init: str  # copy | zero | identity | own (the new model's initialisation)
    why: str
    fills: tuple[Fill, ...] = ()  # uncovered positions not listed keep the new model's values
    share: tuple[Share, ...] = ()
    noisy: np.ndarray | None = None  # --init clone --noise: positions along the out axis that get noise
    create: bool = False

    def complete(self) -> bool:
        """Every core axis has a map of the right length (the old tensor can be moved in whole)."""
        if self.maps is None or self.shape is None:
            return False
        n = core_axes(self.roles, self.shape)[1]
        return len(self.maps) == len(n) and all(m is not None and len(m) == k for m, k in zip(self.maps, n))

    def to_dict(self) -> dict:
        return to_value(self)

    @classmethod
    def from_dict(cls, d: dict) -> TensorPlan:
        return from_value(
            cls,
            d,
            maps=lambda ms: None if ms is None else tuple(int_array(m) for m in ms),
            fills=lambda fs: tuple(from_value(Fill, f, positions=int_array) for f in fs),
            share=lambda ss: tuple(from_value(Share, s, divisors=int_array) for s in ss),
            noisy=int_array,
        )


T = TypeVar("T")


def json_key(f: Field) -> str:
    """The key of a dataclass field in JSON: its name, or the one its metadata gives (`key`)."""
    return f.metadata.get("key", f.name)


def to_value(obj: Any) -> Any:
    """A plan's part as JSON values: a dataclass as a dict of its fields in their order (json_key),
    an index map (or any sequence) as a list, a mapping as a dict."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return {json_key(f): to_value(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, np.ndarray):
        return [int(x) for x in obj]
    if isinstance(obj, (tuple, list)):
        return [to_value(x) for x in obj]
    if isinstance(obj, Mapping):
        return {k: to_value(v) for k, v in obj.items()}
    return int(obj) if isinstance(obj, np.integer) else obj


def from_value(cls: type[T], d: Mapping[str, Any], **decode: Callable[[Any], Any]) -> T:
    """The dataclass `cls` from to_value's dict: each field through its decoder in `decode`, else a
    list as a tuple (the plan's sequences are tuples) and any other value as it is."""
    values = {}
    for f in fields(cls):  # type: ignore[arg-type]  # cls is a dataclass by contract
        v = d[json_key(f)]
        values[f.name] = decode[f.name](v) if f.name in decode else tuple(v) if isinstance(v, list) else v
    return cls(**values)


def int_array(a: Sequence[int] | None) -> np.ndarray | None:
    return None if a is None else frozen(np.asarray(a, dtype=np.int64).reshape(-1))


Shape = tuple[int, ...] | None
Weights = Mapping[str, Any]  # tensor name -> its TensorProto


def plan_tensor(
    lp: Any, slot: Any, new_weights: Weights, old_weights: Weights, *, init: str, new_units: str, noise: float
) -> TensorPlan:
    """The tensor plan of one slot of a layer plan (lp: a planner.LayerPlan, slot: its SlotPlan);
    the weights map names to TensorProtos (GraphIndex.weights): only their headers are read."""
    shape = _dims(new_weights, slot.new_tensor)
    base: dict[str, Any] = {
        "name": slot.new_tensor,
        "layer": lp.id,
        "slot": slot.name,
        "roles": tuple(slot.roles),
        "old_roles": tuple(slot.old_roles),
        "gates": slot.gates,
        "shape": shape,
        "old_shape": _dims(old_weights, slot.old_tensor),  # None for a new layer's slot: it has no old tensor
        "create": slot.create,
    }
    old_shape = base["old_shape"]
    if lp.status == "new":
        how = "zero" if lp.zero else "identity" if lp.new.identity else "own"
        return TensorPlan(source=None, maps=None, init=how, why=NEW_LAYER_WHY[how], **base)
    if slot.create:
        fits = old_shape is not None and len(old_shape) == len(slot.old_roles)
        old_roles = core_axes(slot.old_roles, old_shape)[0] if fits else ()
        out_map = (frozen(gated(lp.out_map, slot.gates, len(lp.old.out_ids))),) if "out" in old_roles else None
        why = "the new model lacks it: added holding the old values"
        return TensorPlan(source=slot.old_tensor, maps=out_map, init="copy", why=why, **base)
    if not lp.copy:
        why = "the layer is not copied (its structure changed)"
        return TensorPlan(source=None, maps=None, init="own", why=why, **base)
    if not slot.old_tensor:  # the old model has none (a zero bias an exporter dropped): it is zero
        old_shape = base["old_shape"] = tuple(len(lp.old.out_ids) * slot.gates if r == "out" else 1 for r in slot.roles)
    layout = _copy_layout(lp, slot, shape, old_shape, init=init, new_units=new_units, noise=noise)
    why = "copied from the old tensor where the maps say"
    return TensorPlan(source=slot.old_tensor or None, init="copy", why=why, **layout, **base)


NEW_LAYER_WHY = {
    "zero": "a new layer writing into a stream starts at zero: it adds nothing",
    "identity": "a new layer starts as an identity",
    "own": "a new layer keeps the new model's initialisation",
}


def _copy_layout(
    lp: Any, slot: Any, shape: Shape, old_shape: Shape, *, init: str, new_units: str, noise: float
) -> dict[str, Any]:
    """How a copied tensor takes the old values, as fields of its TensorPlan: the index maps per core
    axis (maps), the fills of the positions they leave (fills), the clone shares (share), and the
    cloned positions that get noise (noisy)."""
    old_roles_all = slot.old_roles if slot.old_tensor else slot.roles
    out: dict[str, Any] = {"maps": None}
    if shape is None or old_shape is None or len(shape) != len(slot.roles) or len(old_shape) != len(old_roles_all):
        return out
    roles, new_core = core_axes(slot.roles, shape)
    old_roles, old_core = core_axes(old_roles_all, old_shape)
    if sorted(roles) == sorted(old_roles):
        out["maps"] = maps = tuple(
            maybe_frozen(axis_map(r, new_core[a], old_core[old_roles.index(r)], lp.in_map, lp.out_map, slot.gates))
            for a, r in enumerate(roles)
        )
        out["fills"] = _fills(lp, slot, roles, maps, init, new_units)
    out["share"] = tuple(
        Share(a, lp.share[r], slot.name in SHARED_SLOTS[r]) for a, r in enumerate(roles) if r in lp.share
    )
    if noise and lp.cloned is not None and len(lp.cloned) and slot.name in WEIGHT_SLOTS and "out" in roles:
        h = len(lp.new.out_ids)
        out["noisy"] = frozen(np.concatenate([lp.cloned + g * h for g in range(slot.gates)]))
    return out


def _fills(
    lp: Any, slot: Any, roles: tuple[str, ...], maps: tuple[np.ndarray | None, ...], init: str, new_units: str
) -> tuple[Fill, ...]:
    out = []
    if init in ("preserve", "clone") and slot.name in WEIGHT_SLOTS:
        for axis, role in enumerate(roles):
            if role in ("in", "self") or role.startswith("k"):
                out.append(Fill(axis, "zero", None, "new inputs (and kernel taps) start with no influence"))
    if lp.new_outputs and "out" in roles:
        axis = roles.index("out")
        m = maps[axis]
        if new_units == "zero":
            h = len(lp.new.out_ids)
            pos = np.concatenate([np.array(lp.new_outputs) + g * h for g in range(slot.gates)])
            out.append(Fill(axis, "zero", frozen(pos), "--new-units zero: new output units start at zero"))
        elif new_units == "mean" and slot.gates == 1 and m is not None and bool((m >= 0).any()):
            pos = np.array(lp.new_outputs, dtype=np.int64)
            out.append(
                Fill(axis, "mean", frozen(pos), "--new-units mean: new output units start as the mean of the old ones")
            )
    return tuple(out)


def _dims(weights: Weights, name: str) -> Shape:
    t = weights.get(name) if name else None
    return None if t is None else tuple(int(d) for d in t.dims)
