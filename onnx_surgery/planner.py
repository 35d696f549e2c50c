"""Pairing layers by id and computing, for every tensor, where each new position comes from."""

from __future__ import annotations

from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field, fields

import numpy as np

from .analyse import ModelView, identity_is_exact, writes_residual
from .clone import layer_unit_ids, mixer_reason, plan_clones
from .errors import SurgeryError
from .kept import kept_values
from .kinds import Layer
from .pairing import pair_graphs
from .plan_value import LayerPlan, Plan, PortPlan, SlotPlan, Units, count_units, freeze_layer
from .rules import ops_with
from .tensorplan import overlap_map, plan_tensor

STRATEGIES = ("preserve", "keep", "clone")


def id_map(new_ids: list[str], old_ids: list[str]) -> np.ndarray:
    """For each new position, the old position of the same id, or -1. An id held twice (the halves of
    Phi-3's gate_up_proj, made one unit by their product) pairs its k-th copy with the old k-th."""
    where: dict[str, list[int]] = {}
    for i, u in enumerate(old_ids):
        where.setdefault(u, []).append(i)
    seen: dict[str, int] = {}
    out = np.full(len(new_ids), -1, dtype=np.int64)
    for i, u in enumerate(new_ids):
        k = seen[u] = seen.get(u, -1) + 1
        if k < len(where.get(u, ())):
            out[i] = where[u][k]
    return out


@dataclass
class LayerDraft:
    """A layer's plan while planning (and clone.plan_clones) fill it in; make_plan freezes it."""

    id: str
    kind: str
    status: str  # transferred | new | removed
    new: Layer | None
    old: Layer | None
    units: dict[str, Units] = field(default_factory=dict)
    slots: list[SlotPlan] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    in_map: np.ndarray | None = None
    out_map: np.ndarray | None = None
    new_outputs: list[int] = field(default_factory=list)  # out positions that are new graph-output units
    exact_identity: bool = False
    zero: bool = False  # a new layer writing into a residual stream: starts at zero
    copy: bool = True
    share: dict[str, np.ndarray] = field(default_factory=dict)  # --init clone: role -> divisor per position
    cloned: np.ndarray | None = None  # --init clone: out positions that are copies
    paired_by: str | None = None  # manual | id | name | structure (pairing.py); None: no partner
    pairing_why: str = ""

    def freeze(self) -> LayerPlan:
        return freeze_layer(**{f.name: getattr(self, f.name) for f in fields(self)})


def parse_new_units(text: str) -> tuple[str, str | None]:
    if text in ("keep", "zero", "mean"):
        return text, None
    if text.startswith("copy:") and len(text) > 5:
        return "copy", text[5:]
    raise SurgeryError(f"--new-units {text!r}: use keep, zero, mean or copy:ID (ID an output unit of the old model)")


def _suffixes(ids: list[str]) -> set[str]:
    return {u.rsplit("/", 1)[1] for u in ids if "@" in u and "/" in u.rsplit("@", 1)[-1]}


def make_plan(
    old: ModelView,
    new: ModelView,
    *,
    init: str = "preserve",
    new_units: str = "keep",
    noise: float = 0.0,
) -> Plan:
    mode, copy_id = _check_options(old, new, init, new_units, noise)
    reasons: list[str] = []
    notes: list[str] = list(dict.fromkeys(old.prop.notes + new.prop.notes))
    if init == "keep":
        reasons.append("--init keep leaves every weight without a partner as the new model initialised it")
    reasons += kept_values(old, new)  # the new model's own values where no layer holds them

    ports = _plan_ports(old, new, reasons)
    pairing = _pairing(old, new)
    plans = _plan_layers(old, new, pairing, mode, copy_id, reasons)
    _regroup(plans, init, reasons)
    sources = plan_clones(old, new, plans, reasons, noise) if init == "clone" else None
    _mixer_reasons(old, new, sources, reasons)
    notes += _streams(new, plans)
    for lid, hd in new.prop.head_dims.items():
        old_hd = old.prop.head_dims.get(lid)
        if old_hd is not None and old_hd != hd:
            reasons.append(
                f"attention over the units of {lid!r}: head_dim changed ({old_hd} -> {hd}); each head's dot "
                "products and the 1/sqrt(head_dim) scale change, so only the overlap of each head is copied"
            )
    layers = tuple(lp.freeze() for lp in plans)
    tensors = tuple(
        plan_tensor(lp, slot, new.gi.weights, old.gi.weights, init=init, new_units=mode, noise=noise)
        for lp in layers
        if lp.status != "removed"
        for slot in lp.slots
    )
    once = tuple(dict.fromkeys(reasons))
    return Plan(init, new_units, layers, ports, not reasons, once, tuple(notes), old, new, noise, pairing.mode, tensors)


def _check_options(old: ModelView, new: ModelView, init: str, new_units: str, noise: float) -> tuple[str, str | None]:
    """Refuse options that make no sense for these models; the --new-units mode and its copy:ID."""
    if init not in STRATEGIES:
        raise SurgeryError(f"--init {init!r}: choose preserve, keep or clone")
    if not np.isfinite(noise) or noise < 0 or (noise and init != "clone"):
        raise SurgeryError(f"--noise {noise!r}: a relative size of at least 0, for --init clone only")
    mode, copy_id = parse_new_units(new_units)
    if copy_id is not None and not any(p.units and copy_id in p.units for p in old.outputs.values()):
        raise SurgeryError(f"--new-units copy:{copy_id}: the old model has no output unit {copy_id!r}")
    for view in (new, old):
        if not view.layers:
            kinds = "Gemm, MatMul, Conv, LSTM, GRU, norms, embeddings"
            raise SurgeryError(f"{view.where}: has no layer onnx-surgery can transfer ({kinds})")
    return mode, copy_id


def _plan_layers(
    old: ModelView, new: ModelView, pairing, mode: str, copy_id: str | None, reasons: list[str]
) -> list[LayerDraft]:
    """A draft per layer: the new model's (transferred or new), then the old model's that are gone."""
    plans: list[LayerDraft] = []
    partner = {nid: old.layer_by_id[p.old] for nid, p in pairing.pairs.items()}
    zero = {layer.id for layer in new.layers if layer.id not in partner and writes_residual(new.gi, layer)}
    for layer in new.layers:
        src = partner.get(layer.id)
        if src is None:
            lp = LayerDraft(layer.id, layer.kind, "new", layer, None, pairing_why=pairing.unpaired.get(layer.id, ""))
            _plan_new_layer(new, lp, reasons, zero)
        else:
            lp = LayerDraft(layer.id, layer.kind, "transferred", layer, src)
            lp.paired_by, lp.pairing_why = pairing.pairs[layer.id].how, pairing.pairs[layer.id].why
            _plan_pair(lp, mode, copy_id, old, new, reasons)
        plans.append(lp)
    shared = {src.id for src in partner.values()}
    for layer in old.layers:
        if layer.id not in shared:
            lp = LayerDraft(layer.id, layer.kind, "removed", None, layer)
            lp.units = {"in": Units(0, 0, len(layer.in_ids or [])), "out": Units(0, 0, len(layer.out_ids or []))}
            plans.append(lp)
            reasons.append(f"layer {layer.id!r} of the old model is not in the new model")
    if not any(lp.old is not None and lp.new is not None for lp in plans):
        raise SurgeryError(
            f"{old.where} and {new.where} have no layer in common (old: {', '.join(old.layer_by_id)}; "
            f"new: {', '.join(new.layer_by_id)}); give paired layers the same onnx_surgery.layer_id "
            f"or pair them with --pair OLD=NEW"
            + ("" if pairing.mode == "auto" else f" (pairing {pairing.mode}; --pairing auto also pairs by structure)")
        )
    return plans


def _regroup(plans: list[LayerDraft], init: str, reasons: list[str]) -> None:
    """A layer whose weight reads its inputs in groups (a grouped conv) copies through the map over one
    group's inputs (`LayerKind.regroup`), which its 'in' axis then takes; --init clone does not remap groups."""
    for lp in plans:
        if lp.status != "transferred" or not lp.copy or lp.in_map is None or lp.out_map is None:
            continue
        assert lp.new is not None and lp.old is not None  # a transferred layer has both sides
        got = lp.new.kind_spec.regroup(lp.new, lp.old, lp.in_map, lp.out_map)
        if got is not None and init == "clone":
            got = "grouped convolution: --init clone does not remap its groups"
        if isinstance(got, str):
            lp.copy = False
            lp.notes.append(f"{got}: initialised, not copied")
            reasons.append(f"layer {lp.id!r}: {got}")
        elif got is not None:
            lp.in_map = got


def _mixer_reasons(old: ModelView, new: ModelView, sources: dict[str, str] | None, reasons: list[str]) -> None:
    """Operations that mix every unit of an axis change old outputs as soon as a unit is added there
    (with --init clone, `sources` of the copies: unless every unit has the same number of copies)."""
    old_ids = layer_unit_ids(old)
    old_ids.update(p.uid(u) for p in old.inputs.values() for u in p.units or [])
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


def _pairing(old: ModelView, new: ModelView):
    """The new view's pairing (api.analyse_pair makes it); for views read without one, by name."""
    if new.pairing is not None:
        return new.pairing
    ports = {p.name: p.canonical for p in list(new.inputs.values()) + list(new.outputs.values())}
    return pair_graphs(old.gi, old.layers, new.gi, new.layers, ports, mode="names")


def _streams(new: ModelView, plans: list[LayerDraft]) -> list[str]:
    """Layers whose outputs were joined by Add/Mul/Max (a residual stream) share one set of units."""
    groups: dict[tuple, list[LayerDraft]] = {}
    for lp in plans:
        if lp.new is not None and not lp.new.tied and not lp.new.identity and lp.new.out_ids:
            groups.setdefault(tuple(lp.new.out_ids), []).append(lp)
    notes = []
    for ids, members in groups.items():
        if len(members) < 2:
            continue
        # units new to the stream: those a transferred writer initialised (a new block's writers
        # initialise all of theirs, though the stream may be as wide as before)
        fresh = max(
            ((u.initialised if (u := lp.units.get("out")) else 0) for lp in members if lp.old is not None), default=0
        )
        names = ", ".join(lp.id for lp in members)
        line = f"residual stream: layers {names} write the same {len(ids)} units"
        if fresh:
            line += (
                f"; {fresh} are new: every layer that reads the stream has zero weights for them, so they "
                "have no influence on the old units"
            )
        notes.append(line)
    return notes


def _plan_ports(old: ModelView, new: ModelView, reasons: list[str]) -> tuple[PortPlan, ...]:
    out = []
    for kind, new_ports, old_ports in (("input", new.inputs, old.inputs), ("output", new.outputs, old.outputs)):
        paired_old = set()
        for name, port in new_ports.items():
            old_port = old_ports.get(port.canonical)
            if old_port is None:
                out.append(PortPlan(kind, name, None, "new", added=tuple(port.units or [])))
                continue
            paired_old.add(old_port.name)
            new_u, old_u = port.units or [], old_port.units or []
            old_set, new_set = set(old_u), set(new_u)
            added = tuple(u for u in new_u if u not in old_set)
            removed = tuple(u for u in old_u if u not in new_set)
            pp = PortPlan(kind, name, old_port.name, "paired", len(new_set & old_set), added, removed)
            if pp.removed:
                reasons.append(
                    f"{kind} {name!r} lost unit(s) {', '.join(pp.removed[:5])}{'...' if len(pp.removed) > 5 else ''}"
                )
            if (port.axis is None) != (old_port.axis is None):
                raise SurgeryError(f"{kind} {name!r}: carries a unit axis in one model and none in the other")
            out.append(pp)
        for name, port in old_ports.items():
            if name not in paired_old:
                out.append(PortPlan(kind, name, name, "removed", removed=tuple(port.units or [])))
                reasons.append(f"old {kind} {name!r} has no partner in the new model")
    return tuple(out)


READS_SHAPE = ops_with("reads_shape")


def _behind_zero(view: ModelView, layer: Layer, zero: AbstractSet[str]) -> list[str]:
    """The zero-initialised layers every path from this layer to a graph output goes through
    ([] when some path avoids them): a new block's inner layers behind its zeroed last projections."""
    gi = view.gi
    node_layer = {k: lyr.id for lyr in view.layers if lyr.id in zero for k in lyr.nodes}
    through, outputs = gi.reach(gi.node(layer.nodes[-1]).output, node_layer, READS_SHAPE)
    return [] if outputs else sorted(through)


def _plan_new_layer(new: ModelView, lp: LayerDraft, reasons: list[str], zero: AbstractSet[str] = frozenset()) -> None:
    layer = lp.new
    assert layer is not None  # a new layer's draft has its layer
    lp.units = {"in": Units(0, len(layer.in_ids or []), 0), "out": Units(0, len(layer.out_ids or []), 0)}
    lp.slots = [SlotPlan(s.name, s.tensor, "", s.roles, (), s.gates) for s in layer.slots.values() if s.tensor]
    if layer.id in zero or layer.kind_spec.new_starts_at_zero:
        lp.zero = True
        stream = (
            "new layer writing into a residual stream: starts at zero (weights and bias), so its block adds nothing"
        )
        lp.notes.append(layer.kind_spec.new_starts_at_zero or stream)
        return
    behind = _behind_zero(new, layer, zero) if zero else []
    if behind and not layer.identity:
        lp.notes.append(
            f"new layer, keeps the new model's initialisation: it reaches the outputs only through "
            f"zero-initialised layer(s) {', '.join(behind)}"
        )
        return
    if layer.identity:
        lp.exact_identity = identity_is_exact(new.gi, layer)
        lp.notes.append(
            "new layer, initialised as identity"
            + ("" if lp.exact_identity else " (not exact: a non-idempotent activation follows it)")
        )
        if not lp.exact_identity:
            reasons.append(f"new layer {layer.id!r} is an identity only up to the activation that follows it")
    else:
        why = layer.kind_spec.why_not_identity(layer)
        lp.notes.append(f"new layer, keeps the new model's initialisation: {why}")
        reasons.append(f"new layer {layer.id!r}: {why}")


def _plan_pair(lp: LayerDraft, mode: str, copy_id, old: ModelView, new: ModelView, reasons: list[str]) -> None:
    layer, src = lp.new, lp.old
    assert layer is not None and src is not None  # a pair has both sides
    if layer.kind != src.kind:
        lp.copy = False
        lp.status = "new"
        lp.notes.append(f"kind changed from {src.kind} to {layer.kind}: initialised, not copied")
        reasons.append(f"layer {layer.id!r} changed kind ({src.kind} -> {layer.kind})")
        lp.units = {
            "in": Units(0, len(layer.in_ids or []), len(src.in_ids or [])),
            "out": Units(0, len(layer.out_ids or []), len(src.out_ids or [])),
        }
        return
    why_not = layer.kind_spec.incompatible(layer, src)
    if why_not:
        lp.copy = False
        lp.notes.append(f"{why_not}: initialised, not copied")
        reasons.append(f"layer {layer.id!r}: {why_not}")
    spec = layer.kind_spec
    if spec.reads_indices:
        lp.in_map = overlap_map(spec.index_rows(layer), spec.index_rows(src))
        lp.units["vocab"] = count_units(lp.in_map, spec.index_rows(src))
    else:
        assert layer.in_ids is not None and src.in_ids is not None  # propagation gives them to what reads units
        lp.in_map = id_map(layer.in_ids, src.in_ids)
        lp.units["in"] = count_units(lp.in_map, len(src.in_ids))
    assert layer.out_ids is not None and src.out_ids is not None  # propagation gives every layer its out ids
    lp.out_map = id_map(layer.out_ids, src.out_ids)
    lp.units["out"] = count_units(lp.out_map, len(src.out_ids))
    table = new.table
    lp.new_outputs = [
        j
        for j in np.flatnonzero(lp.out_map < 0).tolist()
        if table.is_fixed(layer.out_ids[j]) and _is_output_unit(new, layer.out_ids[j])
    ]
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
        assert layer.in_ids is not None and src.in_ids is not None  # "in" is counted only for what reads units
        used = set(lp.in_map[lp.in_map >= 0].tolist())
        old_s = _suffixes([u for i, u in enumerate(src.in_ids) if i not in used])
        new_s = _suffixes([u for u, m in zip(layer.in_ids, lp.in_map) if m < 0])
        if old_s and new_s and old_s != new_s:
            lp.notes.append(
                f"its flattened inputs come from a {'/'.join(sorted(old_s))} map in the old model and a "
                f"{'/'.join(sorted(new_s))} map in the new one: those features have no partner"
            )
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
            lp.notes.append(
                f"the new model has no {name} (an exporter dropped it); one is added holding the old values"
            )


def _is_output_unit(view: ModelView, uid: str) -> bool:
    return any(p.units and uid.startswith(p.canonical + "/") for p in view.outputs.values())


def _old_output_uid(old: ModelView, unit: str) -> str | None:
    for p in old.outputs.values():
        if p.units and unit in p.units:
            return p.uid(unit)
    return None
