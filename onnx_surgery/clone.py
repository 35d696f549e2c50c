"""The clone strategy (Net2WiderNet; HyperCloning): new hidden units are copies of old units, and
every weight that reads a cloned unit is shared between the copies (divided by their number).

The copies are chosen per unit id, so every layer writing a residual stream (one set of ids)
clones it the same way. A norm over cloned units keeps its statistics only when every old unit
has the same number of copies (mean and variance of [x, x] are those of x); otherwise the plan says so.
A projection that shares its weight with an embedding table (tied embeddings) cannot divide that
weight (the table wants copies): the 1/n goes into the gain and bias of the norm that feeds it."""

from __future__ import annotations

import numpy as np

from .plan_value import count_units
from .rules import ops_with

# mixers (ops over the unit axis) whose value is unchanged when every unit has the same number of copies
EVEN_MIXERS = ops_with("even_mixer")
# ops between a norm and the projection it feeds that keep values position by position
PASS = ops_with("shape_only", without=("permutes",))


def clone_sources(old, new, plans) -> dict[str, str]:
    """new hidden unit id -> the old unit id it copies: the t-th new unit of a layer copies the
    t-th surviving old unit (cyclically), so a width grown n times is [x, x, ..., x]."""
    old_ids = layer_unit_ids(old)
    table = new.table
    src: dict[str, str] = {}
    for lp in plans:
        layer = lp.new
        if lp.status != "transferred" or not lp.copy or layer.tied or layer.identity or not layer.out_ids:
            continue
        mine = set(layer.out_ids)
        survivors = [u for u in lp.old.out_ids if u in mine]
        fresh = [u for u in layer.out_ids if u not in old_ids and u not in src and not table.is_fixed(u)]
        if survivors:
            src.update((u, survivors[t % len(survivors)]) for t, u in enumerate(fresh))
    return src


def layer_unit_ids(view) -> set[str]:
    """Every unit id a layer of the view reads or writes."""
    return {u for layer in view.layers for u in (layer.out_ids or []) + (layer.in_ids or [])}


def source_of(u: str, src: dict[str, str], table) -> str | None:
    """The old id a new id copies; a flattened feature 'c@pos/size' copies 'src(c)@pos/size'."""
    if u in src:
        return src[u]
    if "@" in u:
        base, rest = u.split("@", 1)
        s = src.get(table.find(base), src.get(base))
        if s is not None:
            return f"{s}@{rest}"
    return None


def _patch(m: np.ndarray, new_ids: list[str], old_ids: list[str], src, table) -> tuple[np.ndarray, np.ndarray]:
    """The map with unmatched positions pointed at the old unit they copy; and those positions."""
    where = {u: i for i, u in enumerate(old_ids)}
    m = m.copy()
    cloned = []
    for j in np.flatnonzero(m < 0):
        s = source_of(new_ids[j], src, table)
        if s is not None and s in where:
            m[j] = where[s]
            cloned.append(j)
    return m, np.array(cloned, dtype=np.int64)


def copies(m: np.ndarray) -> np.ndarray:
    """For each position, how many positions map to the same old unit (1 where unmapped)."""
    out = np.ones(len(m), dtype=np.int64)
    hit = m >= 0
    if hit.any():
        counts = np.bincount(m[hit])
        out[hit] = counts[m[hit]]
    return out


def plan_clones(old, new, plans, reasons: list[str], noise: float) -> dict[str, str]:
    """Point the maps of every transferred layer at the copied units and set the divisors
    (LayerPlan.share: role -> per-position divisor). Returns the sources, for the mixer check."""
    src = clone_sources(old, new, plans)
    table = new.table
    tied = _tied_projections(new, plans)
    copied = [lp for lp in plans if lp.status == "transferred" and lp.copy]
    for lp in copied:
        layer = lp.new
        if not layer.kind_spec.reads_indices and lp.in_map is not None:
            lp.in_map, _ = _patch(lp.in_map, layer.in_ids, lp.old.in_ids, src, table)
        lp.out_map, lp.cloned = _patch(lp.out_map, layer.out_ids, lp.old.out_ids, src, table)
        if layer.tied:  # a norm or depthwise conv: its units are its input's, copied with them
            lp.cloned = np.flatnonzero(copies(lp.out_map) > 1)
        if not layer.kind_spec.reads_indices:  # (the keys are there already: their order stays)
            lp.units["in"] = count_units(lp.in_map, len(lp.old.in_ids))
        lp.units["out"] = count_units(lp.out_map, len(lp.old.out_ids))
    for lp in copied:  # the divisors, once every map points at its copies
        layer = lp.new
        if not layer.kind_spec.reads_indices and lp.in_map is not None and copies(lp.in_map).max() > 1:
            if lp.id in tied:
                norm = tied[lp.id]
                if norm is None:
                    reasons.append(
                        f"layer {lp.id!r} shares its weight with an embedding table and reads cloned units, "
                        "but no norm right before it can take the 1/n share; --init clone is not exact there"
                    )
                else:
                    norm.share["out"] = copies(norm.out_map)
                    norm.notes.append(
                        f"gain and bias divided by the number of copies: they feed the tied projection {lp.id!r}"
                    )
            else:
                lp.share["in"] = copies(lp.in_map)
        if layer.kind_spec.recurrent and copies(lp.out_map).max() > 1:
            lp.share["self"] = copies(lp.out_map)
        if len(lp.cloned) and not layer.tied:
            counts = np.bincount(lp.out_map[lp.out_map >= 0])
            lp.notes.append(
                f"clone: {len(lp.cloned)} new unit(s) copy old units (up to {counts.max()} copies each); "
                "the weights that read them are shared between the copies"
            )
    if noise:
        reasons.append(
            f"--noise {noise:g}: the cloned units' incoming weights get noise of relative size {noise:g} "
            "to break their symmetry"
        )
    return src


def _tied_projections(new, plans) -> dict:
    """layer id of a projection whose weight is an embedding's table -> the plan of the tied norm
    that alone feeds it (None when there is none)."""
    gi = new.gi
    alias = gi.weight_alias
    base = lambda t: alias.get(t, t)  # noqa: E731
    tables = {
        base(lp.new.slots["table"].tensor) for lp in plans if lp.new is not None and lp.new.kind_spec.reads_indices
    }
    by_node = {k: lp for lp in plans if lp.new is not None for k in lp.new.nodes}
    out = {}
    for lp in plans:
        layer = lp.new
        if layer is None or layer.kind_spec.reads_indices or "weight" not in layer.slots:
            continue
        if base(layer.slots["weight"].tensor) not in tables and not any(
            _tied(gi, layer.slots["weight"], t) for t in tables
        ):
            continue
        t, norm = layer.data_input, None
        while t in gi.producer and len(gi.consumers.get(t, [])) == 1:
            k = gi.producer[t]
            node = gi.node(k)
            if k in by_node:
                cand = by_node[k]
                if cand.new.kind_spec.gain_for_tied(cand.new):
                    norm = cand
                break
            if node.op_type not in PASS or not node.input:
                break
            t = node.input[0]
        out[lp.id] = norm
    return out


def mixer_reason(where: str, ids: list[str], old_ids: set[str], src: dict[str, str], table) -> str | None:
    """Why an op over the unit axis does not keep its value after cloning, or None when it does."""
    fresh = [u for u in ids if u not in old_ids]
    if not fresh:
        return None
    orphans = [u for u in fresh if source_of(u, src, table) is None]
    if orphans:
        return f"{where} now also spans {len(orphans)} new unit(s) that copy no old unit, which changes the old units' values"
    op = where.split(" ", 1)[0]
    if op not in EVEN_MIXERS:
        return f"{where} spans cloned units: its value changes with the number of copies, so --init clone is not exact there"
    sources = [u if u in old_ids else source_of(u, src, table) for u in ids]
    _, counts = np.unique(np.array(sources, dtype=object).astype(str), return_counts=True)
    if counts.min() != counts.max():
        return (
            f"{where} spans units copied unevenly ({counts.min()} to {counts.max()} copies): a norm keeps its statistics "
            "only for an integer growth factor of its width (every unit the same number of copies)"
        )
    return None


def _tied(gi, slot, table: str) -> bool:
    """A dense weight that holds an embedding table's values, as [out, in] = [vocab, d]: a tied output
    projection whose transpose the exporter folded into a tensor of its own (torch dynamo, HF lm_head)."""
    shape = tuple(gi.weights[table].dims)
    if sorted(slot.roles) != ["in", "out"] or len(shape) != 2 or tuple(slot.shape) not in (shape, shape[::-1]):
        return False
    w = gi.array(slot.tensor)
    w = w if slot.roles == ("out", "in") else w.T
    if w.shape != shape:
        return False
    t = gi.array(table)
    # block by block: no temporary the size of the table (fresh pages), a transposed read that stays in cache
    step = max(1, (1 << 22) // max(1, shape[1]))
    return all(np.array_equal(w[lo : lo + step], t[lo : lo + step]) for lo in range(0, shape[0], step))
