"""Pairing layers by id and computing, for every tensor, where each new position comes from."""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from .analyse import ModelView, writes_residual
from .clone import mixer_reason, plan_clones
from .errors import SurgeryError
from .kinds import Layer

STRATEGIES = ("preserve", "keep", "clone")


def id_map(new_ids: list[str], old_ids: list[str]) -> np.ndarray:
    """For each new position, the old position of the same id, or -1."""
    where = {u: i for i, u in enumerate(old_ids)}
    return np.fromiter((where.get(u, -1) for u in new_ids), dtype=np.int64, count=len(new_ids))


def centred_map(new: int, old: int) -> np.ndarray:
    off = (new - old) // 2
    m = np.arange(new, dtype=np.int64) - off
    m[(m < 0) | (m >= old)] = -1
    return m


def overlap_map(new: int, old: int) -> np.ndarray:
    m = np.arange(new, dtype=np.int64)
    m[m >= old] = -1
    return m


def gated(base: np.ndarray, gates: int, old_h: int) -> np.ndarray:
    """Repeat a per-unit map for each gate block of an axis holding `gates` blocks."""
    if gates == 1:
        return base
    return np.concatenate([np.where(base >= 0, base + g * old_h, -1) for g in range(gates)])


@dataclass
class Units:
    copied: int
    initialised: int
    dropped: int

    def as_dict(self):
        return {"copied": self.copied, "initialised": self.initialised, "dropped": self.dropped}


@dataclass
class SlotPlan:
    name: str
    new_tensor: str
    old_tensor: str
    roles: tuple
    old_roles: tuple
    gates: int
    create: bool = False        # the new model lacks this tensor (a dropped bias): add it


@dataclass
class LayerPlan:
    id: str
    kind: str
    status: str                 # transferred | new | removed
    new: Layer | None
    old: Layer | None
    units: dict[str, Units] = field(default_factory=dict)
    slots: list[SlotPlan] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    in_map: np.ndarray | None = None
    out_map: np.ndarray | None = None
    new_outputs: list[int] = field(default_factory=list)   # out positions that are new graph-output units
    exact_identity: bool = False
    zero: bool = False          # a new layer writing into a residual stream: starts at zero
    copy: bool = True
    share: dict[str, np.ndarray] = field(default_factory=dict)   # --init clone: role -> divisor per position
    cloned: np.ndarray | None = None                              # --init clone: out positions that are copies
    paired_by: str | None = None    # manual | id | name | structure (pairing.py); None: no partner
    pairing_why: str = ""

    def as_dict(self):
        d = {"id": self.id, "kind": self.kind, "status": self.status,
             "source": self.old.id if (self.old is not None and self.status == "transferred") else None,
             "paired_by": self.paired_by, "pairing": self.pairing_why,
             "units": {k: v.as_dict() for k, v in self.units.items()},
             "tensors": [{"slot": s.name, "new": s.new_tensor or None, "old": s.old_tensor or None, "created": s.create}
                         for s in self.slots],
             "notes": self.notes}
        if self.status == "new":
            d["init"] = "zero" if self.zero else "identity" if self.new is not None and self.new.identity else "new model's own"
        return d


@dataclass
class PortPlan:
    kind: str                   # input | output
    name: str                   # in the new model (old name for removed ports)
    old_name: str | None
    status: str                 # paired | new | removed
    shared: int = 0
    added: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)

    def as_dict(self):
        return {"kind": self.kind, "name": self.name, "old_name": self.old_name, "status": self.status,
                "shared_units": self.shared, "new_units": self.added, "removed_units": self.removed}


@dataclass
class Plan:
    init: str
    new_units: str
    layers: list[LayerPlan]
    ports: list[PortPlan]
    expected_preserved: bool
    reasons: list[str]
    notes: list[str]
    old: ModelView
    new: ModelView
    noise: float = 0.0          # --init clone --noise: relative size of the noise on the copies
    pairing: str = "auto"

    def to_dict(self) -> dict:
        return {"init": self.init, "new_units": self.new_units, "noise": self.noise, "pairing": self.pairing,
                "layers": [lp.as_dict() for lp in self.layers],
                "ports": [p.as_dict() for p in self.ports],
                "expected_preserved": self.expected_preserved,
                "not_preserved_because": self.reasons, "notes": self.notes}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def __str__(self) -> str:
        from .report import plan_table
        return plan_table(self)


def parse_new_units(text: str) -> tuple[str, str | None]:
    if text in ("keep", "zero", "mean"):
        return text, None
    if text.startswith("copy:") and len(text) > 5:
        return "copy", text[5:]
    raise SurgeryError(f"--new-units {text!r}: use keep, zero, mean or copy:ID (ID an output unit of the old model)")


def _count(m: np.ndarray | None, old_n: int) -> Units:
    if m is None:
        return Units(0, 0, old_n)
    copied = int((m >= 0).sum())
    used = len(np.unique(m[m >= 0]))
    return Units(copied, int(len(m) - copied), int(old_n - used))


def _suffixes(ids: list[str]) -> set[str]:
    return {u.rsplit("/", 1)[1] for u in ids if "@" in u and "/" in u.rsplit("@", 1)[-1]}


def _identity_is_exact(view: ModelView, layer: Layer) -> bool:
    """An identity layer is exact when nothing non-idempotent follows it: directly into the next op,
    or through a ReLU whose input was already non-negative (a layer inserted after a ReLU)."""
    gi = view.gi
    out = view.gi.node(layer.nodes[-1]).output[0]
    after = []
    t = out
    while True:
        users = gi.consumers.get(t, [])
        if len(users) != 1 or gi.node(users[0]).op_type not in ("Relu", "Identity", "Dropout", "Tanh", "Sigmoid",
                                                                 "LeakyRelu", "Elu", "Selu", "Gelu", "Softplus", "Clip"):
            break
        node = gi.node(users[0])
        after.append(node.op_type)
        t = node.output[0]
    if any(op not in ("Relu", "Identity", "Dropout") for op in after):
        return False
    if "Relu" not in after:
        return True
    t = layer.data_input
    while t in gi.producer:
        node = gi.node(gi.producer[t])
        if node.op_type in ("Relu", "Sigmoid", "Softmax", "Abs", "Exp", "Softplus"):
            return True
        if node.op_type not in ("Identity", "Dropout", "MaxPool", "Reshape", "Flatten", "Transpose", "Squeeze",
                                "Unsqueeze", "GlobalMaxPool", "AveragePool", "GlobalAveragePool"):
            return False
        t = node.input[0]
    return False


def make_plan(old: ModelView, new: ModelView, *, init: str = "preserve", new_units: str = "keep",
              port_map: dict[str, str] | None = None, noise: float = 0.0) -> Plan:
    if init not in STRATEGIES:
        raise SurgeryError(f"--init {init!r}: choose preserve, keep or clone")
    if not np.isfinite(noise) or noise < 0 or (noise and init != "clone"):
        raise SurgeryError(f"--noise {noise!r}: a relative size of at least 0, for --init clone only")
    mode, copy_id = parse_new_units(new_units)
    if copy_id is not None and not any(p.units and copy_id in p.units for p in old.outputs.values()):
        raise SurgeryError(f"--new-units copy:{copy_id}: the old model has no output unit {copy_id!r}")
    if not new.layers:
        raise SurgeryError(f"{new.where}: has no layer onnx-surgery can transfer (Gemm, MatMul, Conv, LSTM, GRU, norms, embeddings)")
    if not old.layers:
        raise SurgeryError(f"{old.where}: has no layer onnx-surgery can transfer (Gemm, MatMul, Conv, LSTM, GRU, norms, embeddings)")

    reasons: list[str] = []
    notes: list[str] = list(dict.fromkeys(old.prop.notes + new.prop.notes))
    if init == "keep":
        reasons.append("--init keep leaves every weight without a partner as the new model initialised it")

    ports = _plan_ports(old, new, port_map or {}, reasons)

    plans: list[LayerPlan] = []
    pairing = _pairing(old, new)
    partner = {nid: old.layer_by_id[p.old] for nid, p in pairing.pairs.items()}
    zero = {layer.id for layer in new.layers if layer.id not in partner and writes_residual(new.gi, layer)}
    for layer in new.layers:
        src = partner.get(layer.id)
        if src is None:
            lp = LayerPlan(layer.id, layer.kind, "new", layer, None)
            lp.pairing_why = pairing.unpaired.get(layer.id, "")
            _plan_new_layer(new, lp, reasons, zero)
        else:
            lp = LayerPlan(layer.id, layer.kind, "transferred", layer, src)
            lp.paired_by, lp.pairing_why = pairing.pairs[layer.id].how, pairing.pairs[layer.id].why
            _plan_pair(lp, mode, copy_id, old, new, reasons)
        plans.append(lp)
    shared = {src.id for src in partner.values()}
    for layer in old.layers:
        if layer.id not in shared:
            lp = LayerPlan(layer.id, layer.kind, "removed", None, layer)
            lp.units = {"in": Units(0, 0, len(layer.in_ids or [])), "out": Units(0, 0, len(layer.out_ids or []))}
            plans.append(lp)
            reasons.append(f"layer {layer.id!r} of the old model is not in the new model")
    if not any(lp.old is not None and lp.new is not None for lp in plans):
        raise SurgeryError(f"{old.where} and {new.where} have no layer in common (old: {', '.join(old.layer_by_id)}; "
                           f"new: {', '.join(new.layer_by_id)}); give paired layers the same onnx_surgery.layer_id "
                           f"or pair them with --pair OLD=NEW" + ("" if pairing.mode == "auto" else
                                                                  f" (pairing {pairing.mode}; --pairing auto also pairs by structure)"))

    # operations that mix every unit of an axis change old outputs as soon as a unit is added there
    old_ids = set()
    for layer in old.layers:
        old_ids.update(layer.out_ids or [])
        old_ids.update(layer.in_ids or [])
    for p in old.inputs.values():
        if p.units:
            old_ids.update(p.uid(u) for u in p.units)
    sources = plan_clones(old, new, plans, reasons, noise) if init == "clone" else None
    for where, raw in new.prop.mixers:
        ids = new.table.resolve(raw)
        if sources is not None:
            why = mixer_reason(where, ids, old_ids, sources, new.table)
            if why:
                reasons.append(why)
            continue
        fresh = [u for u in ids if u not in old_ids]
        if fresh:
            reasons.append(f"{where} now also spans {len(fresh)} new unit(s), which changes the old units' values")
    notes += _streams(new, plans)
    for lid, hd in new.prop.head_dims.items():
        old_hd = old.prop.head_dims.get(lid)
        if old_hd is not None and old_hd != hd:
            reasons.append(f"attention over the units of {lid!r}: head_dim changed ({old_hd} -> {hd}); each head's dot "
                           "products and the 1/sqrt(head_dim) scale change, so only the overlap of each head is copied")
    expected = not reasons
    return Plan(init, new_units, plans, ports, expected, list(dict.fromkeys(reasons)), notes, old, new, noise,
                pairing=pairing.mode)


def _pairing(old: ModelView, new: ModelView):
    """The new view's pairing (api.analyse_pair makes it); for views read without one, by name."""
    if new.pairing is not None:
        return new.pairing
    from .pairing import pair_graphs
    return pair_graphs(old.gi, old.layers, new.gi, new.layers, {p.name: p.canonical for p in
                       list(new.inputs.values()) + list(new.outputs.values())}, mode="names")


def _streams(new: ModelView, plans: list[LayerPlan]) -> list[str]:
    """Layers whose outputs were joined by Add/Mul/Max (a residual stream) share one set of units."""
    groups: dict[tuple, list[LayerPlan]] = {}
    for lp in plans:
        if lp.new is not None and not lp.new.tied and not lp.new.identity and lp.new.out_ids:
            groups.setdefault(tuple(lp.new.out_ids), []).append(lp)
    notes = []
    for ids, members in groups.items():
        if len(members) < 2:
            continue
        fresh = max((lp.units.get("out").initialised if lp.units.get("out") else 0) for lp in members)
        names = ", ".join(lp.id for lp in members)
        line = f"residual stream: layers {names} write the same {len(ids)} units"
        if fresh:
            line += (f"; {fresh} are new: every layer that reads the stream has zero weights for them, so they "
                     "have no influence on the old units")
        notes.append(line)
    return notes


def _plan_ports(old: ModelView, new: ModelView, port_map: dict[str, str], reasons: list[str]) -> list[PortPlan]:
    out = []
    for kind, new_ports, old_ports in (("input", new.inputs, old.inputs), ("output", new.outputs, old.outputs)):
        paired_old = set()
        for name, port in new_ports.items():
            old_port = old_ports.get(port.canonical)
            if old_port is None:
                out.append(PortPlan(kind, name, None, "new", added=list(port.units or [])))
                if kind == "output":
                    pass  # a new head: nothing old to compare
                continue
            paired_old.add(old_port.name)
            new_u, old_u = port.units or [], old_port.units or []
            old_set, new_set = set(old_u), set(new_u)
            pp = PortPlan(kind, name, old_port.name, "paired", shared=len(new_set & old_set),
                          added=[u for u in new_u if u not in old_set], removed=[u for u in old_u if u not in new_set])
            if pp.removed:
                reasons.append(f"{kind} {name!r} lost unit(s) {', '.join(pp.removed[:5])}{'...' if len(pp.removed) > 5 else ''}")
            if (port.axis is None) != (old_port.axis is None):
                raise SurgeryError(f"{kind} {name!r}: carries a unit axis in one model and none in the other")
            out.append(pp)
        for name, port in old_ports.items():
            if name not in paired_old:
                out.append(PortPlan(kind, name, name, "removed", removed=list(port.units or [])))
                reasons.append(f"old {kind} {name!r} has no partner in the new model")
    return out


def _behind_zero(view: ModelView, layer: Layer, zero: set[str]) -> list[str]:
    """The zero-initialised layers every path from this layer to a graph output goes through
    ([] when some path avoids them): a new block's inner layers behind its zeroed last projections."""
    gi = view.gi
    node_layer = {k: lyr.id for lyr in view.layers if lyr.id in zero for k in lyr.nodes}
    outputs = set(gi.output_names)
    todo = [o for o in gi.node(layer.nodes[-1]).output if o]
    seen, through = set(), set()
    while todo:
        t = todo.pop()
        if t in seen:
            continue
        seen.add(t)
        if t in outputs:
            return []
        for j in gi.consumers.get(t, []):
            if j in node_layer:
                through.add(node_layer[j])
                continue
            if gi.node(j).op_type in ("Shape", "Size"):   # reads no values
                continue
            todo.extend(o for o in gi.node(j).output if o)
    return sorted(through)


def _plan_new_layer(new: ModelView, lp: LayerPlan, reasons: list[str], zero: set[str] = frozenset()) -> None:
    layer = lp.new
    n_in = len(layer.in_ids or [])
    lp.units = {"in": Units(0, n_in, 0), "out": Units(0, len(layer.out_ids or []), 0)}
    lp.slots = [SlotPlan(s.name, s.tensor, "", s.roles, (), s.gates) for s in layer.slots.values() if s.tensor]
    if layer.id in zero or layer.kind_spec.new_starts_at_zero:
        lp.zero = True
        if layer.kind_spec.new_starts_at_zero:
            lp.notes.append(layer.kind_spec.new_starts_at_zero)
            return
        lp.notes.append("new layer writing into a residual stream: starts at zero (weights and bias), so its block adds nothing")
        return
    behind = _behind_zero(new, layer, zero) if zero else []
    if behind and not layer.identity:
        lp.notes.append(f"new layer, keeps the new model's initialisation: it reaches the outputs only through "
                        f"zero-initialised layer(s) {', '.join(behind)}")
        return
    if layer.identity:
        lp.exact_identity = _identity_is_exact(new, layer)
        lp.notes.append("new layer, initialised as identity" + ("" if lp.exact_identity else
                        " (not exact: a non-idempotent activation follows it)"))
        if not lp.exact_identity:
            reasons.append(f"new layer {layer.id!r} is an identity only up to the activation that follows it")
    else:
        why = layer.kind_spec.why_not_identity(layer)
        lp.notes.append(f"new layer, keeps the new model's initialisation: {why}")
        reasons.append(f"new layer {layer.id!r}: {why}")


def _plan_pair(lp: LayerPlan, mode: str, copy_id, old: ModelView, new: ModelView, reasons: list[str]) -> None:
    layer, src = lp.new, lp.old
    if layer.kind != src.kind:
        lp.copy = False
        lp.status = "new"
        lp.notes.append(f"kind changed from {src.kind} to {layer.kind}: initialised, not copied")
        reasons.append(f"layer {layer.id!r} changed kind ({src.kind} -> {layer.kind})")
        lp.units = {"in": Units(0, len(layer.in_ids or []), len(src.in_ids or [])),
                    "out": Units(0, len(layer.out_ids or []), len(src.out_ids or []))}
        return
    why_not = layer.kind_spec.incompatible(layer, src)
    if why_not:
        lp.copy = False
        lp.notes.append(f"{why_not}: initialised, not copied")
        reasons.append(f"layer {layer.id!r}: {why_not}")
    spec = layer.kind_spec
    if spec.reads_indices:
        lp.in_map = overlap_map(spec.index_rows(layer), spec.index_rows(src))
        lp.units["vocab"] = _count(lp.in_map, spec.index_rows(src))
    else:
        lp.in_map = id_map(layer.in_ids, src.in_ids)
        lp.units["in"] = _count(lp.in_map, len(src.in_ids))
    lp.out_map = id_map(layer.out_ids, src.out_ids)
    lp.units["out"] = _count(lp.out_map, len(src.out_ids))
    table = new.table
    lp.new_outputs = [j for j in np.flatnonzero(lp.out_map < 0).tolist() if table.is_fixed(layer.out_ids[j])
                      and _is_output_unit(new, layer.out_ids[j])]
    if mode == "copy" and lp.new_outputs:
        target = _old_output_uid(old, copy_id)
        pos = src.out_ids.index(target) if target in src.out_ids else -1
        if pos >= 0:
            lp.out_map = lp.out_map.copy()
            lp.out_map[lp.new_outputs] = pos
    for key, u in lp.units.items():
        if u.dropped:
            reasons.append(f"layer {layer.id!r} drops {u.dropped} {key} unit(s) of the old model")
    if lp.units.get("in") and lp.units["in"].dropped and lp.units["in"].initialised:
        old_s = _suffixes([u for u, m in zip(src.in_ids, _used(lp.in_map, len(src.in_ids))) if not m])
        new_s = _suffixes([u for u, m in zip(layer.in_ids, lp.in_map) if m < 0])
        if old_s and new_s and old_s != new_s:
            lp.notes.append(f"its flattened inputs come from a {'/'.join(sorted(old_s))} map in the old model and a "
                            f"{'/'.join(sorted(new_s))} map in the new one: those features have no partner")
    change = spec.shape_change(layer, src)
    if change:
        lp.notes.append(change[0])
        reasons.append(f"layer {layer.id!r} {change[1]}")
    for name, slot in layer.slots.items():
        old_slot = src.slots.get(name)
        if old_slot is None or (not slot.tensor and not old_slot.tensor):
            continue
        create = not slot.tensor and bool(old_slot.tensor)
        lp.slots.append(SlotPlan(name, slot.tensor, old_slot.tensor, slot.roles, old_slot.roles, slot.gates, create))
        if create:
            lp.notes.append(f"the new model has no {name} (an exporter dropped it); one is added holding the old values")


def _used(m: np.ndarray, n: int) -> np.ndarray:
    used = np.zeros(n, dtype=bool)
    used[m[m >= 0]] = True
    return used


def _is_output_unit(view: ModelView, uid: str) -> bool:
    return any(p.units and uid.startswith(p.canonical + "/") for p in view.outputs.values())


def _old_output_uid(old: ModelView, unit: str) -> str | None:
    for p in old.outputs.values():
        if p.units and unit in p.units:
            return p.uid(unit)
    return None

