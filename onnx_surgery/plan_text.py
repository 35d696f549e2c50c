"""The plan as a table of text (what `Plan.__str__`, `--dry-run` and the report print): one place
for it below the plan, so that the plan value can print itself without reaching up to report."""

from __future__ import annotations


def table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    line = lambda r: "  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip()  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def units_text(u) -> str:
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
        rows.append([lp.id, lp.kind, status, paired_text(lp), units_text(inn), units_text(lp.units.get("out"))])
    out = [table(rows, ["layer", "kind", "status", "paired by", "input units", "output units"])]
    why = [
        f"  {lp.id} <- {lp.old.id} ({lp.paired_by}): {lp.pairing_why}"
        for lp in plan.layers
        if lp.paired_by in ("structure", "manual") or (lp.paired_by and lp.old.id != lp.id)
    ]
    if why:
        out.append(f"pairing ({getattr(plan, 'pairing', 'auto')}):\n" + "\n".join(why))
    port_lines = []
    for p in plan.ports:
        if p.status == "paired":
            extra = []
            if p.added:
                extra.append(f"{len(p.added)} new ({short_ids(p.added)})")
            if p.removed:
                extra.append(f"{len(p.removed)} removed ({short_ids(p.removed)})")
            ren = f" (old {p.old_name!r})" if p.old_name != p.name else ""
            port_lines.append(f"  {p.kind} {p.name!r}{ren}: {p.shared} shared units" + "".join(", " + e for e in extra))
        else:
            port_lines.append(f"  {p.kind} {p.name!r}: {p.status}")
    out.append("ports:\n" + "\n".join(port_lines))
    notes = [f"  {lp.id}: {n}" for lp in plan.layers for n in lp.notes] + [f"  {n}" for n in plan.notes]
    if notes:
        out.append("notes:\n" + "\n".join(notes))
    because = "\n" + "\n".join(f"  - {r}" for r in plan.reasons)
    if plan.expected_preserved:
        out.append(f"init {plan.init}: expected to preserve the old function on shared units")
    else:
        out.append(f"init {plan.init}: not expected to preserve the old function, because{because}")
    return "\n\n".join(out)


def paired_text(lp) -> str:
    """How a layer found its old partner, and the partner when its name differs."""
    if not lp.paired_by:
        return "-"
    return lp.paired_by if lp.old.id == lp.id else f"{lp.paired_by} ({lp.old.id})"


def short_ids(ids, n=4) -> str:
    return ", ".join(ids[:n]) + (", ..." if len(ids) > n else "")
