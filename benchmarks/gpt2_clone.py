"""GPT-2 grown to twice its width with --init clone, against the load-plus-save floor.

    python benchmarks/gpt2_clone.py            # GPT-2 small (124M) -> twice the width (~4x, ~2 GB, external data)
    python benchmarks/gpt2_clone.py --smoke    # a tiny GPT-2, seconds (CI: tests/test_benchmarks_smoke.py)
    python benchmarks/gpt2_clone.py --size n_embd=256,n_layer=4,n_head=4   # GPT-2 small with these changed (profiling)

The models are built with onnx.helper and numpy, not exported: the graph is the one torch's
exporters give for HF GPT2LMHeadModel (pre-norm blocks of LayerNormalization, MatMul+Add
projections, the packed c_attn Split into q, k, v, heads split by Reshape [0, 0, heads, head_dim]
and Transposes, a causal mask, Softmax over keys, tanh-GELU, a tied lm_head stored as the
transpose of the token table), written tensor by tensor to external data. A 124M-parameter
torch export (and the 500M-parameter new model) would take minutes and gigabytes per export
on this machine, for the same graph.

Old: n_embd 768, 12 layers, 12 heads, vocab 50257, 1024 positions. New: n_embd 1536, 24 heads
(head_dim 64 kept: heads are cloned whole), n_inner 6144. Measured as subprocesses, in the same run
on the same files (benchmarks/run.py's helpers): the floor (onnx reads both models, writes one:
for external data both headers parsed, the old data read, the new data copied) and
`onnx-surgery OLD NEW --init clone --no-verify`; then once with verification (onnxruntime runs
both models on a few samples) for the max difference. Goals: surgery <= 1.5x the floor's time,
peak memory <= 2x the input bytes (old + new files).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper

from onnx_surgery.contract import LAYER_ID

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

F32 = TensorProto.FLOAT
SMALL = dict(n_embd=768, n_layer=12, n_head=12, vocab=50257, n_positions=1024)
SMOKE = dict(n_embd=16, n_layer=2, n_head=2, vocab=64, n_positions=32)


class _Writer:
    """Tensors written one by one: inline, or to `<model>.data` (4 KiB aligned) when external."""

    def __init__(self, path: Path, external: bool, seed: int):
        self.external, self.offset = external, 0
        self.data_name = path.name + ".data"
        self.fh = open(path.parent / self.data_name, "wb") if external else None
        self.rng = np.random.default_rng(seed)
        self.pool = self.rng.standard_normal(1 << 22, dtype=np.float32)   # reused: 5e8 normals would dominate
        self.inits: list[onnx.TensorProto] = []

    def values(self, shape, scale: float, shift: float = 0.0) -> np.ndarray:
        n = int(np.prod(shape))
        start = int(self.rng.integers(0, self.pool.size))
        idx = (np.arange(n, dtype=np.int64) * 7 + start) % self.pool.size
        return (self.pool[idx] * np.float32(scale) + np.float32(shift)).reshape(shape)

    def add(self, name: str, arr: np.ndarray) -> str:
        t = onnx.TensorProto()
        t.name, t.data_type = name, F32
        t.dims.extend(arr.shape)
        raw = np.ascontiguousarray(arr, dtype=np.float32).tobytes()
        if not self.external or len(raw) < 4096:
            t.raw_data = raw
        else:
            pad = (-self.offset) % 4096
            self.fh.write(b"\0" * pad)
            self.offset += pad
            self.fh.write(raw)
            t.data_location = TensorProto.EXTERNAL
            for k, v in (("location", self.data_name), ("offset", str(self.offset)), ("length", str(len(raw)))):
                e = t.external_data.add()
                e.key, e.value = k, v
            self.offset += len(raw)
        self.inits.append(t)
        return name

    def close(self):
        if self.fh is not None:
            self.fh.close()


def tag(node: onnx.NodeProto, lid: str) -> onnx.NodeProto:
    e = node.metadata_props.add()
    e.key, e.value = LAYER_ID, lid
    return node


def _const(name, values, dtype=np.int64):
    return helper.make_tensor(name, TensorProto.INT64 if dtype == np.int64 else F32, [len(values)] if
                              np.ndim(values) else [], np.asarray(values, dtype=dtype).ravel().tolist())


def write_gpt2(path: Path, *, n_embd, n_layer, n_head, vocab, n_positions, n_inner=None, seed=0,
               external=True, seq=16) -> Path:
    """A GPT-2 LM head model's ONNX graph (input ids [batch, seq] int64, seq static; output logits)."""
    d, H = n_embd, n_head
    hd, ff = d // H, n_inner or 4 * n_embd
    w = _Writer(path, external, seed)
    nodes, small = [], []

    def dense(x, lid, n_in, n_out, out):
        wname = w.add(f"{lid}.weight", w.values((n_in, n_out), 0.02))
        bname = w.add(f"{lid}.bias", w.values((n_out,), 0.01))
        nodes.append(tag(helper.make_node("MatMul", [x, wname], [out + ".mm"], name=f"{lid}/MatMul"), lid))
        nodes.append(tag(helper.make_node("Add", [out + ".mm", bname], [out], name=f"{lid}/Add"), lid))
        return out

    def norm(x, lid, out):
        g = w.add(f"{lid}.weight", w.values((d,), 0.1, 1.0))
        b = w.add(f"{lid}.bias", w.values((d,), 0.02))
        nodes.append(tag(helper.make_node("LayerNormalization", [x, g, b], [out], name=f"{lid}/LayerNorm", axis=-1,
                                          epsilon=1e-5), lid))
        return out

    small += [_const("heads_shape", [0, 0, H, hd]), _const("merge_shape", [0, 0, d]), _const("split3", [d, d, d]),
              _const("zero1", [0]), helper.make_tensor("seq", TensorProto.INT64, [], [seq]),
              helper.make_tensor("scale", F32, [], [1.0 / np.sqrt(hd)]),
              helper.make_tensor("half", F32, [], [0.5]), helper.make_tensor("three", F32, [], [3.0]),
              helper.make_tensor("c044", F32, [], [0.044715]), helper.make_tensor("c079", F32, [], [0.7978845608]),
              helper.make_tensor("onef", F32, [], [1.0]),
              helper.make_tensor("start0", TensorProto.INT64, [], [0]), helper.make_tensor("step1", TensorProto.INT64, [], [1])]
    # token and position embeddings; the table is also the tied lm_head (stored transposed, as exported)
    wte = w.values((vocab, d), 0.02)
    w.add("transformer.wte.weight", wte)
    w.add("transformer.wpe.weight", w.values((n_positions, d), 0.01))
    # a static sequence length: shape inference then knows every shape (no model run to find the head splits)
    w.add("mask", np.triu(np.full((seq, seq), -1e9, dtype=np.float32), k=1)[None, None])
    nodes += [helper.make_node("Range", ["start0", "seq", "step1"], ["pos"], name="positions"),
              helper.make_node("Unsqueeze", ["pos", "zero1"], ["pos2"], name="pos2"),
              tag(helper.make_node("Gather", ["transformer.wte.weight", "ids"], ["tok"], name="wte/Gather"), "transformer.wte"),
              tag(helper.make_node("Gather", ["transformer.wpe.weight", "pos2"], ["posemb"], name="wpe/Gather"), "transformer.wpe"),
              helper.make_node("Add", ["tok", "posemb"], ["x0"], name="embed/Add")]
    x = "x0"
    for i in range(n_layer):
        p = f"transformer.h.{i}"
        h = norm(x, f"{p}.ln_1", f"{p}.ln1")
        qkv = dense(h, f"{p}.attn.c_attn", d, 3 * d, f"{p}.qkv")
        q, k, v = f"{p}.q", f"{p}.k", f"{p}.v"
        nodes.append(helper.make_node("Split", [qkv, "split3"], [q, k, v], name=f"{p}/Split", axis=2))
        for t, perm in ((q, [0, 2, 1, 3]), (k, [0, 2, 3, 1]), (v, [0, 2, 1, 3])):
            nodes.append(helper.make_node("Reshape", [t, "heads_shape"], [t + "h"], name=f"{t}/Reshape"))
            nodes.append(helper.make_node("Transpose", [t + "h"], [t + "t"], name=f"{t}/Transpose", perm=perm))
        nodes += [helper.make_node("MatMul", [q + "t", k + "t"], [f"{p}.s"], name=f"{p}/QK"),
                  helper.make_node("Mul", [f"{p}.s", "scale"], [f"{p}.ss"], name=f"{p}/scale"),
                  helper.make_node("Add", [f"{p}.ss", "mask"], [f"{p}.sm"], name=f"{p}/mask"),
                  helper.make_node("Softmax", [f"{p}.sm"], [f"{p}.p"], name=f"{p}/Softmax", axis=-1),
                  helper.make_node("MatMul", [f"{p}.p", v + "t"], [f"{p}.o"], name=f"{p}/AV"),
                  helper.make_node("Transpose", [f"{p}.o"], [f"{p}.ot"], name=f"{p}/merge/Transpose", perm=[0, 2, 1, 3]),
                  helper.make_node("Reshape", [f"{p}.ot", "merge_shape"], [f"{p}.om"], name=f"{p}/merge/Reshape")]
        a = dense(f"{p}.om", f"{p}.attn.c_proj", d, d, f"{p}.a")
        nodes.append(helper.make_node("Add", [x, a], [f"{p}.x1"], name=f"{p}/res1"))
        h2 = norm(f"{p}.x1", f"{p}.ln_2", f"{p}.ln2")
        f = dense(h2, f"{p}.mlp.c_fc", d, ff, f"{p}.f")
        nodes += [helper.make_node("Mul", [f, "half"], [f + ".half"], name=f"{p}/gelu/half"),
                  helper.make_node("Pow", [f, "three"], [f + ".cube"], name=f"{p}/gelu/pow"),
                  helper.make_node("Mul", [f + ".cube", "c044"], [f + ".c"], name=f"{p}/gelu/mul"),
                  helper.make_node("Add", [f, f + ".c"], [f + ".inner"], name=f"{p}/gelu/add"),
                  helper.make_node("Mul", [f + ".inner", "c079"], [f + ".arg"], name=f"{p}/gelu/mul2"),
                  helper.make_node("Tanh", [f + ".arg"], [f + ".tanh"], name=f"{p}/gelu/tanh"),
                  helper.make_node("Add", [f + ".tanh", "onef"], [f + ".one"], name=f"{p}/gelu/add1"),
                  helper.make_node("Mul", [f + ".half", f + ".one"], [f + ".gelu"], name=f"{p}/gelu/out")]
        g = dense(f + ".gelu", f"{p}.mlp.c_proj", ff, d, f"{p}.g")
        nodes.append(helper.make_node("Add", [f"{p}.x1", g], [f"{p}.x2"], name=f"{p}/res2"))
        x = f"{p}.x2"
    hf = norm(x, "transformer.ln_f", "lnf")
    w.add("lm_head.weight", np.ascontiguousarray(wte.T))
    nodes.append(tag(helper.make_node("MatMul", [hf, "lm_head.weight"], ["logits"], name="lm_head/MatMul"), "lm_head"))
    w.close()
    graph = helper.make_graph(nodes, "gpt2", [helper.make_tensor_value_info("ids", TensorProto.INT64, ["batch", seq])],
                              [helper.make_tensor_value_info("logits", F32, ["batch", seq, vocab])],
                              initializer=w.inits + small)
    m = helper.make_model(graph, opset_imports=[helper.make_operatorsetid("", 17)], producer_name="onnx-surgery-bench")
    m.ir_version = 8
    with open(path, "wb") as fh:
        fh.write(m.SerializeToString())
    return path


def gpt2_pair(folder: Path, smoke: bool = False, size: dict | None = None) -> tuple[Path, Path]:
    cfg = dict(SMOKE if smoke else SMALL, **(size or {}))
    folder.mkdir(parents=True, exist_ok=True)
    old = write_gpt2(folder / "gpt2_old.onnx", **cfg, seed=1, external=not smoke)
    wide = dict(cfg, n_embd=2 * cfg["n_embd"], n_head=2 * cfg["n_head"])
    new = write_gpt2(folder / "gpt2_new.onnx", **wide, seed=2, external=not smoke)
    return old, new


def clone_cmd(old: Path, new: Path, out: Path, verify: bool, report: Path) -> list[str]:
    return [sys.executable, "-m", "onnx_surgery", str(old), str(new), "-o", str(out), "--init", "clone", "--quiet",
            "--report", str(report), "--samples", "2", "--atol", "1e-4", "--rtol", "1e-4"] + ([] if verify else ["--no-verify"])


def gpt2_clone(work: Path, smoke: bool = False, repeat: int = 1, verify: bool = True, keep: bool = False,
               size: dict | None = None) -> dict:
    """Build the pair, measure floor and surgery (and once with verification); the figures as a dict."""
    import measure as bench
    from models import files_bytes
    folder = work / "gpt2"
    start = time.perf_counter()
    old, new = gpt2_pair(folder, smoke, size)
    built = time.perf_counter() - start
    out, report = folder / "gpt2_out.onnx", folder / "gpt2.report.json"
    external = Path(str(new) + ".data").exists()
    floors, surgeries, timings = [], [], []
    for _ in range(repeat):
        bench.settle()
        r = bench.run_measured(bench.floor_cmd(old, new, out, external), folder / "floor.log")
        assert r["rc"] == 0, f"floor failed: see {folder / 'floor.log'}"
        floors.append(r)
        bench.remove_model(out)
        bench.settle()
        r = bench.run_measured(clone_cmd(old, new, out, False, report), folder / "surgery.log")
        assert r["rc"] == 0, f"surgery failed: see {folder / 'surgery.log'}"
        surgeries.append(r)
        timings.append(json.loads(report.read_text())["timings"])
        bench.remove_model(out)
    result = {"name": "gpt2_clone", "smoke": smoke, "build_s": round(built, 1), "repeat": repeat,
              "old_bytes": files_bytes(old), "new_bytes": files_bytes(new), "external": external,
              "old_params": _params(old), "new_params": _params(new)}
    med = lambda rs, k: sorted(x[k] for x in rs)[len(rs) // 2]  # noqa: E731
    result["floor"] = {"wall": med(floors, "wall"), "rss": med(floors, "rss")}
    result["surgery"] = {"wall": med(surgeries, "wall"), "rss": med(surgeries, "rss")}
    result["timings"] = timings[len(timings) // 2]
    if verify:
        bench.settle()
        r = bench.run_measured(clone_cmd(old, new, out, True, report), folder / "verify.log")
        assert r["rc"] == 0, f"surgery with verification failed: see {folder / 'verify.log'}"
        rep = json.loads(report.read_text())
        result["verify"] = {"wall": r["wall"], "rss": r["rss"], "preserved": rep["verification"]["preserved"],
                            "max_abs_diff": rep["verification"]["max_abs_diff"],
                            "expected": rep["expected_preserved"]}
        bench.remove_model(out)
    import os
    result["load"] = os.getloadavg()[0]
    inputs = result["old_bytes"] + result["new_bytes"]
    result["time_ratio"] = result["surgery"]["wall"] / result["floor"]["wall"]
    result["memory_ratio"] = result["surgery"]["rss"] / inputs
    result["goals"] = {"time <= 1.5x floor": result["time_ratio"] <= 1.5, "peak <= 2x input bytes": result["memory_ratio"] <= 2}
    if not keep:
        shutil.rmtree(folder)
    return result


def _params(path: Path) -> int:
    m = onnx.load(str(path), load_external_data=False)
    return sum(int(np.prod(t.dims)) for t in m.graph.initializer if t.data_type == F32)


def table(r: dict) -> str:
    gb = lambda n: f"{n / 1e9:.2f} GB"  # noqa: E731
    lines = ["| | wall | peak RSS |", "|---|---|---|",
             f"| floor (load both, save one) | {r['floor']['wall']:.1f} s | {gb(r['floor']['rss'])} |",
             f"| `--init clone --no-verify` | {r['surgery']['wall']:.1f} s | {gb(r['surgery']['rss'])} |"]
    if "verify" in r:
        lines.append(f"| with verification (2 samples) | {r['verify']['wall']:.1f} s | {gb(r['verify']['rss'])} |")
    lines += ["", f"old {r['old_params'] / 1e6:.0f}M parameters ({gb(r['old_bytes'])}), new {r['new_params'] / 1e6:.0f}M "
              f"({gb(r['new_bytes'])}, external data: {r['external']}); surgery / floor {r['time_ratio']:.2f}x "
              f"(goal 1.5x), peak / input bytes {r['memory_ratio']:.2f}x (goal 2x)"]
    if "verify" in r:
        v = r["verify"]
        lines.append(f"verification: expected to preserve {v['expected']}, preserved {v['preserved']}, "
                     f"max abs diff {v['max_abs_diff']:.3g}")
    return "\n".join(lines)


def _size(text: str) -> dict:
    out = {}
    for item in text.split(","):
        key, _, value = item.partition("=")
        if key not in SMALL or not value.isdigit() or int(value) < 1:
            raise argparse.ArgumentTypeError(f"{item!r}: expected KEY=N with KEY one of {', '.join(SMALL)}")
        out[key] = int(value)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true", help="a tiny GPT-2, seconds")
    ap.add_argument("--work", type=Path, default=None, help="where the models are built (default benchmarks/work/)")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--no-verify", action="store_true")
    ap.add_argument("--keep", action="store_true", help="keep the built models")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    ap.add_argument("--size", type=_size, default=None, metavar="KEY=N,...",
                    help=f"change the old model's config (keys {', '.join(SMALL)}; the new one doubles n_embd and n_head)")
    args = ap.parse_args(argv)
    work = args.work or (HERE / "work" / ("smoke" if args.smoke else "full"))
    r = gpt2_clone(work, smoke=args.smoke, repeat=args.repeat, verify=not args.no_verify, keep=args.keep, size=args.size)
    print(table(r))
    if args.json:
        args.json.write_text(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
