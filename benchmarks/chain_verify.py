"""Verification in bounded memory (issue 23): the external-data pair verified as a chain of blocks.

    python benchmarks/chain_verify.py            # the 1.1B-parameter pair (4.44 GB new model); ~14 GB in --work
    python benchmarks/chain_verify.py --smoke    # a 1024-wide pair, seconds (CI: tests/test_benchmarks_smoke.py)

The pair is run.py's external-data pair (models.mlp_pair, width 16384, five hidden layers, the second
1024 units wider in the new model), built in --work (default: a folder under /tmp, removed after).
Measured as subprocesses (wall time; peak RSS from /usr/bin/time; measure.run_measured), each after a
sync, one at a time:

  whole     onnx-surgery OLD NEW -o OUT --report R               each model in one session (as before)
  blocks    the same with --max-memory 1.2G                      each model as a chain of blocks, a layer each
  chained   the same with --max-memory 1G                        and the widest Gemms (1.06 GiB) in two slabs
  verify    onnx-surgery verify OLD OUT --max-memory 1G          the written model, chained, on its own
  limited   the surgery under `prlimit --data=2GiB` (RLIMIT_DATA: the process may allocate at most
            2 GiB, less than half the new model), with the default budget, which reads that limit;
            and once forced whole (--max-memory 64G), which cannot fit (smoke: not run)

The model files are memory-mapped, so their pages are page cache the kernel can take back, not memory
the process allocates: the limit bounds what verification computes (the widened matrices) and holds.
The figures go to chain_verify.json beside the report and to the section of RESULTS.md between the
`<!-- chain-verify -->` markers, which run.py keeps when it rewrites the rest.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from measure import remove_model, run_measured, settle  # noqa: E402

import models  # noqa: E402

GiB = 2**30
START, END = "<!-- chain-verify -->", "<!-- /chain-verify -->"


def command(*args: str) -> list[str]:
    exe = shutil.which("onnx-surgery")
    return ([exe] if exe else [sys.executable, "-m", "onnx_surgery"]) + list(args)


def measure(name: str, cmd: list[str], work: Path, report: Path | None = None) -> dict:
    """One run: wall, peak RSS, exit code, load average after it, and the verification it reports."""
    settle()
    r = run_measured(cmd, work / f"{name}.log")
    r["load"] = os.getloadavg()[0]
    r["cmd"] = " ".join(Path(c).name if os.sep in c else c for c in cmd)
    log = (work / f"{name}.log").read_text(errors="replace").strip().splitlines()
    r["last_line"] = log[-1][:300] if log else ""
    if report is not None and report.exists() and r["rc"] in (0, 3):
        d = json.loads(report.read_text())
        v = d.get("verification", d)
        r["verify_s"] = d.get("timings", {}).get("verify", sum(v.get("timings", {}).values()))
        r["verification"] = {k: v.get(k) for k in ("preserved", "max_abs_diff", "max_rel_diff", "memory")}
        r["outputs"] = [(o["name"], o["max_abs_diff"], o["max_rel_diff"], o["ok"]) for o in v["outputs"]]
        report.unlink()
    return r


def run(work: Path, smoke: bool, budget: str, blocks_budget: str, limit: int) -> dict:
    width = 1024 if smoke else 16384
    old, new = models.mlp_pair(work / "ext", width, depth=5, widen=width // 16, external=True, name="ext")
    out, report = work / "out.onnx", work / "report.json"
    res: dict = {"width": width, "budget": budget, "blocks_budget": blocks_budget, "limit": limit,
                 "new_bytes": models.files_bytes(new)}
    surgery = [str(old), str(new), "-o", str(out), "--quiet", "--report", str(report)]
    res["whole"] = measure("whole", command(*surgery), work, report)
    remove_model(out)
    res["blocks"] = measure("blocks", command(*surgery, "--max-memory", blocks_budget), work, report)
    remove_model(out)
    res["chained"] = measure("chained", command(*surgery, "--max-memory", budget), work, report)
    r = measure("verify", command("verify", str(old), str(out), "--max-memory", budget, "--json"), work)
    r["verification"] = None
    text = (work / "verify.log").read_text()
    if r["rc"] in (0, 1) and "{" in text:
        v = json.loads(text[text.index("{") :])
        r["verify_s"] = sum(v["timings"].values())
        r["verification"] = {k: v.get(k) for k in ("preserved", "max_abs_diff", "max_rel_diff", "memory")}
        r["outputs"] = [(o["name"], o["max_abs_diff"], o["max_rel_diff"], o["ok"]) for o in v["outputs"]]
    res["verify"] = r
    remove_model(out)
    limited = ["prlimit", f"--data={limit}", "--"]
    res["limited"] = measure("limited", limited + command(*surgery), work, report)
    remove_model(out)
    if not smoke:
        res["limited_whole"] = measure("limited_whole", limited + command(*surgery, "--max-memory", "64G"), work, report)
        remove_model(out)
    return res


def gib(n: float) -> str:
    return f"{n / GiB:.2f} GiB"


def row(label: str, r: dict) -> str:
    v = r.get("verification") or {}
    mem = v.get("memory") or {}
    blocks = "/".join(str(mem[w]["blocks"]) for w in ("old", "new") if w in mem) or "1/1"
    verdict = (f"preserved {v.get('preserved')}, max diff {v.get('max_abs_diff', 0):.3g}"
               if v else f"exit {r['rc']}: {r['last_line']}")
    return (f"| {label} | `{r['cmd']}` | {r['wall']:.2f} s | {r.get('verify_s', float('nan')):.2f} s | "
            f"{gib(r['rss'])} | {blocks} | {verdict} | {r['load']:.1f} |")


def section(res: dict) -> str:
    whole, chained = res["whole"], res["chained"]
    ratio = chained.get("verify_s", float("nan")) / whole.get("verify_s", float("nan"))
    same = all(res[k].get("outputs") == whole.get("outputs") for k in ("blocks", "chained", "verify"))
    limited = res["limited"]
    lines = [
        START,
        "## Verification in bounded memory (`--max-memory`)",
        "",
        f"Generated by `python benchmarks/chain_verify.py{' --smoke' if res['width'] < 16384 else ''}` on "
        f"{time.strftime('%Y-%m-%d')}: run.py's external-data pair (width {res['width']}, new model "
        f"{res['new_bytes'] / 1e9:.2f} GB on disk), each command once, in a fresh process after a `sync`; peak RSS "
        "from `/usr/bin/time`; *verification* is the command's own `timings.verify` (`verify`: the sum of its "
        "steps); *blocks* old/new is how many sub-graphs each model ran as; load average after each run.",
        "",
        "| run | command | wall | verification | peak RSS | blocks | verdict | load |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        row("whole (as before)", whole),
        row("chained, a layer per block", res["blocks"]),
        row("chained, the widest layers in slabs of rows", chained),
        row("verify command, chained", res["verify"]),
        row(f"under `prlimit --data={res['limit']}` ({gib(res['limit'])})", limited),
    ]
    if "limited_whole" in res:
        lines.append(row("the same, forced whole", res["limited_whole"]))
    lines += [
        "",
        "| goal | figure | verdict |",
        "| --- | --- | --- |",
        f"| peak memory of the chained surgery with verification <= 1.2 GiB (`--max-memory {res['budget']}`) | "
        f"{gib(chained['rss'])} (a layer per block, `{res['blocks_budget']}`: {gib(res['blocks']['rss'])}) | "
        f"{'met' if chained['rss'] <= 1.2 * GiB else '**missed**'} |",
        f"| chained verification time <= 1.2x the whole-model one | {chained.get('verify_s', 0):.2f} s vs "
        f"{whole.get('verify_s', 0):.2f} s: {ratio:.2f}x | {'met' if ratio <= 1.2 else '**missed**'} |",
        f"| the same verdict and max differences, to the last bit | {'identical' if same else 'DIFFERENT'} | "
        f"{'met' if same else '**missed**'} |",
        f"| a new model larger than the memory allowed ({res['new_bytes'] / 1e9:.2f} GB > {gib(res['limit'])}), "
        f"verified to the end | exit {limited['rc']}, {gib(limited['rss'])} peak | "
        f"{'met' if limited['rc'] == 0 and (limited.get('verification') or {}).get('preserved') else '**missed**'} |",
        "",
        "The chain cuts each model between its layers (a Gemm and its activation per block here; the widest, "
        "fc1 and fc2 of the new model, are 16384 x 17408 float matrices of 1.06 GiB). With `--max-memory 1.2G` "
        "a block holds one such matrix whole, so the peak is that matrix plus the process itself (interpreter, "
        "onnxruntime, numpy and both models' graphs, about 0.14 GiB): the floor of cutting between layers. "
        "With `1G` a Gemm whose weight does not fit runs on even slabs of its weight's rows (at least 512 rows "
        "each: onnxruntime's kernel then computes every unit as in the whole node, to the bit), so one slab "
        "is in memory at a time. A block's session is built with only its weights (mapped from the model's "
        "files, or, for a widened matrix, computed in 4 MiB pieces into one buffer), run on the samples, "
        "and dropped with its pages before the next. Saving then computes the widened matrices again (the "
        "whole-model run keeps them from verification for saving), work the chained surgery's wall time "
        "includes; on this run it is within the noise of the machine's load. The limited run sets RLIMIT_DATA, the memory the process "
        "may allocate; the model files themselves are mapped (page cache the kernel can reclaim), so the "
        "limit bounds what verification computes and holds; the default budget reads it and chains.",
        END,
    ]
    return "\n".join(lines)


def merge(text: str, part: str) -> str:
    """RESULTS.md with its chain-verify section replaced by `part` (appended when there is none)."""
    if START in text and END in text:
        return text[: text.index(START)] + part + text[text.index(END) + len(END) :]
    return text.rstrip("\n") + "\n\n" + part + "\n"


def kept_section(text: str) -> str:
    """The chain-verify section of an earlier RESULTS.md ('' when there is none): run.py keeps it."""
    if START in text and END in text:
        return text[text.index(START) : text.index(END) + len(END)]
    return ""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true", help="a 1024-wide pair, seconds")
    ap.add_argument("--work", type=Path, default=None, help="where the models are built (default: under /tmp)")
    ap.add_argument("--out", type=Path, default=None, help="the report (default benchmarks/RESULTS.md; smoke: in --work)")
    ap.add_argument("--budget", default=None,
                    help="--max-memory of the chained runs (default 1G: the widest Gemms in two slabs; smoke 3M)")
    ap.add_argument("--blocks-budget", default=None,
                    help="--max-memory of the run with a layer per block (default 1.2G; smoke 6M)")
    ap.add_argument("--limit", type=int, default=2 * GiB, help="RLIMIT_DATA of the limited run (default 2 GiB)")
    ap.add_argument("--keep", action="store_true", help="keep the built models")
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="chain-verify-", dir="/tmp"))
    work.mkdir(parents=True, exist_ok=True)
    out_md = args.out or (work / "RESULTS.md" if args.smoke else HERE / "RESULTS.md")
    try:
        res = run(work, args.smoke, args.budget or ("3M" if args.smoke else "1G"),
                  args.blocks_budget or ("6M" if args.smoke else "1.2G"), args.limit)
    finally:
        if not args.keep:
            shutil.rmtree(work / "ext", ignore_errors=True)
    (out_md.parent / "chain_verify.json").write_text(json.dumps(res, indent=1, default=str))
    out_md.write_text(merge(out_md.read_text() if out_md.exists() else "", section(res)))
    print(section(res))
    if args.work is None and not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
