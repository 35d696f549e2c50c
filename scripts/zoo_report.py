"""benchmarks/ZOO.md from the zoo sweep's rows: a table per zoo, the counts, and the failures grouped by
cause (the next session's work list)."""

from __future__ import annotations

import os
import platform
import re
from typing import Any

ZOOS = ("torchvision", "timm", "hf")
NOT_RUN = "not run this session"
TMP = re.compile(r"/tmp/zoo-[^/ ]+/\d+/")
QUOTED = re.compile(r"'[^']*'")


def clean(text: str) -> str:
    """A message without the child's temporary folder (old.onnx, new.onnx are what the row means)."""
    return TMP.sub("", text)


def load_now() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


def machine(load: str | None = None) -> str:
    load = load or load_now()
    return f"{platform.node() or 'host'}: {os.cpu_count()} cores, Python {platform.python_version()}, " \
           f"load average (1, 5, 15 min) {load}"


def surgeries(r: dict[str, Any]) -> list[dict[str, Any]]:
    """A model's surgery rows; a model that did not finish them all has a last row saying why."""
    rows = list(r.get("rows") or [])
    if r["status"] != "ran":
        rows.append({"surgery": "(rest)" if rows else "-", "outcome": r["status"]})
    return rows


def outcome_key(c: dict[str, Any]) -> str:
    out = c.get("outcome", "-")
    if out.startswith("timeout") or out.startswith("child exited"):
        return "timeout or crash of the child"
    return out.split(" (")[0]


def counts(rows: list[dict[str, Any]]) -> str:
    tally: dict[str, int] = {}
    ran = [r for r in rows if r["status"] != NOT_RUN]
    for r in ran:
        for c in surgeries(r):
            tally[outcome_key(c)] = tally.get(outcome_key(c), 0) + 1
    models = len(ran)
    return f"{models} of {len(rows)} models run" + ("; surgeries: " if tally else "") + \
        ", ".join(f"{k} {v}" for k, v in sorted(tally.items()))


def reason(c: dict[str, Any]) -> str | None:
    out = c.get("outcome", "")
    if out == "exporter failed":
        return "exporter: " + clean(c["export"].removeprefix("failed: "))
    if out in ("refused", "crashed"):
        return f"tool {out}: " + clean(c["verdict"].split(": ", 1)[1])
    if out.startswith(("wrong", "SILENT")):
        return f"{out}: max abs diff {c.get('tool_max_abs_diff')}"
    if out.startswith(("timeout", "child exited")):
        return out
    if out == "not expected to preserve" and ": " in c.get("verdict", ""):
        return "plan: " + clean(c["verdict"])
    return None


def causes(rows: list[dict[str, Any]]) -> list[str]:
    """Failures grouped by their message with the quoted names blanked: one line per cause."""
    groups: dict[str, list[str]] = {}
    example: dict[str, str] = {}
    for r in rows:
        for c in surgeries(r):
            why = reason(c)
            if why is None:
                continue
            key = QUOTED.sub("'…'", why)
            groups.setdefault(key, []).append(f"{r['model']} ({c['surgery']})")
            example.setdefault(key, why)
    ordered = sorted(groups.items(), key=lambda kv: -len(kv[1]))
    return [f"- {len(v)}x {example[k]}  \n  {', '.join(v)}" for k, v in ordered]


def table(rows: list[dict[str, Any]]) -> list[str]:
    lines = ["| model | surgery | export | verdict | own max abs diff | outcome | s | peak MB |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        label = r["model"] + (f" ({r['note']})" if r.get("note") else "")
        for c in surgeries(r):
            own = c.get("own", {})
            diff = f"{own['max_abs_diff']:.3g}" if "max_abs_diff" in own else own.get("error", "-")
            export = c.get("export", "-")
            if export == "ok" and c.get("exporter"):
                export = f"ok ({c['exporter']})"
            cells = [label, c["surgery"], clean(export), clean(c.get("verdict", "-")), diff,
                     c.get("outcome", "-"), str(c.get("seconds", "")), str(r.get("peak_rss_mb", ""))]
            lines.append("| " + " | ".join(x.replace("|", "\\|") for x in cells) + " |")
    return lines


def markdown(results: list[dict[str, Any]], command: str, started: str, minutes: float,
             load: str | None = None, reruns: list[dict[str, str]] | None = None) -> str:
    ran = [r for r in results if r["status"] != NOT_RUN]
    since = [f"- {r['started']}: `{r['command']}`" for r in reruns or []]
    lines = ["# The zoo sweep", "",
             "Real architectures built from their libraries' constructors with random weights (nothing "
             "downloads), exported with `converters.torch.export` (dynamo, then the legacy exporter if it "
             "fails), through `onnx_surgery.surgery`, and compared by the sweep's own onnxruntime run of old "
             "against result on the shared units (new inputs zero, new outputs sliced to the old). An exporter "
             "failure is the exporter's row, never the tool's; `SILENT WRONG` (the tool says PRESERVED, the "
             "own comparison differs) is the one outcome the sweep must never show. Time is per surgery "
             "(both exports, surgery with verification, own comparison); peak MB is the model's child process. "
             "Every parameter a constructor starts constant (torchvision's ViT head and class token at zero, "
             "norms at one) gets noise of 0.05 (`zoo_cases.trained_looking`), so that the own comparison does "
             "not compare zeros with zeros; rows run before 2026-12-17 18:35 UTC kept the constructors' values.",
             "", f"Regenerate: `{command}` (`--zoo`, `--only`, `--smoke`, `--timeout`; `--render` rewrites this "
             "file from benchmarks/zoo.json; `--exporter legacy` tries the legacy exporter first, the "
             "rows say which exporter each export took)", "",
             *(["Rows rerun since, a subset at a time with `--merge` (the last run of a model is its row):", "",
                *since, ""] if since else []),
             f"Run {started} first, on {machine(load)}, shared with other work, under `nice -n 19`: "
             f"{len(ran)} models in {minutes:.1f} min ({len(ran) / max(minutes, 1e-9):.2f} models/min). "
             f"Rows marked `{NOT_RUN}` are the ones the session's time did not reach.", ""]
    for zoo in ZOOS:
        rows = [r for r in results if r["zoo"] == zoo]
        if not rows:
            continue
        lines += [f"## {zoo}", "", counts(rows), ""]
        why = causes(rows)
        if why:
            lines += ["Failures by cause:", "", *why, ""]
        lines += [*table(rows), ""]
    return "\n".join(lines)
