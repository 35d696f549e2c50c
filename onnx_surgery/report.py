"""Human-readable text for plans, results and inspections."""
from __future__ import annotations


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    line = lambda r: "  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip()  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def _units(u) -> str:
    if u is None:
        return "-"
    parts = [f"{u.copied} copied"]
    if u.initialised:
        parts.append(f"{u.initialised} new")
    if u.dropped:
        parts.append(f"{u.dropped} dropped")
    return ", ".join(parts)


def plan_table(plan) -> str:
    rows = []
    for lp in plan.layers:
        status = lp.status
        if lp.status == "new" and lp.new is not None and lp.new.identity:
            status = "new (identity)"
        inn = lp.units.get("in") or lp.units.get("vocab")
        rows.append([lp.id, lp.kind, status, _paired(lp), _units(inn), _units(lp.units.get("out"))])
    out = [_table(rows, ["layer", "kind", "status", "paired by", "input units", "output units"])]
    why = [f"  {lp.id} <- {lp.old.id} ({lp.paired_by}): {lp.pairing_why}" for lp in plan.layers
           if lp.paired_by in ("structure", "manual") or (lp.paired_by and lp.old.id != lp.id)]
    if why:
        out.append(f"pairing ({getattr(plan, 'pairing', 'auto')}):\n" + "\n".join(why))
    port_lines = []
    for p in plan.ports:
        if p.status == "paired":
            extra = []
            if p.added:
                extra.append(f"{len(p.added)} new ({_short(p.added)})")
            if p.removed:
                extra.append(f"{len(p.removed)} removed ({_short(p.removed)})")
            ren = f" (old {p.old_name!r})" if p.old_name != p.name else ""
            port_lines.append(f"  {p.kind} {p.name!r}{ren}: {p.shared} shared units" + (", " + ", ".join(extra) if extra else ""))
        else:
            port_lines.append(f"  {p.kind} {p.name!r}: {p.status}")
    out.append("ports:\n" + "\n".join(port_lines))
    notes = [f"  {lp.id}: {n}" for lp in plan.layers for n in lp.notes] + [f"  {n}" for n in plan.notes]
    if notes:
        out.append("notes:\n" + "\n".join(notes))
    if plan.expected_preserved:
        out.append(f"init {plan.init}: expected to preserve the old function on shared units")
    else:
        out.append(f"init {plan.init}: not expected to preserve the old function, because\n" +
                   "\n".join(f"  - {r}" for r in plan.reasons))
    return "\n\n".join(out)


def _paired(lp) -> str:
    """How a layer found its old partner, and the partner when its name differs."""
    if not lp.paired_by:
        return "-"
    return lp.paired_by if lp.old.id == lp.id else f"{lp.paired_by} ({lp.old.id})"


def _short(ids, n=4) -> str:
    return ", ".join(ids[:n]) + (", ..." if len(ids) > n else "")


def verification_text(v) -> str:
    """The comparison and one verdict that agrees with the plan's expectation line: PRESERVED only when
    a preserving surgery's shared outputs agree on at least one compared unit."""
    if v is None:
        return "verification: skipped (--no-verify)"
    if v.skipped:
        return f"verification: nothing was checked: {v.skipped}\nverdict: NOT VERIFIED"
    lines = [f"verification ({v.samples} samples, seed {v.seed}; a: the new model's output, b: the old one's):"]
    for o in v.outputs:
        lines.append(f"  {o.name}: {o.compared} shared units, max abs diff {o.max_abs_diff:.3g}, "
                     f"max rel diff {o.max_rel_diff:.3g}, ok where |a - b| <= {o.atol:g} + {o.rtol:g} * |b|: "
                     f"{'ok' if o.ok else 'DIFFERS'}")
    lines.append("verdict: " + _verdict(v))
    return "\n".join(lines)


def _verdict(v) -> str:
    if not v.of_surgery:
        return ("AGREE: the two models compute the same function on shared units" if v.preserved else
                "DIFFER: the two models' shared outputs differ")
    if v.expected_preserved:
        return ("PRESERVED: the new model computes the old function on shared units" if v.preserved else
                "FAILED: expected to preserve, but the outputs differ")
    if v.preserved:
        return ("UNCHANGED ON THESE SAMPLES: not expected to preserve the old function (see above), "
                "yet the shared outputs agree")
    return "changed, as expected for this surgery (reported, not judged)"


def result_text(result) -> str:
    parts = [plan_table(result.plan)]
    if result.notes:
        parts.append("\n".join(f"note: {n}" for n in result.notes))
    parts.append(verification_text(result.verification))
    return "\n\n".join(parts)


def inspect_text(d: dict) -> str:
    out = []
    for kind in ("inputs", "outputs"):
        for p in d[kind]:
            units = p["units"]
            u = "no unit axis" if units is None else f"axis {p['axis']}: {len(units)} units [{_short(units, 6)}]"
            out.append(f"{kind[:-1]} {p['name']!r} shape {p['shape']}: {u}")
    rows = []
    for layer in d["layers"]:
        shapes = ", ".join(f"{k} {v['shape']}" for k, v in layer["tensors"].items() if v["name"])
        n_in = "-" if layer["in_units"] is None else str(len(layer["in_units"]))
        rows.append([layer["id"], layer["kind"], layer["op"], n_in, str(len(layer["out_units"] or [])), shapes])
    out.append("")
    out.append(_table(rows, ["layer", "kind", "op", "in", "out", "tensors"]))
    return "\n".join(out)
