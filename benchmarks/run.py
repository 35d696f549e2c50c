"""Scale benchmark: onnx-surgery against the floor of reading two models and writing one.

    python benchmarks/run.py            # the full run (about half an hour; ~20 GB of disk under benchmarks/work/)
    python benchmarks/run.py --smoke    # tiny models, under a minute (CI: tests/test_benchmarks_smoke.py)

Every model is built here (onnx.helper + numpy, see models.py). For each pair, in the same run
and on the same files, it measures as subprocesses (wall time, and peak RSS from os.wait4):

  floor      python: onnx.load(old); onnx.load(new); onnx.save(new, out). For external data:
             both model files parsed, the old data file read, the new data file copied to out.
  surgery    onnx-surgery OLD NEW -o OUT --no-verify
  +verify    onnx-surgery OLD NEW -o OUT (onnxruntime runs both models)

and planning (loading excluded: reading layers, propagating unit ids, pairing) from the
command's --report timings. Results go to benchmarks/RESULTS.md and benchmarks/scaling.png.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import models  # noqa: E402
from measure import floor_cmd, remove_model, run_measured, settle  # noqa: E402

GiB = 2**30
EXT_DEPTH = 5   # hidden layers of the MLPs: four square width x width matrices between them


def _fsync_path(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def floor_main(old: str, new: str, out: str, external: bool, durable: bool = False) -> None:
    """The floor of a surgery: read both models, write one, with onnx alone (durable: and fsync it)."""
    import onnx
    if not external:
        onnx.load(old)
        m = onnx.load(new)
        onnx.save(m, out)
        if durable:
            _fsync_path(out)
        return
    onnx.load(old, load_external_data=False)
    m = onnx.load(new, load_external_data=False)
    buf = bytearray(1 << 24)
    with open(old + ".data", "rb", buffering=0) as fh:   # read the old tensors
        while fh.readinto(buf):
            pass
    shutil.copyfile(new + ".data", out + ".data")        # and carry the new ones to the output
    name = Path(out).name + ".data"
    for t in m.graph.initializer:
        for e in t.external_data:
            if e.key == "location":
                e.value = name
    with open(out, "wb") as fh:
        fh.write(m.SerializeToString())
    if durable:
        _fsync_path(out + ".data")
        _fsync_path(out)


def nofsync_main(argv: list[str]) -> int:
    """The command itself with os.fsync a no-op: a diagnostic of what durability costs (not a mode of the tool)."""
    os.fsync = lambda fd: None
    from onnx_surgery.cli import main as cli_main
    return cli_main(argv)


def surgery_cmd(old: Path, new: Path, out: Path, verify: bool, report: Path, fsync: bool = True) -> list[str]:
    exe = shutil.which("onnx-surgery")
    base = [exe] if exe else [sys.executable, "-m", "onnx_surgery"]
    if not fsync:
        base = [sys.executable, str(HERE / "run.py"), "_nofsync"]
    return base + [str(old), str(new), "-o", str(out), "--quiet", "--report", str(report)] + ([] if verify else ["--no-verify"])


def measure_pair(name: str, old: Path, new: Path, work: Path, repeat: int, verify: bool = True,
                 floor: bool = True, extra: bool = True) -> dict:
    """extra: also the floor + fsync and (with verify) the tool with fsync off."""
    external = Path(str(new) + ".data").exists()
    out = work / f"{name}.out.onnx"
    report = work / f"{name}.report.json"
    runs = {"floor": [], "durable": [], "surgery": [], "nofsync": [], "verify": []}
    timings = []
    for _ in range(repeat):
        if floor:
            settle()
            r = run_measured(floor_cmd(old, new, out, external), work / f"{name}.floor.log")
            assert r["rc"] == 0, f"floor failed: see {work / (name + '.floor.log')}"
            runs["floor"].append(r)
            remove_model(out)
        if floor and extra:
            settle()
            r = run_measured(floor_cmd(old, new, out, external, durable=True), work / f"{name}.floor.log")
            assert r["rc"] == 0, f"floor failed: see {work / (name + '.floor.log')}"
            runs["durable"].append(r)
            remove_model(out)
        if floor and verify and extra:   # the three pairs: also the tool without fsync, to show what durability costs
            settle()
            r = run_measured(surgery_cmd(old, new, out, False, report, fsync=False), work / f"{name}.nofsync.log")
            assert r["rc"] == 0, f"surgery failed: see {work / (name + '.nofsync.log')}"
            runs["nofsync"].append(r)
            remove_model(out)
        settle()
        r = run_measured(surgery_cmd(old, new, out, False, report), work / f"{name}.surgery.log")
        assert r["rc"] == 0, f"surgery failed: see {work / (name + '.surgery.log')}"
        runs["surgery"].append(r)
        timings.append(json.loads(report.read_text())["timings"])
        remove_model(out)
        if verify:
            settle()
            r = run_measured(surgery_cmd(old, new, out, True, report), work / f"{name}.verify.log")
            assert r["rc"] == 0, f"surgery with verification failed: see {work / (name + '.verify.log')}"
            rep = json.loads(report.read_text())
            r["preserved"] = rep["verification"]["preserved"]
            r["max_abs_diff"] = rep["verification"]["max_abs_diff"]
            r["samples"] = rep["verification"]["samples"]
            r["steps"] = rep["verification"].get("timings", {})
            r["timings"] = rep["timings"]
            runs["verify"].append(r)
            remove_model(out)
    settle()

    def med(rs, key):  # noqa: E306
        return statistics.median(r[key] for r in rs) if rs else None

    result = {"name": name, "old_bytes": models.files_bytes(old), "new_bytes": models.files_bytes(new),
              "external": external, "repeat": repeat}
    for k, rs in runs.items():
        result[k] = {"wall": med(rs, "wall"), "rss": med(rs, "rss"), "all_wall": [round(r["wall"], 3) for r in rs]} if rs else None
    if runs["verify"]:
        result["verify"]["preserved"] = all(r["preserved"] for r in runs["verify"])
        result["verify"]["max_abs_diff"] = max(r["max_abs_diff"] for r in runs["verify"])
        result["verify"]["onnxruntime"] = statistics.median(r["timings"].get("verify", 0) for r in runs["verify"])
        result["verify"]["samples"] = runs["verify"][0]["samples"]
        steps = {k for r in runs["verify"] for k in r["steps"]}
        result["verify"]["steps"] = {k: statistics.median(r["steps"].get(k, 0) for r in runs["verify"]) for k in steps}
        result["verify"]["save"] = statistics.median(r["timings"].get("save", 0) for r in runs["verify"])
    result["timings"] = {k: statistics.median(t.get(k, 0) for t in timings) for k in timings[0]}
    result["load"] = os.getloadavg()[0]   # the machine's load while it ran (1-minute average at the end)
    return result


# -- onnx_ir against protobuf --------------------------------------------------------------

LOADERS = {   # (imports, timed body)
    "protobuf": ("import onnx; from onnx import numpy_helper as nh",
                 "m = onnx.load(P)\n"
                 "s = sum(float(nh.to_array(t).reshape(-1)[-1]) for t in m.graph.initializer)"),
    "onnx_ir": ("import onnx, onnx_ir as ir",
                "m = ir.load(P)\n"
                "s = sum(float(v.const_value.numpy().reshape(-1)[-1]) for v in m.graph.initializers.values())"),
    "onnx-surgery (mapped)": ("from onnx_surgery import io; from onnx_surgery.graph import tensor_array",
                              "d = io.MappedData(); m = io.load(P, mapped=d)\n"
                              "s = sum(float((d[t.name] if t.name in d else tensor_array(t)).reshape(-1)[-1]) for t in m.graph.initializer)"),
}


def measure_loaders(path: Path, work: Path, repeat: int) -> dict:
    """Time to load a model and read one value of every tensor (so each payload is reached)."""
    out = {}
    for name, (imports, body) in LOADERS.items():
        code = ("import time, sys\n" + imports + "\nP = sys.argv[1]\nt0 = time.perf_counter()\n" + body +
                "\nprint(time.perf_counter() - t0)")
        walls, inner, rss = [], [], []
        for _ in range(repeat):
            log = work / "loader.log"
            r = run_measured([sys.executable, "-c", code, str(path)], log)
            if r["rc"] != 0:
                out[name] = {"error": log.read_text().strip().splitlines()[-1][:200]}
                break
            walls.append(r["wall"])
            rss.append(r["rss"])
            inner.append(float(log.read_text().split()[-1]))
        else:
            out[name] = {"load": statistics.median(inner), "wall": statistics.median(walls), "rss": statistics.median(rss)}
    return out


# -- the report -----------------------------------------------------------------------------

def gb(n):
    return f"{n / 1e9:.2f} GB" if n >= 1e8 else f"{n / 1e6:.1f} MB"


def gib(n):
    return f"{n / GiB:.2f} GiB"


def s(x):
    return "-" if x is None else (f"{x:.2f} s" if x >= 0.1 else f"{x * 1000:.0f} ms")


def ok(flag: bool) -> str:
    return "met" if flag else "**missed**"


def wr(x) -> str:
    return "-" if not x else f"{s(x['wall'])}, {gib(x['rss'])}"


def pair_table(results: list[dict]) -> str:
    rows = ["| pair | params | old + new on disk | floor | floor + fsync | surgery --no-verify | (diagnostic: same, fsync off) "
            "| surgery with verification | planning | load average |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        fl, su, ve = r["floor"], r["surgery"], r["verify"]
        rows.append(f"| {r['title']} | {r['params'] / 1e6:.1f}M | {gb(r['old_bytes'] + r['new_bytes'])} | "
                    f"{wr(fl)} | {wr(r.get('durable'))} | {wr(su)} | {wr(r.get('nofsync'))} | "
                    + (f"{s(ve['wall'])}, {gib(ve['rss'])} (verification {s(ve['onnxruntime'])}; "
                       f"{'preserved' if ve['preserved'] else 'DIFFERS'}, max diff {ve['max_abs_diff']:.2g})" if ve else "-")
                    + f" | {s(r['timings'].get('plan'))} | {r.get('load', 0):.1f} |")
    return "\n".join(rows)


def goals_table(byname: dict) -> str:
    rows = ["| goal | figure | verdict |", "| --- | --- | --- |"]

    def ratio_row(label, num, den, limit, what=("", "")):
        ratio = num / den
        rows.append(f"| {label} | {s(num)}{what[0]} vs {s(den)}{what[1]}: {ratio:.2f}x | {ok(ratio <= limit)} |")

    five, cnn, ext = byname.get("five"), byname.get("cnn"), byname.get("ext")
    for key, limit in (("five", 2.5), ("cnn", 2.0)):
        r = byname.get(key)
        if r and r.get("verify"):
            ratio_row(f"{r['title']}: surgery with verification <= {limit}x without", r["verify"]["wall"],
                      r["surgery"]["wall"], limit)
    if ext:
        ratio_row("external-data pair: surgery --no-verify <= 1.2x the copy of the data files", ext["surgery"]["wall"],
                  ext["floor"]["wall"], 1.2)
        if ext.get("durable"):
            ratio_row("(the same against the copy + fsync)", ext["surgery"]["wall"], ext["durable"]["wall"], 1.2)
        if ext.get("nofsync"):
            ratio_row("(diagnostic: the tool with fsync off against the copy)", ext["nofsync"]["wall"], ext["floor"]["wall"], 1.2)
        if ext.get("verify"):
            rss, size = ext["verify"]["rss"], ext["new_bytes"]
            rows.append(f"| external-data pair: peak memory with verification <= 1.2x the new model on disk ({gb(1.2 * size)}) | "
                        f"{gb(rss)} ({gib(rss)}) = {rss / size:.2f}x | {ok(rss <= 1.2 * size)} |")
        rss = ext["surgery"]["rss"]
        rows.append(f"| external-data pair: peak memory < 1 GiB (--no-verify) | {gib(rss)} | {ok(rss < GiB)} |")
    if five:
        ratio_row("159M pair: surgery time <= 1.5x the floor", five["surgery"]["wall"], five["floor"]["wall"], 1.5)
        if five.get("durable"):
            ratio_row("(the same against the floor + fsync)", five["surgery"]["wall"], five["durable"]["wall"], 1.5)
        plan = five["timings"]["plan"]
        rows.append(f"| 159M pair: planning < 1 s | {s(plan)} | {ok(plan < 1)} |")
    for r in (five, cnn):
        if not r:
            continue
        inputs = r["old_bytes"] + r["new_bytes"]
        for mode, label in (("surgery", "--no-verify"), ("verify", "with verification")):
            if r.get(mode):
                rss = r[mode]["rss"]
                rows.append(f"| {r['title']}: peak memory <= 2x the two inputs ({gb(2 * inputs)}), {label} | "
                            f"{gb(rss)} = {rss / inputs:.2f}x the inputs | {ok(rss <= 2 * inputs)} |")
    return "\n".join(rows)


def verify_table(results: list[dict]) -> str:
    """Where a verification's time goes (the command's --report timings, median, seconds)."""
    keys = [("feeds", "samples built"), ("session", "sessions (both)"), ("run", "runs (both)"),
            ("weights", "remapped tensors computed"), ("compare", "comparison")]
    rows = ["| pair | samples | " + " | ".join(k[1] for k in keys) + " | verification | save | process: with / without |",
            "| --- | --- |" + " --- |" * (len(keys) + 3)]
    for r in results:
        ve = r.get("verify")
        if not ve or "steps" not in ve:
            continue
        st = ve["steps"]
        rows.append(f"| {r['title']} | {ve['samples']} | " + " | ".join(s(st.get(k)) for k, _ in keys)
                    + f" | {s(ve['onnxruntime'])} | {s(ve['save'])} | {s(ve['wall'])} / {s(r['surgery']['wall'])} "
                      f"= {ve['wall'] / r['surgery']['wall']:.2f}x |")
    return "\n".join(rows)


def loaders_table(loads: dict) -> str:
    rows = ["| model | loader | load + touch every tensor (in process) | process wall | peak RSS |",
            "| --- | --- | --- | --- | --- |"]
    for model, res in loads.items():
        for name, r in res.items():
            if "error" in r:
                rows.append(f"| {model} | {name} | failed: {r['error']} | | |")
            else:
                rows.append(f"| {model} | {name} | {s(r['load'])} | {s(r['wall'])} | {gib(r['rss'])} |")
    return "\n".join(rows)


def scaling_table(points: list[dict]) -> str:
    rows = ["| params | old + new on disk | external data | floor | surgery --no-verify | surgery / floor | peak RSS / inputs |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    for p in points:
        inputs = p["old_bytes"] + p["new_bytes"]
        fl, su = p["floor"], p["surgery"]
        rows.append(f"| {p['params'] / 1e6:,.1f}M | {gb(inputs)} | {'yes' if p['external'] else 'no'} | "
                    f"{s(fl['wall'])}, {gib(fl['rss'])} | {s(su['wall'])}, {gib(su['rss'])} | "
                    f"{su['wall'] / fl['wall']:.2f}x | {su['rss'] / inputs:.2f}x |")
    return "\n".join(rows)


def plot(points: list[dict], path: Path) -> bool:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    x = [p["params"] for p in points]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.loglog(x, [p["surgery"]["wall"] for p in points], "o-", label="onnx-surgery --no-verify")
    a.loglog(x, [p["floor"]["wall"] for p in points], "s--", label="floor (onnx load x2 + save / copy)")
    if all(p.get("durable") for p in points):
        a.loglog(x, [p["durable"]["wall"] for p in points], "^:", label="floor + fsync")
    a.set_xlabel("parameters (new model)")
    a.set_ylabel("wall time (s)")
    a.set_title("time")
    a.grid(True, which="both", alpha=0.3)
    a.legend()
    b.loglog(x, [p["surgery"]["rss"] / GiB for p in points], "o-", label="onnx-surgery --no-verify")
    b.loglog(x, [p["floor"]["rss"] / GiB for p in points], "s--", label="floor")
    b.loglog(x, [(p["old_bytes"] + p["new_bytes"]) / GiB for p in points], ":", color="grey", label="bytes of the two inputs")
    b.axhline(1.0, color="red", lw=0.8, alpha=0.5)
    b.set_xlabel("parameters (new model)")
    b.set_ylabel("peak RSS (GiB)")
    b.set_title("memory")
    b.grid(True, which="both", alpha=0.3)
    b.legend()
    fig.suptitle("onnx-surgery against model size (MLP, one hidden layer widened by 1/16)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def machine() -> str:
    import numpy
    import onnx
    import onnxruntime
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    return (f"{platform.machine()}, {os.cpu_count()} cores, {mem / GiB:.0f} GiB RAM, Python {platform.python_version()}, "
            f"onnx {onnx.__version__}, onnxruntime {onnxruntime.__version__}, numpy {numpy.__version__}")


TEMPLATE = """# onnx-surgery at scale

Generated by `python benchmarks/run.py{args}` on {date} ({machine}).
Every model is built by the benchmark (`benchmarks/models.py`, onnx.helper + numpy); every figure
is the median of {repeat} run(s) (the two largest scaling points: fewer),
each a separate process measured from outside (wall time; peak RSS from `/usr/bin/time`), the floor
and the tool alternating on the same files; dirty pages are written back (`sync`) before each run
so that no run pays for the previous one's writes. The machine is shared with other work (its load
average was {load} when the run ended), so single figures move by tens of percent between runs.

**The floor** is what any surgery has to do: read both models and write one. Here it is onnx alone:
`onnx.load(old); onnx.load(new); onnx.save(new, out)`; for the external-data pair, both model files
parsed, the old data file read and the new data file copied to the output (`shutil.copyfile`). That
floor leaves its output in the page cache; onnx-surgery `fsync`s its output before renaming it into
place (a crash leaves no output or a complete one), so it also waits for the disk. "floor + fsync" is
the same floor made durable the same way, and "fsync off" is the tool with `os.fsync` made a no-op
(`run.py _nofsync`, a diagnostic, not a mode of the tool): the gap between the two is what durability
costs on this machine's disk.

## Goals

{goals}

## The three pairs

{pairs}

- **OpenAI-Five-scale** ({five_params}): an input MLP (obs -> 4096 -> 4096), a 4096-unit LSTM and two dense
  heads (policy, value); the new model has 16 more observation features and 2 more actions. Verification
  runs 13 sequences of 5 steps through both LSTMs (until issue 15 the free sequence axis, axis 0, took
  the sample count: 64 steps of 64 sequences).
- **Deep CNN** ({cnn_params}, ResNet-50's size): a plain stack of 19 3x3 convolutions with BatchNorm and
  ReLU, a 1x1 expansion to 2048 channels and a 1000-way classifier; the new model's third stage is
  320 channels wide instead of 256.
- **External data** ({ext_params}): an MLP with five 16384-wide layers (four 16384 x 16384 matrices) saved as external data (each model
  over 4 GB, one data file beside it); the new model's second hidden layer is 1024 units wider.

Planning is the command's own figure (`--report` timings): reading layers, propagating unit ids
through both graphs and pairing; loading is not part of it. Breakdown of the surgery (median, seconds):

{breakdown}

## Verification

{verify}

The command's own figures (`--report`: `timings.verify` and `verification.timings`), medians of the
same runs as the pair table. *Sessions* is building both onnxruntime sessions (the weights are graph
inputs fed from the mapped or computed arrays, so no weight is parsed or copied into a session);
*runs* is both models run on the samples; *remapped tensors computed* is the remaps verification
needs whole before the new model can run (work that saving does anyway: with verification those
tensors are written from the computed arrays, not computed again). *Samples* is the batch rows fed:
by default as many as give every unit 64 input vectors, sequence steps and image positions counting,
at least 4 (the LSTM pair: 13 sequences of 5 steps; the CNN: 4 images of 32x32).

## GPT-2 grown to twice its width (`--init clone`)

{gpt2}

<!-- gpt2-real-size -->
<!-- /gpt2-real-size -->

## Scaling

![time and memory against model size](scaling.png)

{scaling}

MLPs of five hidden layers (64 inputs, four square width x width matrices, 64 outputs), the second hidden layer widened by 1/16 in
the new model; the largest is the external-data pair above.

## Loading: onnx_ir against protobuf

{loaders}

Each loader loads the model and reads one value of every tensor (so that every payload is actually
reached), in a fresh process. `protobuf` is `onnx.load` (which, for external data, reads every data file
into the message) and `numpy_helper.to_array`; `onnx_ir` is `onnx_ir.load` and
`const_value.numpy()`; `onnx-surgery (mapped)` is `onnx_surgery.io.load(path, mapped=MappedData())`.

{discussion}
"""

DISCUSSION = """### What the core does, and why

- **No parse of the payloads.** For a file under 2 GB, protobuf copies every tensor into the
  message when it parses, and upb copies it again on every read of `raw_data` (it hands out a new
  `bytes` each time). `io.load(..., mapped=...)` instead walks the file's wire format (a few hundred
  field headers), parses only the graph, the nodes and the tensor headers, and leaves each large
  payload where it is: a read-only numpy view of the memory-mapped file. External data gets the same
  treatment after the same safety checks (inside the model's folder, offsets and lengths checked):
  views of the mapped data files instead of `load_external_data_for_model`. Small tensors (under
  64 KiB) are parsed as before, so shape inference still sees shape constants.
- **onnx_ir or protobuf.** The core uses raw protobuf (onnx) for the graph and maps the payloads
  itself. onnx_ir memory-maps external data too, lazily, and for the external-data model it is as
  cheap as the mapped load (table above); but for a file under 2 GB it parses the whole protobuf first,
  so it takes about as long as `onnx.load` and as much memory, where the mapped load takes
  milliseconds and almost no memory. And the core may import only onnx, numpy and onnxruntime.
- **No copy of the new model.** `surgery()` used to `CopyFrom` the whole new model and write each
  remapped tensor into it as `raw_data` (three copies per tensor). The output is now the new model's
  graph with tensor headers only, plus a dict of values: the new model's own mapped arrays where the
  plan leaves a tensor alone, and remaps computed when they are written. A remap reads the new tensor
  only where its values are kept (positions some axis does not map); an axis whose positions form a
  few runs (units added at the end, a width cloned n times: [0..k, 0..k]) is copied run by run as
  slices, not through `np.ix_` gathers.
- **Writing tensor by tensor.** `io.save(model, path, data=...)` writes the protobuf framing itself and
  streams each tensor's bytes into it (or into `<name>.<16 hex>.data`, 4 KiB aligned, above 2 GB or when the new
  model used external data), so no serialised copy of the model is ever built. Remapped tensors over
  64 MiB are computed in slabs of rows as they are written, and the pages of the mapped inputs are
  dropped after each slab (`madvise(MADV_DONTNEED)`), so the peak memory does not grow with the model.
  Such a tensor counts the NaN/Inf of the old values it copies as it reads them (one pass over the old
  data, not two; the note reaches the result as the tensor is written). Remapped tensors over 1 MiB
  are computed in slabs when written too (counted when the plan is applied), in buffers the allocator
  reuses, unless their slabs would not add up to the whole (`--noise`): computed whole by apply, GPT-2's
  1.4 GB of remapped blocks were as many fresh pages, each a page fault. Every 256 MiB written, the
  writer asks the kernel to start writing back (`posix_fadvise`), so the final `fsync` has little left.
- **Verification without copies.** onnxruntime gets the graph with the large weights turned into graph
  inputs, fed from the mapped (or computed) arrays on each run: no serialised model, no second parse of
  the weights, no copy (`SessionOptions.add_external_initializers` copies every tensor in onnxruntime
  1.32; it remains the fallback for an op that insists on a constant), so building a session takes
  milliseconds and graph optimisation has nothing to fold (it stays off: with the weights as inputs
  the levels above `ORT_DISABLE_ALL` measured no faster for these models; `ORT_ENABLE_ALL` with
  constant weights makes the CNN's convolutions NCHWc, about 2x faster on 64 images, but its session
  takes 0.4 s to build and copies the weights, which on 4 images costs more than it saves).
- **Verification that costs what the comparison needs.** What is left is the two runs, and a run costs
  what its samples cost: 64 images of 32x32 through the CNN are 100 GFLOP, 64 steps of 64 sequences
  through the 4096-unit LSTM 1.3 TFLOP. The samples are now chosen by what the comparison needs:
  every unit should see many independent input vectors, and a sequence step or an image position is
  one, so the default batch is as many rows as give 64 vectors (at least 4 rows): the CNN runs 4
  images (every 3x3 filter still sees at least 4 x 4 x 4 = 64 positions, the classifier 4 pooled
  vectors), the LSTM 13 sequences of 5 steps (a sequence-first input `[seq, batch, F]` used to get the
  sample count on its sequence axis as well as its batch axis), the MLPs 64 rows as before. The
  same shared outputs are compared with the same tolerances; `tests/test_verify_cost.py` checks that a
  wrong copy (two units' weights exchanged, in a dense layer, a recurrence and a convolution) is still
  caught with these samples, by the tool and by the test's own onnxruntime comparison. `--samples N`
  still sets the rows.
- **Untouched tensors are neither copied nor computed.** A layer the change does not touch (same
  shape, every unit in its place) gets the old tensor itself, as a byte range of the old file: the
  new session runs on the old mapping and the writer copies it inside the kernel
  (`os.copy_file_range`, else `sendfile`, else from user space as before), like the new model's own
  tensors that the plan leaves alone. Their NaN/Inf are still counted, in one pass over the old bytes
  (a sum per slab; the exact count only where a sum is not finite).
- **Memory of a verification.** The models run one after the other: the old session is freed and the
  old model's pages dropped from the process (`madvise(MADV_DONTNEED)`; they stay in the page cache)
  before the new model's remapped tensors are computed, and the pages a remap read are dropped as
  soon as it is computed. So the peak is about the new model's weights: the untouched ones mapped,
  the remapped ones computed whole (onnxruntime needs them whole), plus onnxruntime's activations.
- **What limits the external-data pair.** Its output is 4.4 GB: fc3 and fc4 (2.2 GB with the small
  tensors) are old tensors copied inside the kernel; fc1 and fc2 (2.3 GB) are remaps, and since
  2026-12-17 the bytes of theirs that lie in the old file as they are go there too
  (`onnx_surgery/remapped.py`): fc1's first 16384 rows (whole old rows) as one `copy_file_range` span,
  and each of fc2's 16384 rows as a span of its 16384 old values followed by its 1024 new (zero) ones
  from a small computed slab; only fc1's 1024 new rows are assembled in user space. The old values
  are still read once from the mapping for their NaN/Inf count, in slabs whose pages are dropped
  after. Everything is `fsync`ed before the rename. The floor (`shutil.copyfile`, i.e. `sendfile`, of
  the new data file) leaves its 4.4 GB dirty in the page cache; "the copy + fsync" is the comparison
  with the same durability, and there the command is now within 1.2x. In process, under
  `cProfile` (load average 8, `--no-verify`): `copy_file_range` 6.9 s and `posix_fadvise` (starting
  the writeback, which waits for the disk) 5.4 s of a 22 s run, `write` from user space 0.4 s (was
  2.4 s) and the slab assembly gone from the profile (was 1.9 s); the output's data file is the same,
  byte for byte (`cmp`), as with every slab computed. Against the copy without `fsync` the command
  pays for the disk's write-back the copy leaves to later, plus about 1 s of interpreter start,
  imports and planning.
- **Progress.** When stderr is a terminal and the work lasts more than half a second, a bar per tensor
  with bytes (verification and writing); nothing with `--quiet` or when stderr is not a terminal.
"""


def breakdown_table(results: list[dict]) -> str:
    keys = ["load", "plan", "apply", "save"]
    rows = ["| pair | " + " | ".join(keys) + " | process total |", "| --- |" + " --- |" * (len(keys) + 1)]
    for r in results:
        t = r["timings"]
        rows.append(f"| {r['title']} | " + " | ".join(s(t.get(k)) for k in keys) + f" | {s(r['surgery']['wall'])} |")
    return "\n".join(rows)


def _gpt2_text(r: dict | None) -> str:
    if not r:
        return "(not run)"
    import gpt2_clone
    return (gpt2_clone.table(r) + f"\n\nMedian of {r.get('repeat', 1)} run(s) (verification: one run); load average "
            f"{r.get('load', 0):.1f} when it ended. Built by `benchmarks/gpt2_clone.py` (see its docstring); the "
            "floor is the same as for the external-data pair.")


HAND_SECTIONS = ("gpt2-real-size",)  # measured by hand (each says how): a rewrite keeps them as they are


def keep_hand_sections(old: str, new: str) -> str:
    """`new` with each hand-measured section (between its markers) taken from `old` where `old` has it."""
    for name in HAND_SECTIONS:
        start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
        if start in old and end in old and start in new and end in new:
            part = old[old.index(start) : old.index(end) + len(end)]
            new = new[: new.index(start)] + part + new[new.index(end) + len(end) :]
    return new


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true", help="tiny models, under a minute")
    ap.add_argument("--work", type=Path, default=None, help="where models are built (default benchmarks/work/)")
    ap.add_argument("--out", type=Path, default=None, help="the report (default benchmarks/RESULTS.md; smoke: in --work)")
    ap.add_argument("--repeat", type=int, default=None, help="runs per measurement (default 3, large pairs 1-2)")
    ap.add_argument("--only", default="five,cnn,ext,gpt2,scaling,loaders", help="comma-separated parts to run")
    ap.add_argument("--keep", action="store_true", help="keep the built models")
    ap.add_argument("--merge", action="store_true",
                    help="keep the figures of the parts not run from the report's .json (re-run one part, e.g. --only ext)")
    args = ap.parse_args(argv)
    smoke = args.smoke
    work = args.work or (HERE / "work" / ("smoke" if smoke else "full"))
    work.mkdir(parents=True, exist_ok=True)
    out_md = args.out or (work / "RESULTS.md" if smoke else HERE / "RESULTS.md")
    png = out_md.parent / "scaling.png"
    only = set(args.only.split(","))
    rep = args.repeat or (1 if smoke else 3)
    results, byname, loads, points = [], {}, {}, []

    def log(msg):
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)

    def done_pair(key, title, old, new, repeat, **kw):
        import onnx
        r = measure_pair(key, old, new, work, repeat, extra=not smoke, **kw)
        r["title"], r["params"] = title, models.n_params(onnx.load(str(new), load_external_data=False))
        results.append(r)
        byname[key] = r
        log(f"{title}: floor {s(r['floor']['wall'])} {gib(r['floor']['rss'])}; surgery {s(r['surgery']['wall'])} "
            f"{gib(r['surgery']['rss'])}; plan {s(r['timings']['plan'])}")
        return r

    if "five" in only:
        log("building the OpenAI-Five-scale pair")
        old, new = models.five_pair(work / "five", scale=1 / 32 if smoke else 1.0)
        done_pair("five", "OpenAI-Five-scale LSTM", old, new, rep)
        if "loaders" in only:
            loads["OpenAI-Five-scale (inline)"] = measure_loaders(old, work, rep)
        if not args.keep:
            shutil.rmtree(work / "five")
    if "cnn" in only:
        log("building the CNN pair")
        old, new = models.cnn_pair(work / "cnn", small=smoke)
        done_pair("cnn", "deep CNN", old, new, rep, verify=not smoke)
        if not args.keep:
            shutil.rmtree(work / "cnn")
    gpt2 = None
    if "gpt2" in only:
        import gpt2_clone
        log("GPT-2 grown to twice its width (--init clone)")
        gpt2 = gpt2_clone.gpt2_clone(work, smoke=smoke, repeat=rep, keep=args.keep)
        gpt2["load"], gpt2["repeat"] = os.getloadavg()[0], rep
        log(f"GPT-2 clone: floor {s(gpt2['floor']['wall'])}; surgery {s(gpt2['surgery']['wall'])} {gib(gpt2['surgery']['rss'])}")
    ext_point = None
    if "ext" in only:
        width = 256 if smoke else 16384
        log(f"building the external-data pair (width {width})")
        old, new = models.mlp_pair(work / "ext", width, depth=EXT_DEPTH, widen=width // 16, external=True, name="ext")
        r = done_pair("ext", "external data, 16384-wide MLP" if not smoke else "external data (smoke)", old, new,
                      1 if smoke else rep, verify=not smoke)
        ext_point = r
        if "loaders" in only and not smoke:
            loads["16384-wide MLP (external data)" if not smoke else "MLP (external data)"] = measure_loaders(old, work, 1)
        if not args.keep:
            shutil.rmtree(work / "ext")
    if "scaling" in only:
        sizes = [1e4, 1e5, 1e6] if smoke else [1e6, 1e7, 1e8, 3e8]
        for target in sizes:
            width = max(8, int((target / EXT_DEPTH) ** 0.5))
            log(f"scaling: {target:.0e} parameters (width {width})")
            old, new = models.mlp_pair(work / "scale", width, depth=EXT_DEPTH, name=f"w{width}")
            r = measure_pair(f"scale{width}", old, new, work, rep if target < 1e8 else max(1, rep - 1), verify=False,
                             extra=not smoke)
            r["params"] = models.mlp_params(width, depth=EXT_DEPTH, widen=max(1, width // 16))
            points.append(r)
            for p in (old, new):
                remove_model(p)
        if ext_point is not None and not smoke:
            points.append(ext_point)
        points.sort(key=lambda p: p["params"])
        plot(points, png)

    previous = out_md.parent / (out_md.stem + ".json")
    if args.merge and previous.exists():
        old = json.loads(previous.read_text())
        fresh = {r["name"] for r in results}
        results = [r for r in old["pairs"] if r["name"] not in fresh] + results
        order = {"five": 0, "cnn": 1, "ext": 2}
        results.sort(key=lambda r: order.get(r["name"], 9))
        byname = {r["name"]: r for r in results}
        if "scaling" not in only:
            points = [p for p in old["scaling"] if p["name"] != "ext"] + ([byname["ext"]] if "ext" in byname else [])
            points.sort(key=lambda p: p["params"])
            plot(points, png)
        loads = {**old["loaders"], **loads}
        gpt2 = gpt2 or old.get("gpt2")
    import datetime
    text = TEMPLATE.format(
        args=(" --smoke" if smoke else "") + (f" --only {args.only} --merge` over an earlier full `python benchmarks/run.py"
                                                if args.merge else ""), date=datetime.date.today().isoformat(), machine=machine(), repeat=rep,
        load=f"{os.getloadavg()[0]:.1f}",
        goals=goals_table(byname), pairs=pair_table(results) if results else "(not run)",
        five_params=f"{byname['five']['params'] / 1e6:.1f}M parameters" if "five" in byname else "-",
        cnn_params=f"{byname['cnn']['params'] / 1e6:.1f}M parameters" if "cnn" in byname else "-",
        ext_params=f"{byname['ext']['params'] / 1e6:.0f}M parameters, {gb(byname['ext']['new_bytes'])} new model"
        if "ext" in byname else "-",
        breakdown=breakdown_table(results) if results else "(not run)",
        verify=verify_table(results) if results else "(not run)",
        scaling=scaling_table(points) if points else "(not run)",
        loaders=loaders_table(loads) if loads else "(not run)", discussion=DISCUSSION,
        gpt2=_gpt2_text(gpt2))
    import chain_verify
    if out_md.exists():   # the bounded-memory section comes from chain_verify.py: keep it
        kept = chain_verify.kept_section(out_md.read_text())
        text = chain_verify.merge(text, kept) if kept else text
        text = keep_hand_sections(out_md.read_text(), text)
    out_md.write_text(text)
    (out_md.parent / (out_md.stem + ".json")).write_text(json.dumps(
        {"pairs": results, "scaling": points, "loaders": loads, "gpt2": gpt2}, indent=1, default=str))
    log(f"wrote {out_md}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "_floor":
        floor_main(sys.argv[2], sys.argv[3], sys.argv[4], "--external" in sys.argv[5:], "--fsync" in sys.argv[5:])
        sys.exit(0)
    if len(sys.argv) > 1 and sys.argv[1] == "_nofsync":  # noqa: SIM102
        sys.exit(nofsync_main(sys.argv[2:]))
    sys.exit(main())
