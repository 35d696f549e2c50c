"""The plan of a surgery as a frozen value: per layer what pairs with what and how its units map,
per initializer use a tensor plan (tensorplan.py). Planning (planner.py) makes it; apply, the remaps,
perturb, the picture and the report only read it. A phase that learns something about the plan
(apply: tied tensors whose remaps disagree; perturb: a lever that moves the function) returns a
new value with `amended`, never edits this one.

to_json / from_json carry everything apply reads except the two analysed models, which from_json
takes again: a plan read back applies to the same bytes."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields, replace
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np

from .plan_text import plan_table
from .tensorplan import TensorPlan, from_value, int_array, maybe_frozen, to_value

if TYPE_CHECKING:
    from .analyse import ModelView
    from .layers import Layer

JSON_VERSION = 1


@dataclass(frozen=True)
class Units:
    copied: int
    initialised: int
    dropped: int

    def as_dict(self) -> dict:
        return to_value(self)


@dataclass(frozen=True)
class SlotPlan:
    name: str
    new_tensor: str
    old_tensor: str
    roles: tuple
    old_roles: tuple
    gates: int
    create: bool = False  # the new model lacks this tensor (a dropped bias): add it


@dataclass(frozen=True, eq=False)
class LayerPlan:
    id: str
    kind: str
    status: str  # transferred | new | removed
    new: Layer | None
    old: Layer | None
    units: MappingProxyType  # key (in, out, vocab) -> Units
    slots: tuple[SlotPlan, ...]
    notes: tuple[str, ...]
    in_map: np.ndarray | None
    out_map: np.ndarray | None
    new_outputs: tuple[int, ...]  # out positions that are new graph-output units
    exact_identity: bool
    zero: bool  # a new layer writing into a residual stream: starts at zero
    copy: bool
    share: MappingProxyType  # --init clone: role -> divisor per position
    cloned: np.ndarray | None  # --init clone: out positions that are copies
    paired_by: str | None  # manual | id | name | structure (pairing.py); None: no partner
    pairing_why: str

    def as_dict(self) -> dict:
        d = {
            "id": self.id,
            "kind": self.kind,
            "status": self.status,
            "source": self.old.id if (self.old is not None and self.status == "transferred") else None,
            "paired_by": self.paired_by,
            "pairing": self.pairing_why,
            "units": {k: v.as_dict() for k, v in self.units.items()},
            "tensors": [
                {"slot": s.name, "new": s.new_tensor or None, "old": s.old_tensor or None, "created": s.create}
                for s in self.slots
            ],
            "notes": list(self.notes),
        }
        if self.status == "new":
            d["init"] = (
                "zero" if self.zero else "identity" if self.new is not None and self.new.identity else "new model's own"
            )
        return d

    def to_value(self) -> dict:
        """Everything in it, as JSON values (layers by id)."""
        d = {}
        for f in fields(self):
            v = getattr(self, f.name)
            d[f.name] = (None if v is None else v.id) if f.name in ("new", "old") else to_value(v)
        return d

    @classmethod
    def from_value(cls, d: dict, old: ModelView, new: ModelView) -> LayerPlan:
        return from_value(
            cls,
            d,
            new=lambda i: None if i is None else new.layer_by_id[i],
            old=lambda i: None if i is None else old.layer_by_id[i],
            units=lambda us: MappingProxyType({k: Units(**u) for k, u in us.items()}),
            slots=lambda ss: tuple(from_value(SlotPlan, s) for s in ss),
            in_map=int_array,
            out_map=int_array,
            share=lambda sh: MappingProxyType({k: int_array(v) for k, v in sh.items()}),
            cloned=int_array,
        )


def freeze_layer(**fields: Any) -> LayerPlan:
    """A LayerPlan from a planner's working fields: lists become tuples, arrays read-only copies."""
    f = dict(fields)
    f["units"] = MappingProxyType(dict(f["units"]))
    f["slots"] = tuple(f["slots"])
    f["notes"] = tuple(f["notes"])
    for key in ("in_map", "out_map", "cloned"):
        f[key] = maybe_frozen(f[key])
    f["new_outputs"] = tuple(int(j) for j in f["new_outputs"])
    f["share"] = MappingProxyType({k: maybe_frozen(v) for k, v in f["share"].items()})
    return LayerPlan(**f)


@dataclass(frozen=True)
class PortPlan:
    kind: str  # input | output
    name: str  # in the new model (old name for removed ports)
    old_name: str | None
    status: str  # paired | new | removed
    shared: int = field(default=0, metadata={"key": "shared_units"})
    added: tuple[str, ...] = field(default=(), metadata={"key": "new_units"})
    removed: tuple[str, ...] = field(default=(), metadata={"key": "removed_units"})

    def __post_init__(self) -> None:
        object.__setattr__(self, "added", tuple(self.added))
        object.__setattr__(self, "removed", tuple(self.removed))

    def as_dict(self) -> dict:
        return to_value(self)


@dataclass(frozen=True, eq=False)
class Plan:
    """What a surgery does, decided before any weight is touched: a frozen, serialisable value.

    Everything after planning only reads it: the weights are computed from its per-initializer
    `tensors`, the report and the picture from its layers and ports.

    Attributes:
        init: the init strategy ("preserve", "keep" or "clone").
        new_units: how new output units start ("keep", "zero", "mean" or "copy:ID").
        layers: one `LayerPlan` per layer: its status (transferred, new or removed), how it was
            paired, its unit counts and notes.
        ports: one `PortPlan` per graph input and output: shared, new and removed units.
        expected_preserved: whether the new model should compute the old function on shared units.
        reasons: why it should not, when it should not.
        notes: what the plan noticed (residual streams, constants it leaves, ...).
        tensors: one `TensorPlan` per slot of a kept layer: per-axis index maps, fills, sources.

    Examples:
        >>> p = onnx_surgery.plan("models/cartpole_obs2.onnx", "models/cartpole_obs4.onnx")
        >>> p.expected_preserved
        True
        >>> p.to_dict()["layers"][0]["status"]
        'transferred'
    """

    init: str
    new_units: str
    layers: tuple[LayerPlan, ...]
    ports: tuple[PortPlan, ...]
    expected_preserved: bool
    reasons: tuple[str, ...] = field(metadata={"key": "not_preserved_because"})
    notes: tuple[str, ...]
    old: ModelView
    new: ModelView
    noise: float = 0.0  # --init clone --noise: relative size of the noise on the copies
    pairing: str = "auto"
    tensors: tuple[TensorPlan, ...] = ()  # one per slot of a kept layer, in layer order

    def to_dict(self) -> dict:
        """The report's form (--report).

        Returns:
            A JSON-serialisable dict: init, layers, ports, expected_preserved, not_preserved_because, notes.

        Examples:
            >>> sorted(p.to_dict())[:3]
            ['expected_preserved', 'init', 'layers']
        """
        return {
            "init": self.init,
            "new_units": self.new_units,
            "noise": self.noise,
            "pairing": self.pairing,
            "layers": [lp.as_dict() for lp in self.layers],
            "ports": [p.as_dict() for p in self.ports],
            "expected_preserved": self.expected_preserved,
            "not_preserved_because": list(self.reasons),
            "notes": list(self.notes),
        }

    def to_json(self) -> str:
        """The whole value (every map), for from_json: the report's keys and more."""
        d = {
            "version": JSON_VERSION,
            **self.to_dict(),
            "layers": [lp.to_value() for lp in self.layers],
            "tensors": [t.to_dict() for t in self.tensors],
        }
        return json.dumps(d, indent=2)

    @classmethod
    def from_json(cls, text: str, old: ModelView, new: ModelView) -> Plan:
        """A plan written by to_json, for the same two models analysed again (old, new views)."""
        d = json.loads(text)
        if d.get("version") != JSON_VERSION:
            raise ValueError(f"plan JSON version {d.get('version')!r}: this onnx-surgery reads version {JSON_VERSION}")
        return from_value(
            cls,
            {**d, "old": None, "new": None},  # the analysed models are given, not read
            layers=lambda ls: tuple(LayerPlan.from_value(lp, old, new) for lp in ls),
            ports=lambda ps: tuple(from_value(PortPlan, p) for p in ps),
            old=lambda _: old,
            new=lambda _: new,
            tensors=lambda ts: tuple(TensorPlan.from_dict(t) for t in ts),
        )

    def tensor(self, layer: str, slot: str) -> TensorPlan:
        return self._by_use()[(layer, slot)]

    def _by_use(self) -> dict:
        cache = self.__dict__.get("_uses")
        if cache is None:
            cache = {(t.layer, t.slot): t for t in self.tensors}
            object.__setattr__(self, "_uses", cache)  # a derived index, not part of the value
        return cache

    def amended(
        self,
        *,
        reasons: tuple[str, ...] = (),
        notes: tuple[str, ...] = (),
        created: dict[tuple[str, str], str] | None = None,
    ) -> Plan:
        """A new plan with what a later phase found: reasons it is not preserved (each also sets
        expected_preserved False), notes, and the names of tensors apply created ((layer, slot) -> name)."""
        layers, tensors = self.layers, self.tensors
        if created:  # apply's names of the tensors it created, in their slots and their tensor plans
            names = created

            def named(lp: LayerPlan) -> LayerPlan:
                slots = tuple(replace(s, new_tensor=names.get((lp.id, s.name), s.new_tensor)) for s in lp.slots)
                return replace(lp, slots=slots)

            layers = tuple(named(lp) for lp in layers)
            tensors = tuple(replace(t, name=names.get((t.layer, t.slot), t.name)) for t in tensors)
        return replace(
            self,
            layers=layers,
            tensors=tensors,
            reasons=self.reasons + tuple(reasons),
            notes=self.notes + tuple(notes),
            expected_preserved=self.expected_preserved and not reasons,
        )

    def __str__(self) -> str:
        return plan_table(self)


def count_units(m: np.ndarray | None, old_n: int) -> Units:
    """The copied, new and dropped units of an index map (new position -> old position, or -1)."""
    if m is None:
        return Units(0, 0, old_n)
    copied = int((m >= 0).sum())
    used = len(np.unique(m[m >= 0]))
    return Units(copied, int(len(m) - copied), int(old_n - used))
