"""Human-readable text for plans, results and inspections."""

from __future__ import annotations

from .cuts import gib
from .plan_text import plan_table, short_ids, table

__all__ = ["plan_table", "verification_text", "result_text", "inspect_text"]


def verification_text(v) -> str:
    """The comparison and one verdict that agrees with the plan's expectation line: PRESERVED only when
    a preserving surgery's shared outputs agree on at least one compared unit."""
    if v is None:
        return "verification: skipped (--no-verify)"
    if v.skipped:
        return f"verification: nothing was checked: {v.skipped}\nverdict: NOT VERIFIED"
    lines = [f"verification ({v.samples} samples, seed {v.seed}; a: the new model's output, b: the old one's):"]
    if v.memory:
        lines.append(_memory_text(v.memory))
    for o in v.outputs:
        lines.append(
            f"  {o.name}: {o.compared} shared units, max abs diff {o.max_abs_diff:.3g}, "
            f"max rel diff {o.max_rel_diff:.3g}, ok where |a - b| <= {o.atol:g} + {o.rtol:g} * |b|: "
            f"{'ok' if o.ok else 'DIFFERS'}"
        )
    lines.append("verdict: " + _verdict(v))
    return "\n".join(lines)


def _memory_text(m: dict) -> str:
    """How the two models ran in the memory allowed (verify_blocks.Budget.as_dict)."""
    parts, rss = [], 0
    for which in ("old", "new"):
        r = m.get(which)
        if r is None:
            continue
        rss = max(rss, r.get("rss_peak") or 0)
        if r["blocks"] == 1:
            parts.append(f"{which} model whole ({gib(r['weight_bytes'])} of weights)")
        else:
            parts.append(
                f"{which} model as a chain of {r['blocks']} blocks (largest {r['largest_block']}, "
                f"about {gib(r['largest_block_bytes'])})"
            )
    limit = gib(m["max_memory"]) + (", the memory available" if m.get("default") else "")
    return f"  memory ({limit}): {'; '.join(parts)}" + (f"; peak RSS {gib(rss)}" if rss else "")


def _verdict(v) -> str:
    if not v.of_surgery:
        agree = "AGREE: the two models compute the same function on shared units"
        return agree if v.preserved else "DIFFER: the two models' shared outputs differ"
    if v.expected_preserved:
        kept = "PRESERVED: the new model computes the old function on shared units"
        return kept if v.preserved else "FAILED: expected to preserve, but the outputs differ"
    if v.preserved:
        return (
            "UNCHANGED ON THESE SAMPLES: not expected to preserve the old function (see above), "
            "yet the shared outputs agree"
        )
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
            u = "no unit axis" if units is None else f"axis {p['axis']}: {len(units)} units [{short_ids(units, 6)}]"
            out.append(f"{kind[:-1]} {p['name']!r} shape {p['shape']}: {u}")
    rows = []
    for layer in d["layers"]:
        shapes = ", ".join(f"{k} {v['shape']}" for k, v in layer["tensors"].items() if v["name"])
        n_in = "-" if layer["in_units"] is None else str(len(layer["in_units"]))
        rows.append([layer["id"], layer["kind"], layer["op"], n_in, str(len(layer["out_units"] or [])), shapes])
    out.append("")
    out.append(table(rows, ["layer", "kind", "op", "in", "out", "tensors"]))
    return "\n".join(out)
