"""Verification in bounded memory (issue 23): a model run as a chain of its own sub-graphs gives
the verdict and the figures of the whole-model run, to the last bit; bad budgets and graphs that
cannot be cut to fit are refused in one line (exit 2)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

import onnx_surgery as osg
from onnx_surgery import cuts
from onnx_surgery.cli import main
from onnx_surgery.io import MappedData, load, tensor_nbytes
from onnx_surgery.verify_blocks import available_memory, budget

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT / "models"
sys.path.insert(0, str(ROOT / "scripts"))
from byte_identity import PAIRS  # noqa: E402  (every example pair of models/)


def figures(v) -> list[tuple]:
    return [(o.name, o.compared, o.max_abs_diff, o.max_rel_diff, o.ok) for o in v.outputs]


def tight_budget(*paths) -> int:
    """The smallest budget that every model can be cut to fit (so the larger one runs in several blocks)."""
    graphs = []
    for p in paths:
        data = MappedData()
        model = load(str(p), mapped=data)
        graphs.append(cuts.Graph(model, {k: int(v.nbytes) for k, v in data.arrays.items()}))

    def fits(b: int) -> bool:
        try:
            for g in graphs:
                cuts.plan_chain(g, b)
        except cuts.NoCutError:
            return False
        return True

    lo, hi = 1, 64
    while not fits(hi):
        lo, hi = hi, hi * 2
    while hi - lo > 1:  # fits(hi), not fits(lo)
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if fits(mid) else (mid, hi)
    return hi


def check_chained(old, new, **kw):
    whole = osg.surgery(str(old), str(new), samples=8, progress=False, **kw).verification
    b = tight_budget(old, new)
    chained = osg.surgery(str(old), str(new), samples=8, progress=False, max_memory=b, **kw).verification
    assert chained.memory is not None and chained.memory["max_memory"] == b
    blocks = [chained.memory[w]["blocks"] for w in ("old", "new")]
    assert max(blocks) >= 2, blocks
    assert figures(chained) == figures(whole)  # the same floats: identical kernels on identical values
    assert chained.preserved == whole.preserved and chained.skipped == whole.skipped
    assert whole.memory is None  # nothing asked, everything whole: the report is as it was
    return chained


@pytest.mark.parametrize("pair", PAIRS, ids=[a for a, _ in PAIRS])
def test_example_pairs_chained_agree_with_whole(pair):
    a, b = pair
    check_chained(MODELS / f"{a}.onnx", MODELS / f"{b}.onnx")


def test_clone_and_verify_command_chained(tmp_path):
    old, new = MODELS / "gpt2_tiny.onnx", MODELS / "gpt2_tiny_wide.onnx"
    check_chained(old, new, init="clone")
    out = tmp_path / "out.onnx"
    osg.surgery(str(old), str(new), init="clone", progress=False).save(out)
    whole = osg.verify_models(str(old), str(out), samples=8)
    chained = osg.verify_models(str(old), str(out), samples=8, max_memory=tight_budget(old, out))
    assert figures(chained) == figures(whole) and chained.preserved and whole.preserved
    assert chained.memory["new"]["blocks"] >= 2 and chained.memory["new"]["spilled_bytes"] > 0


@pytest.fixture(scope="module")
def bench_pairs(tmp_path_factory):
    """The small versions of the benchmark pairs, as scripts/byte_identity.py builds them."""
    sys.path.insert(0, str(ROOT))
    from benchmarks import models as bm

    folder = tmp_path_factory.mktemp("bench")
    return {
        "five_small": bm.five_pair(folder, scale=1 / 32),
        "cnn_small": bm.cnn_pair(folder, small=True),
        "mlp_small": bm.mlp_pair(folder, 256),
        "mlp_external": bm.mlp_pair(folder, 256, external=True, name="mlpx"),
    }


@pytest.mark.parametrize("name", ["five_small", "cnn_small", "mlp_small", "mlp_external"])
def test_benchmark_pairs_chained_agree_with_whole(bench_pairs, name):
    old, new = bench_pairs[name]
    v = check_chained(old, new)
    assert v.preserved


def test_explicit_budget_that_fits_runs_whole_and_says_so():
    old, new = MODELS / "cartpole_obs2.onnx", MODELS / "cartpole_obs4.onnx"
    v = osg.surgery(str(old), str(new), progress=False, max_memory="1G").verification
    assert v.memory["max_memory"] == 2**30 and v.memory["new"]["blocks"] == 1 and v.preserved
    assert "memory (1 GiB): old model whole" in str(osg.surgery(str(old), str(new), progress=False, max_memory=2**30))


def test_default_budget_is_the_memory_available():
    b = budget(None)
    assert not b.explicit and b.limit == available_memory() > 0
    assert budget(5).limit == 5 and budget(5).explicit


@pytest.mark.parametrize("value", ["abc", "0", "-5", "1.5X", "2 GB x", ""])
def test_bad_budgets_are_one_line_exit_2(tmp_path, capsys, value):
    old, new = MODELS / "cartpole_obs2.onnx", MODELS / "cartpole_obs4.onnx"
    out = tmp_path / "out.onnx"
    for argv in ([str(old), str(new), "-o", str(out)], ["verify", str(old), str(new)]):
        assert main([*argv, "--max-memory", value]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "--max-memory" in err, err
    assert not out.exists()
    for bad in (0, -1, "x", 1.5, True):
        with pytest.raises(osg.SurgeryError, match="max_memory="):
            osg.surgery(str(old), str(new), max_memory=bad)
        with pytest.raises(osg.SurgeryError, match="max_memory="):
            osg.verify_models(str(old), str(new), max_memory=bad)


def test_budget_units():
    from onnx_surgery.options import byte_size

    assert byte_size("512M", "x") == 512 * 2**20 and byte_size("2G", "x") == 2 * 2**30
    assert byte_size("1.5GiB", "x") == 3 * 2**29 and byte_size("800000", "x") == 800000 and byte_size("4kb", "x") == 4096
    assert byte_size(None, "x") is None and byte_size(100, "x") == 100


def test_budget_below_the_largest_block_is_refused_in_one_line(tmp_path, capsys):
    old, new = MODELS / "mnist_4class.onnx", MODELS / "mnist_6class.onnx"
    out, report = tmp_path / "out.onnx", tmp_path / "r.json"
    assert main([str(old), str(new), "-o", str(out), "--report", str(report), "--max-memory", "100K"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "'/dense/Gemm'" in err and "no cut inside it" in err and "allow at least" in err
    assert not out.exists() and not report.exists()
    assert main(["verify", str(old), str(new), "--max-memory", "100K"]) == 2
    assert "no cut inside it" in capsys.readouterr().err


def parallel_model(branches: int, width: int = 16) -> onnx.ModelProto:
    """x -> `branches` MatMuls side by side -> Sum: past 8 branches no position between them is a cut."""
    rng = np.random.default_rng(0)
    nodes, inits = [], []
    for i in range(branches):
        inits.append(numpy_helper.from_array(rng.standard_normal((width, width)).astype(np.float32), f"w{i}"))
        nodes.append(helper.make_node("MatMul", ["x", f"w{i}"], [f"b{i}"], name=f"branch{i}"))
    nodes.append(helper.make_node("Sum", [f"b{i}" for i in range(branches)], ["y"], name="sum"))
    graph = helper.make_graph(
        nodes, "parallel", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", width])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", width])], inits,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_graph_without_a_fitting_cut_is_refused(tmp_path, capsys):
    m = parallel_model(12)
    path = tmp_path / "par.onnx"
    onnx.save(m, path)
    one = tensor_nbytes(m.graph.initializer[0])
    graph = cuts.Graph(m, {})
    assert cuts.plan_chain(graph, cuts.needed(5 * one))[-1].start == 7  # the last cut: x and 7 branches live
    with pytest.raises(cuts.NoCutError, match=r"nodes 7-12 \('branch7' \.\. 'sum', 6 nodes\).*no cut inside it"):
        cuts.plan_chain(graph, cuts.needed(4 * one))
    assert main(["verify", str(path), str(path), "--max-memory", str(cuts.needed(4 * one))]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "no cut inside it" in err
    whole = osg.verify_models(str(path), str(path), samples=8)
    chained = osg.verify_models(str(path), str(path), samples=8, max_memory=cuts.needed(5 * one))
    assert chained.memory["old"]["blocks"] == 3 and figures(chained) == figures(whole) and chained.preserved


def test_report_and_text_say_how_it_ran(tmp_path, capsys):
    old, new = MODELS / "lstm_obs2_h8.onnx", MODELS / "lstm_obs4_h16.onnx"
    out, report = tmp_path / "out.onnx", tmp_path / "r.json"
    b = tight_budget(old, new)
    assert main([str(old), str(new), "-o", str(out), "--report", str(report), "--max-memory", str(b)]) == 0
    text = capsys.readouterr().out
    assert "model as a chain of" in text and "PRESERVED" in text
    mem = json.loads(report.read_text())["verification"]["memory"]
    assert mem["max_memory"] == b and not mem["default"]
    for which in ("old", "new"):
        r = mem[which]
        assert r["weight_bytes"] > 0 and (r["blocks"] == 1 or r["largest_block_bytes"] <= b)
        assert r["rss_peak"] is None or r["rss_peak"] > 0


def test_gemm_too_large_for_the_budget_runs_in_slabs_of_rows(tmp_path):
    """A Gemm whose weight alone exceeds the budget runs on slabs of its rows (>= cuts.SLAB_MIN_ROWS
    each, so onnxruntime computes every unit as in the whole node): the same floats, bounded memory."""
    from helpers import dense_model

    old, new = tmp_path / "old.onnx", tmp_path / "new.onnx"
    onnx.save(dense_model([16, 2048, 4], seed=0), old)
    onnx.save(dense_model([16, 2304, 4], seed=1), new)
    whole = osg.surgery(str(old), str(new), init="keep", samples=8, progress=False).verification
    b = cuts.needed(100_000)  # fc0's weight is 128 KiB (old) and 144 KiB (new): two slabs each
    chained = osg.surgery(str(old), str(new), init="keep", samples=8, progress=False, max_memory=b).verification
    for which in ("old", "new"):
        mem = chained.memory[which]
        assert mem["sliced"] == 1 and "in slabs of" in mem["largest_block"] and mem["largest_block_bytes"] <= b
    assert figures(chained) == figures(whole) and whole.max_abs_diff > 0
    assert cuts.slab_rows(2304, 1500) == 1152 and cuts.slab_rows(2304, 500) == 0  # even slabs, never too narrow


def test_default_budget_stays_within_the_data_limit():
    """Under `prlimit --data` (RLIMIT_DATA) the default budget is what the limit leaves, so a process
    allowed less than a model's weights chains by itself."""
    import subprocess

    code = (
        "import resource; from onnx_surgery.verify_blocks import available_memory, proc_bytes\n"
        "used = proc_bytes('/proc/self/status', 'VmData:')\n"
        "resource.setrlimit(resource.RLIMIT_DATA, (used + 64 * 2**20, resource.RLIM_INFINITY))\n"
        "print(available_memory())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert 0 < int(out) <= 64 * 2**20


def test_subgraph_reads_of_outer_tensors_are_carried(tmp_path):
    """An If whose branches read an activation of the enclosing graph: the block that holds it gets it as
    an input (cuts.subgraph_reads), and the chain computes what the whole model does."""
    rng = np.random.default_rng(0)
    w = {f"w{i}": numpy_helper.from_array(rng.standard_normal((32, 32)).astype(np.float32), f"w{i}") for i in (0, 2)}
    cond = numpy_helper.from_array(np.array(True), "cond")
    y_info = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    then_g = helper.make_graph([helper.make_node("Relu", ["h"], ["y"])], "then", [], [y_info])
    else_g = helper.make_graph([helper.make_node("Neg", ["h"], ["y"])], "else", [], [y_info])
    nodes = [
        helper.make_node("MatMul", ["x", "w0"], ["h"], name="first"),
        helper.make_node("If", ["cond"], ["y"], name="branch", then_branch=then_g, else_branch=else_g),
        helper.make_node("MatMul", ["y", "w2"], ["out"], name="last"),
    ]
    graph = helper.make_graph(
        nodes,
        "with_if",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 32])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["batch", 32])],
        [*w.values(), cond],
    )
    path = tmp_path / "if.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    g = cuts.Graph(onnx.load(path), {})
    b = 4369  # weights of at most 4096 bytes, one 32 x 32 matrix, per block: the If alone in the middle
    assert cuts.capacity(b) == 4096
    blocks = cuts.plan_chain(g, b)
    assert [b.weights for b in blocks] == [["w0"], ["cond"], ["w2"]] and blocks[1].inputs == ["h"]
    whole = osg.verify_models(str(path), str(path), samples=8)
    chained = osg.verify_models(str(path), str(path), samples=8, max_memory=b)
    assert chained.memory["old"]["blocks"] == 3 and figures(chained) == figures(whole) and chained.preserved
