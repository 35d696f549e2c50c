"""Models with external data: memory-mapped, carried through surgery and verification, written
back beside the output, and never read from outside the model's folder.

Also the machinery that makes large models cheap: the mapped load, the tensor-by-tensor writer
(inline and external), remaps computed in slabs, and the progress bar."""
from __future__ import annotations

import io as _io
import os
import re
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

import onnx_surgery
from onnx_surgery import apply as apply_mod
from onnx_surgery import io as sio
from onnx_surgery.errors import SurgeryError
from onnx_surgery.progress import Progress

WIDTH = 96   # 96 x 96 float32 = 36 KiB; MAP_MIN_BYTES is lowered below so that every weight is mapped


def mlp(sizes, seed):
    rng = np.random.default_rng(seed)
    nodes, inits, x = [], [], "obs"
    for i, (a, b) in enumerate(zip(sizes, sizes[1:])):
        inits.append(numpy_helper.from_array((rng.standard_normal((b, a)) / np.sqrt(a)).astype(np.float32), f"fc{i}.weight"))
        inits.append(numpy_helper.from_array((rng.standard_normal(b) * 0.1).astype(np.float32), f"fc{i}.bias"))
        last = i == len(sizes) - 2
        y = "q" if last else f"h{i}"
        nodes.append(helper.make_node("Gemm", [x, f"fc{i}.weight", f"fc{i}.bias"], [y], name=f"/fc{i}/Gemm", transB=1))
        if not last:
            nodes.append(helper.make_node("Relu", [y], [f"a{i}"], name=f"/fc{i}/Relu"))
            x = f"a{i}"
    g = helper.make_graph(nodes, "mlp", [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["b", sizes[0]])],
                          [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["b", sizes[-1]])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_operatorsetid("", 17)])
    m.ir_version = 8
    return m


def save_external(model, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(model, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                    location=path.name + ".data", size_threshold=0)
    return path


@pytest.fixture(autouse=True)
def small_thresholds(monkeypatch):
    """Map every tensor of these small models, and compute remaps in slabs of a few rows."""
    monkeypatch.setattr(sio, "MAP_MIN_BYTES", 512)
    monkeypatch.setattr(apply_mod, "SLAB_BYTES", 4096)
    monkeypatch.setattr(sio, "CHUNK_BYTES", 1000)


@pytest.fixture
def pair(tmp_path):
    """Old: 4 observations; new: 6 observations and a wider hidden layer; both with external data."""
    old = save_external(mlp([4, WIDTH, WIDTH, 3], 1), tmp_path / "old" / "old.onnx")
    new = save_external(mlp([6, WIDTH, WIDTH + 8, 3], 2), tmp_path / "new" / "new.onnx")
    return old, new


def reference(old: Path, new: Path) -> dict:
    """The same surgery on fully loaded models (no mapping, no slabs)."""
    r = onnx_surgery.surgery(onnx.load(str(old)), onnx.load(str(new)), verify=False)
    return {t.name: numpy_helper.to_array(t) for t in r.model.graph.initializer}


def arrays(path: Path) -> dict:
    return {t.name: numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer}


def test_surgery_and_verification_with_external_data(pair, tmp_path):
    old, new = pair
    result = onnx_surgery.surgery(str(old), str(new))
    assert result.verification.preserved, result.verification.as_dict()
    assert result.verification.max_abs_diff < 1e-5
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = result.save(out_dir / "result.onnx")
    # the output's external data lands beside it, and nothing else is written
    names = sorted(p.name for p in out_dir.iterdir())
    assert len(names) == 2 and names[0] == "result.onnx" and re.fullmatch(r"result\.onnx\.[0-9a-f]{16}\.data", names[1]), names
    raw = onnx.load(str(out), load_external_data=False)
    locations = {e.value for t in raw.graph.initializer for e in t.external_data if e.key == "location"}
    assert locations == {names[1]}
    onnx.checker.check_model(str(out))
    got, want = arrays(out), reference(old, new)
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    # the inputs are untouched and the new model's own values survive where nothing was copied
    np.testing.assert_array_equal(got["fc1.weight"][WIDTH:], arrays(new)["fc1.weight"][WIDTH:])
    # and the result verifies again as a model on its own
    again = onnx_surgery.verify_models(str(old), str(out))
    assert again.preserved


def test_nothing_is_read_outside_the_model_folders(pair, tmp_path):
    old, new = pair
    out = tmp_path / "out.onnx"
    opened: list[str] = []

    def hook(event, args):
        if event == "open" and isinstance(args[0], (str, bytes, os.PathLike)):
            opened.append(os.fsdecode(args[0]))

    sys.addaudithook(hook)
    start = len(opened)
    onnx_surgery.surgery(str(old), str(new)).save(out)
    files = [Path(p).resolve() for p in opened[start:]]
    sys.addaudithook(lambda *a: None)
    allowed = [old.parent.resolve(), new.parent.resolve(), tmp_path.resolve()]
    data_files = [p for p in files if p.suffix in (".onnx", ".data", ".tmp") or p.name.endswith(".data.tmp")]
    assert data_files, "the audit hook saw no model file opened"
    for p in data_files:
        assert any(a == p.parent or a in p.parents for a in allowed), f"read outside the model folders: {p}"


def test_external_data_outside_the_folder_is_refused(tmp_path):
    secret = tmp_path / "secret.bin"
    secret.write_bytes(b"\0" * 4 * WIDTH * 4)
    model = mlp([4, WIDTH, 3], 0)
    folder = tmp_path / "m"
    folder.mkdir()
    w = model.graph.initializer[0]
    w.ClearField("raw_data")
    w.data_location = TensorProto.EXTERNAL
    for k, v in (("location", "../secret.bin"), ("offset", "0"), ("length", str(4 * WIDTH * 4))):
        e = w.external_data.add()
        e.key, e.value = k, v
    (folder / "evil.onnx").write_bytes(model.SerializeToString())
    good = save_external(mlp([4, WIDTH, 3], 1), tmp_path / "good" / "good.onnx")
    with pytest.raises(SurgeryError, match="leaves the model's folder"):
        onnx_surgery.surgery(str(folder / "evil.onnx"), str(good), verify=False)
    # a symlink inside the folder that points outside is refused too
    w.external_data[0].value = "link.bin"
    (folder / "link.bin").symlink_to(secret)
    (folder / "evil2.onnx").write_bytes(model.SerializeToString())
    with pytest.raises(SurgeryError, match="outside the model's folder"):
        onnx_surgery.surgery(str(good), str(folder / "evil2.onnx"), verify=False)


def test_mapped_load_matches_protobuf(pair, tmp_path):
    old, _ = pair
    inline = tmp_path / "inline.onnx"
    onnx.save_model(onnx.load(str(old)), str(inline))
    for path in (old, inline):
        data = sio.MappedData()
        m = sio.load(str(path), mapped=data)
        full = onnx.load(str(path))
        mine = {t.name: t for t in m.graph.initializer}
        assert mine.keys() == {t.name for t in full.graph.initializer}
        for t in full.graph.initializer:
            if len(t.raw_data) >= sio.MAP_MIN_BYTES:     # the weights: mapped, read-only
                np.testing.assert_array_equal(data[t.name], numpy_helper.to_array(t))
                assert not data[t.name].flags.writeable
            else:                                        # the biases: parsed as usual
                assert t.name not in data
                np.testing.assert_array_equal(numpy_helper.to_array(mine[t.name]), numpy_helper.to_array(t))
        assert len(data.arrays) == 3
        assert m.ByteSize() < 4096                      # headers only
    # a truncated payload is refused, as by the full parse
    raw = bytearray(inline.read_bytes())
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(bytes(raw[:-10]))
    with pytest.raises(SurgeryError):
        sio.load(str(bad), mapped=sio.MappedData())


def test_inline_input_written_as_external_above_the_limit(pair, tmp_path, monkeypatch):
    """A model over the protobuf limit is written with external data (the limit lowered here)."""
    old, new = pair
    inline_old, inline_new = tmp_path / "a.onnx", tmp_path / "b.onnx"
    onnx.save_model(onnx.load(str(old)), str(inline_old))
    onnx.save_model(onnx.load(str(new)), str(inline_new))
    want = reference(inline_old, inline_new)
    out = tmp_path / "small.onnx"
    onnx_surgery.surgery(str(inline_old), str(inline_new), verify=False).save(out)
    assert not list(tmp_path.glob("small.onnx*.data"))       # inline in, inline out
    for k, v in arrays(out).items():
        np.testing.assert_array_equal(v, want[k])
    monkeypatch.setattr(sio, "PROTOBUF_LIMIT", 2**20 + 10_000)
    big = tmp_path / "big.onnx"
    onnx_surgery.surgery(str(inline_old), str(inline_new), verify=False).save(big)
    assert len(list(tmp_path.glob("big.onnx.*.data"))) == 1
    for k, v in arrays(big).items():
        np.testing.assert_array_equal(v, want[k])


def test_result_model_is_complete(pair):
    old, new = pair
    r = onnx_surgery.surgery(str(old), str(new), verify=False)
    m = r.model
    onnx.checker.check_model(m)
    want = reference(old, new)
    for t in m.graph.initializer:
        assert t.data_location == TensorProto.DEFAULT
        np.testing.assert_array_equal(numpy_helper.to_array(t), want[t.name])


def test_progress_bar_only_when_asked_or_on_a_terminal(pair, tmp_path, monkeypatch):
    old, new = pair
    stream = _io.StringIO()
    p = Progress(True, stream=stream)
    p.start("writing", 3000, 2)
    p.advance(1500)
    p.tensor_done("fc0.weight")
    p.advance(1500)
    p.tensor_done("fc1.weight")
    p.finish()
    text = stream.getvalue()
    assert "2/2 tensors" in text and "3.0 KB of 3.0 KB" in text and text.endswith("\n")
    quiet = _io.StringIO()
    p = Progress(None, stream=quiet)          # not a terminal
    p.start("writing", 10, 1)
    p.advance(10)
    p.tensor_done("x")
    p.finish()
    assert quiet.getvalue() == ""
    p = Progress(False, stream=quiet)
    p.start("writing", 10, 1)
    p.advance(10)
    p.finish()
    assert quiet.getvalue() == ""


def test_cli_quiet_prints_nothing(pair, tmp_path, capsys):
    from onnx_surgery.cli import main
    old, new = pair
    rc = main([str(old), str(new), "-o", str(tmp_path / "o.onnx"), "--quiet", "--report", str(tmp_path / "r.json")])
    assert rc == 0
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""
    import json
    timings = json.loads((tmp_path / "r.json").read_text())["timings"]
    assert {"load", "plan", "apply", "verify", "save"} <= set(timings)


def test_nan_in_a_slabbed_tensor_is_noted_when_written(tmp_path):
    old_m, new_m = mlp([4, WIDTH, WIDTH, 3], 1), mlp([6, WIDTH, WIDTH + 8, 3], 2)
    w = old_m.graph.initializer[2]                     # fc1.weight, computed in slabs
    a = numpy_helper.to_array(w).copy()
    a[5, 7] = np.nan
    a[60, 1] = np.inf
    w.CopyFrom(numpy_helper.from_array(a, w.name))
    old = save_external(old_m, tmp_path / "o" / "old.onnx")
    new = save_external(new_m, tmp_path / "n" / "new.onnx")
    r = onnx_surgery.surgery(str(old), str(new), verify=False)
    r.save(tmp_path / "out.onnx")
    assert any("'fc1.weight' holds 2 NaN or Inf" in n for n in r.report()["notes"]), r.report()["notes"]
    got = arrays(tmp_path / "out.onnx")["fc1.weight"]
    assert np.isnan(got[5, 7]) and np.isinf(got[60, 1])


@pytest.mark.parametrize("init", ["preserve", "clone"])
def test_remaps_computed_when_written_equal_those_computed_whole(tmp_path, monkeypatch, init):
    """Remaps between LAZY_BYTES and SLAB_BYTES are computed slab by slab as they are written: the same
    bytes as computed whole by apply, and the NaN/Inf of their old values noted before anything is written."""
    old_m, new_m = mlp([4, WIDTH, WIDTH, 3], 1), mlp([6, WIDTH, WIDTH + 8, 3], 2)
    w = old_m.graph.initializer[0]                     # fc0.weight, 1.5 KiB: between the two thresholds below
    a = numpy_helper.to_array(w).copy()
    a[3, 1], a[50, 2] = np.nan, -np.inf
    w.CopyFrom(numpy_helper.from_array(a, w.name))
    old = save_external(old_m, tmp_path / "o" / "old.onnx")
    new = save_external(new_m, tmp_path / "n" / "new.onnx")
    outs = []
    import onnx_surgery.io as io_mod

    # 256-byte writes: the lazy fc0.weight (1.5 KiB) is computed in several slabs, not one
    monkeypatch.setattr(io_mod, "CHUNK_BYTES", 256)
    real = apply_mod.RemappedTensor.slab
    for lazy in (1 << 40, 1024):
        monkeypatch.setattr(apply_mod, "LAZY_BYTES", lazy)
        r = onnx_surgery.surgery(str(old), str(new), init=init, verify=False)
        assert any("'fc0.weight' holds 2 NaN or Inf" in n for n in r.notes), r.notes
        pending = [k for k, v in r.data.items() if isinstance(v, apply_mod.RemappedTensor)]
        assert ("fc0.weight" in pending) == (lazy == 1024), pending
        calls = []
        monkeypatch.setattr(apply_mod.RemappedTensor, "slab", lambda self, lo, hi: calls.append(self.slot.new_tensor)
                            or real(self, lo, hi))
        outs.append(arrays(r.save(tmp_path / f"out{lazy}.onnx")))
        assert (calls.count("fc0.weight") > 1) == (lazy == 1024), calls
    assert outs[0].keys() == outs[1].keys()
    for k in outs[0]:
        assert outs[0][k].tobytes() == outs[1][k].tobytes(), k
    got, old_w = outs[1]["fc0.weight"], a
    assert np.isnan(got[3, 1]) and got[50, 2] == -np.inf
    np.testing.assert_array_equal(got[:WIDTH, :4], old_w)   # the old columns, copied (NaN where NaN)
    assert not got[:WIDTH, 4:].any()                       # the new observations start with no influence


def test_each_write_names_its_own_data_file_and_drops_the_earlier_one(pair, tmp_path):
    """Writing over an output with external data: the new data file gets a new name, the model names
    it, and the earlier data file (also the older `<output>.data` naming) is gone only afterwards."""
    old, new = pair
    out = tmp_path / "w" / "result.onnx"
    out.parent.mkdir()
    (out.parent / "result.onnx.data").write_bytes(b"from an older version")
    (out.parent / "other.onnx.0123456789abcdef.data").write_bytes(b"not ours")
    result = onnx_surgery.surgery(str(old), str(new), verify=False)
    seen = []
    for _ in range(2):
        result.save(out)
        files = sorted(p.name for p in out.parent.iterdir() if p.name.startswith("result.onnx."))
        assert len(files) == 1 and files[0] not in seen, files
        seen.append(files[0])
        raw = onnx.load(str(out), load_external_data=False)
        assert {e.value for t in raw.graph.initializer for e in t.external_data if e.key == "location"} == {files[0]}
        got, want = arrays(out), reference(old, new)
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert (out.parent / "other.onnx.0123456789abcdef.data").exists()
    # an inline write over it removes the external data that nothing names any more
    small = onnx_surgery.surgery(str(old), str(new), verify=False).model
    onnx_surgery.save(small, out)
    assert sorted(p.name for p in out.parent.iterdir()) == ["other.onnx.0123456789abcdef.data", "result.onnx"]


def test_an_inputs_data_file_with_the_outputs_name_is_kept(tmp_path):
    """An input whose external data happens to be called `<output>.data`: the output is written beside
    it under its own name and the input's file is left as it was."""
    folder = tmp_path / "m"
    folder.mkdir()
    onnx.save_model(mlp([4, WIDTH, 3], 1), str(folder / "old.onnx"), save_as_external_data=True,
                    all_tensors_to_one_file=True, location="result.onnx.data", size_threshold=0)
    new = save_external(mlp([4, WIDTH + 4, 3], 2), tmp_path / "n" / "new.onnx")
    before = (folder / "result.onnx.data").read_bytes()
    result = onnx_surgery.surgery(str(folder / "old.onnx"), str(new), verify=False)
    result.save(folder / "result.onnx")
    assert (folder / "result.onnx.data").read_bytes() == before
    onnx.checker.check_model(str(folder / "result.onnx"))
    onnx_surgery.load(folder / "old.onnx")
