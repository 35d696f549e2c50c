"""The zoo sweep (issue 21 item 3): real architectures from torchvision, timm and Hugging Face through
``converters.torch.export`` and ``onnx_surgery.surgery``, checked by an onnxruntime comparison of our own.

    python scripts/zoo.py [--zoo torchvision|timm|hf] [--only NAME,...] [--smoke] [--timeout S]

Each model runs in a child process (its memory is its own, a crash is a row). Per surgery the row says:
the export (ok, or the exporter's one-line message: never counted against the tool), the tool's
verdict, our own max abs diff on the shared units (the leading slice of every new output, for inputs
padded with zeros), the time. Writes benchmarks/zoo.json and benchmarks/ZOO.md (``--out`` to change).
"""

from __future__ import annotations

import argparse
import json
import re
import resource
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path[:0] = [str(HERE), str(ROOT)]

from zoo_cases import Case, Model, timm_models, torchvision_models  # noqa: E402
from zoo_hf import hf_models  # noqa: E402
from zoo_report import NOT_RUN, ZOOS, clean, load_now, markdown  # noqa: E402


def catalogue(zoos: list[str], smoke: bool) -> list[Model]:
    make = {"torchvision": torchvision_models, "timm": timm_models, "hf": hf_models}
    return [m for z in zoos for m in make[z](smoke)]


ANSI = re.compile(r"\x1b\[[0-9;]*m")


def one_line(exc: BaseException) -> str:
    """The first line of the error and of its root cause (the exporters wrap theirs in a generic first line)."""
    def first(e: BaseException) -> str:
        line = next((ln.strip() for ln in ANSI.sub("", str(e)).splitlines() if ln.strip()), "")
        return f"{type(e).__name__}: {line}"
    root = exc
    while root.__cause__ is not None:
        root = root.__cause__
    text = first(exc) if root is exc else f"{first(exc)[:150]} <- {first(root)}"
    return clean(text)[:300]


# --------------------------------------------------------------------------- child: one model

EXPORTERS = {"dynamo": (True, False), "legacy": (False, True)}   # the order tried
ORDER = EXPORTERS["dynamo"]


def export(module: Any, case: Case, new: bool, path: Path) -> str:
    """Export with the first exporter of ORDER, then the other; returns which worked."""
    from onnx_surgery.converters import torch as ct
    first: BaseException | None = None
    for dynamo in ORDER:
        try:
            ct.export(module, case.inputs(0, new), path, input_names=list(case.input_names),
                      output_names=["out"], dynamic_axes=case.dynamic_axes, dynamo=dynamo)
            return "dynamo" if dynamo else "legacy"
        except Exception as exc:   # noqa: BLE001 - any exporter failure is the exporter's row
            first = first or exc
    assert first is not None
    raise first


def run_onnx(path: Path, feeds: tuple) -> np.ndarray:
    import onnxruntime as ort
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    return sess.run(None, dict(zip(names, (f.numpy() for f in feeds), strict=False)))[0]


def own_comparison(old: Path, result: Path, case: Case) -> dict[str, Any]:
    """Old vs result on inputs the export never saw; new inputs padded with zeros, outputs sliced to the old."""
    x_old = case.inputs(1, False)
    x_new = case.inputs(1, True)
    padded = []
    for a, b in zip(x_old, x_new, strict=True):
        if a.shape != b.shape:
            b = b.zero_()
            b[tuple(slice(0, n) for n in a.shape)] = a
        else:
            b = a
        padded.append(b)
    ref = run_onnx(old, x_old)
    got = run_onnx(result, tuple(padded))
    got = got[tuple(slice(0, n) for n in ref.shape)]
    diff = np.abs(got.astype(np.float64) - ref)
    ok = bool(np.all(diff <= case.atol + case.atol * np.abs(ref)))
    return {"max_abs_diff": float(diff.max()), "agrees": ok, "compared": int(ref.size)}


def verdict(result: Any) -> str:
    v = result.verification
    if v is None or v.skipped:
        return f"not verified ({v.skipped if v else 'skipped'})"
    if v.preserved:
        return "PRESERVED"
    return "FAILED (expected, differs)" if v.expected_preserved else "not expected to preserve"


def run_case(case: Case, work: Path, shared: dict[str, tuple[Path, str]]) -> dict[str, Any]:
    """One surgery; ``shared`` holds the old exports of earlier cases by their old_key."""
    import onnx_surgery
    row: dict[str, Any] = {"surgery": case.surgery, "init": case.init}
    start = time.perf_counter()
    old_path, new_path, out_path = work / "old.onnx", work / "new.onnx", work / "result.onnx"
    try:
        if case.old_key and case.old_key in shared:
            old_path, row["exporter"] = shared[case.old_key]
        else:
            old = case.old()
            row["exporter"] = export(old, case, False, old_path)
            del old
            if case.old_key:
                shared[case.old_key] = (old_path, row["exporter"])
        new = case.new()
        export(new, case, True, new_path)
        del new
        row["export"] = "ok"
    except Exception as exc:   # noqa: BLE001
        row.update(export=f"failed: {one_line(exc)}", outcome="exporter failed")
        row["seconds"] = round(time.perf_counter() - start, 1)
        return row
    t0 = time.perf_counter()
    try:
        result = onnx_surgery.surgery(str(old_path), str(new_path), init=case.init, atol=case.atol, rtol=case.atol,
                                      progress=False)
        row["verdict"] = verdict(result)
        if row["verdict"] == "not expected to preserve" and result.plan.reasons:   # the plan's why, in one line
            more = len(result.plan.reasons) - 1
            row["verdict"] += f": {clean(result.plan.reasons[0])[:200]}" + (f" (and {more} more)" if more else "")
        v = result.verification
        row["tool_max_abs_diff"] = v.max_abs_diff if v is not None else None
        result.save(out_path)
    except onnx_surgery.SurgeryError as exc:
        row.update(verdict=f"refused: {one_line(exc)}", outcome="refused")
    except Exception as exc:   # noqa: BLE001 - a crash of the tool is its row
        row.update(verdict=f"crashed: {one_line(exc)}", outcome="crashed",
                   where=traceback.format_exc().strip().splitlines()[-3].strip())
    row["surgery_seconds"] = round(time.perf_counter() - t0, 1)
    if "outcome" not in row:
        try:
            row["own"] = own_comparison(old_path, out_path, case)
        except Exception as exc:   # noqa: BLE001
            row["own"] = {"error": one_line(exc)}
        row["outcome"] = outcome(row)
    row["seconds"] = round(time.perf_counter() - start, 1)
    return row


def outcome(row: dict[str, Any]) -> str:
    own = row.get("own", {})
    if row["verdict"] == "PRESERVED":
        return "preserved" if own.get("agrees") else "SILENT WRONG (tool PRESERVED, own comparison differs)"
    if row["verdict"].startswith("FAILED"):
        return "wrong (caught by the tool's verification)"
    return "not expected to preserve"


def child(zoo: str, name: str, smoke: bool, out: Path, exporter: str) -> None:
    global ORDER
    ORDER = EXPORTERS[exporter]
    import warnings
    warnings.filterwarnings("ignore")
    import torch
    torch.set_num_threads(2)
    model = next(m for m in catalogue([zoo], smoke) if m.name == name)
    rows: list[dict[str, Any]] = []
    shared: dict[str, tuple[Path, str]] = {}
    with tempfile.TemporaryDirectory(prefix="zoo-") as tmp:
        try:
            cases = model.cases(smoke)
        except Exception as exc:   # noqa: BLE001 - the library refused to build it
            cases, rows = [], [{"surgery": "-", "export": f"failed: build: {one_line(exc)}",
                                "outcome": "exporter failed"}]
        for i, case in enumerate(cases):
            work = Path(tmp) / str(i)
            work.mkdir()
            rows.append(run_case(case, work, shared))
            out.write_text(json.dumps({"rows": rows}))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out.write_text(json.dumps({"rows": rows, "peak_rss_mb": round(peak_mb)}))


# --------------------------------------------------------------------------- parent: the sweep

def run_model(model: Model, smoke: bool, timeout: float, deadline: float | None,
              exporter: str = "dynamo") -> dict[str, Any]:
    entry: dict[str, Any] = {"zoo": model.zoo, "model": model.name, "note": model.note}
    if deadline is not None and time.time() > deadline:
        return {**entry, "status": NOT_RUN, "rows": []}
    limit = timeout if deadline is None else max(1.0, min(timeout, deadline - time.time()))
    with tempfile.TemporaryDirectory(prefix="zoo-out-") as tmp:
        out = Path(tmp) / "rows.json"
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", model.zoo, model.name, str(out)]
        cmd += (["--smoke"] if smoke else []) + ["--exporter", exporter]
        start = time.perf_counter()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=limit)
            status = "ran" if proc.returncode == 0 else f"child exited {proc.returncode}: " + \
                (proc.stderr.strip().splitlines() or [""])[-1][:200]
            if proc.returncode == -9:   # SIGKILL with nothing said: on this machine, the kernel's OOM killer
                status = "child exited -9: killed, out of memory (the kernel's OOM killer; 24 GiB shared)"
        except subprocess.TimeoutExpired:
            status = f"timeout after {limit:.0f} s"
        data = json.loads(out.read_text()) if out.exists() and out.read_text() else {"rows": []}
    return {**entry, "status": status, "seconds": round(time.perf_counter() - start, 1), **data}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--zoo", action="append", choices=ZOOS, help="one zoo (repeatable); default all, in this order")
    ap.add_argument("--only", help="comma-separated model names")
    ap.add_argument("--smoke", action="store_true", help="a handful of small models at reduced depth")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per model")
    ap.add_argument("--exporter", choices=sorted(EXPORTERS), default="dynamo",
                    help="the torch exporter tried first (the other is tried when it fails); legacy is faster")
    ap.add_argument("--until", type=float, help="a UNIX time after which models are marked not run")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks", help="folder for zoo.json and ZOO.md")
    ap.add_argument("--render", action="store_true", help="only rewrite ZOO.md from zoo.json")
    ap.add_argument("--merge", action="store_true",
                    help="keep the rows of zoo.json for models not run now (a sweep run a subset at a time)")
    ap.add_argument("--child", nargs=3, metavar=("ZOO", "MODEL", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args.child[0], args.child[1], args.smoke, Path(args.child[2]), args.exporter)
        return 0
    if args.render:
        render(args.out)
        return 0
    zoos = args.zoo or list(ZOOS)
    models = catalogue(zoos, args.smoke)
    if args.only:
        wanted = set(args.only.split(","))
        models = [m for m in models if m.name in wanted]
    started, t0 = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), time.time()
    given = list(argv if argv is not None else sys.argv[1:])
    if "--until" in given:   # a deadline is this session's, not part of the command
        del given[given.index("--until"):given.index("--until") + 2]
    command = " ".join(["python scripts/zoo.py", *given])
    results: list[dict[str, Any]] = []
    args.out.mkdir(parents=True, exist_ok=True)
    before = json.loads((args.out / "zoo.json").read_text()) if args.merge and (args.out / "zoo.json").exists() else {}
    earlier = {(r["zoo"], r["model"]): r for r in before.get("results", [])}
    reruns: list[dict[str, str]] = []
    if before:   # the sweep's own command still regenerates it all; this run is listed below it
        base, reruns = reruns_of(before)
        reruns = [*reruns, {"started": started, "command": command}]
        command, started = base, before["started"].split(" and ")[0]
    for m in models:
        results.append(run_model(m, args.smoke, args.timeout, args.until, args.exporter))
        r = results[-1]
        print(f"{m.zoo} {m.name}: {r['status']} " + "; ".join(
            f"{c['surgery']}: {c.get('outcome')}" for c in r.get("rows", [])), flush=True)
        pending = [{"zoo": x.zoo, "model": x.name, "note": x.note, "status": NOT_RUN, "rows": []}
                   for x in models[len(results):]]
        now = results + pending
        if earlier:   # this run's rows replace the earlier ones of the same models, in the earlier order
            mine = {(r["zoo"], r["model"]): r for r in now}
            now = [mine.pop(key, row) for key, row in earlier.items()] + list(mine.values())
        (args.out / "zoo.json").write_text(json.dumps({"command": command, "started": started, "reruns": reruns,
                                                       "minutes": round(before.get("minutes", 0)
                                                                        + (time.time() - t0) / 60, 2),
                                                       "load": load_now(),   # sampled after each model
                                                       "results": now}, indent=1))
        render(args.out)
    return 0


def reruns_of(data: dict[str, Any]) -> tuple[str, list[dict[str, str]]]:
    """The sweep's own command and the subsets rerun with --merge since (a zoo.json written before the
    list existed kept them in its command, joined by '; rows rerun ... with ')."""
    base, *parts = data["command"].split("`; rows rerun ")
    older = [dict(zip(("started", "command"), part.split(" with `", 1), strict=True)) for part in parts]
    return base, older + list(data.get("reruns", []))


def render(out: Path) -> None:
    data = json.loads((out / "zoo.json").read_text())
    results = data["results"]
    ran = [r for r in results if r["status"] != NOT_RUN]
    minutes = data.get("minutes", sum(r.get("seconds", 0) for r in ran) / 60)
    command, reruns = reruns_of(data)
    (out / "ZOO.md").write_text(markdown(results, command, data["started"].split(" and ")[0], minutes,
                                         data.get("load"), reruns))


if __name__ == "__main__":
    sys.exit(main())
