"""Verification that costs what the comparison needs: how many samples it feeds (sequence steps and
image positions count as input vectors), old tensors the plan leaves untouched handed over as they
are, and a wrong copy still caught with those fewer samples (the tests' own onnxruntime comparison
beside the tool's verdict)."""
from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

import onnx_surgery
from onnx_surgery import io as sio
from onnx_surgery.analyse import analyse
from onnx_surgery.verify import auto_samples, make_feeds

from helpers import compare_shared, dense_model, run, set_units

OBS_OLD = [f"o{i}" for i in range(6)]
OBS_NEW = OBS_OLD[:3] + ["n0"] + OBS_OLD[3:] + ["n1"]


def _save(model, path):
    onnx.save(model, str(path))
    return str(path)


def _swap(model_path, tensor, axis, i, j, out_path):
    """A copy of the model with positions i and j of `tensor` swapped along `axis`: a wrong copy."""
    m = onnx.load(model_path)
    for t in m.graph.initializer:
        if t.name == tensor:
            a = numpy_helper.to_array(t).copy()
            idx_i, idx_j = [slice(None)] * a.ndim, [slice(None)] * a.ndim
            idx_i[axis], idx_j[axis] = i, j
            a[tuple(idx_i)], a[tuple(idx_j)] = a[tuple(idx_j)].copy(), a[tuple(idx_i)].copy()
            t.CopyFrom(numpy_helper.from_array(a, tensor))
    return _save(m, out_path)


def test_mlp_untouched_layer_is_the_old_tensor_and_a_wrong_copy_is_caught(tmp_path):
    # 160 x 160 float32 = 100 KiB: mapped (over io.MAP_MIN_BYTES), so the untouched fc1 takes the short path
    old = _save(dense_model([6, 160, 160, 3], seed=1, ids={"obs": OBS_OLD}), tmp_path / "old.onnx")
    new = _save(dense_model([8, 160, 160, 3], seed=2, ids={"obs": OBS_NEW}), tmp_path / "new.onnx")
    res = onnx_surgery.surgery(old, new, progress=False)
    assert res.verification.samples == 64 and res.verification.preserved
    out = str(tmp_path / "out.onnx")
    res.save(out)
    got = {t.name: numpy_helper.to_array(t) for t in onnx.load(out).graph.initializer}
    want = {t.name: numpy_helper.to_array(t) for t in onnx.load(old).graph.initializer}
    assert got["fc1.w"].tobytes() == want["fc1.w"].tobytes()
    assert compare_shared(old, out, old_units=OBS_OLD, new_units=OBS_NEW) <= 1e-5
    bad = _swap(out, "fc1.w", 0, 10, 11, tmp_path / "bad.onnx")   # two hidden units' rows exchanged
    v = onnx_surgery.verify_models(old, bad)
    assert not v.preserved and v.max_abs_diff > 1e-3
    assert compare_shared(old, bad, old_units=OBS_OLD, new_units=OBS_NEW) > 1e-3


def _lstm(features: int, hidden: int, seed: int) -> onnx.ModelProto:
    """A sequence-first LSTM ([seq, batch, F], as ONNX lays it out) whose hidden state is the output."""
    rng = np.random.default_rng(seed)
    h = hidden
    inits = []
    for name, shape in (("W", (1, 4 * h, features)), ("R", (1, 4 * h, h)), ("B", (1, 8 * h))):
        inits.append(numpy_helper.from_array((rng.standard_normal(shape) / np.sqrt(shape[-1])).astype(np.float32), name))
    inits.append(numpy_helper.from_array(np.array([1], dtype=np.int64), "axes"))
    nodes = [helper.make_node("LSTM", ["x", "W", "R", "B"], ["Y"], name="/lstm/LSTM", hidden_size=h),
             helper.make_node("Squeeze", ["Y", "axes"], ["q"], name="/lstm/Squeeze")]
    g = helper.make_graph(nodes, "lstm", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["seq", "batch", features])],
                          [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["seq", "batch", h])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m


def test_sequence_first_recurrent_model_runs_five_steps_and_catches_a_wrong_copy(tmp_path):
    old = _save(set_units(_lstm(6, 8, 1), x=OBS_OLD), tmp_path / "old.onnx")
    new = _save(set_units(_lstm(8, 8, 2), x=OBS_NEW), tmp_path / "new.onnx")
    old_v, new_v = analyse(sio.load(old), "old"), analyse(sio.load(new), "new")
    rows = auto_samples(new_v)
    assert rows == 13   # 5 steps of 13 sequences: 65 input vectors, not 64 steps of 64 sequences
    feeds_old, feeds_new = make_feeds(old_v, new_v, rows, 0)
    assert feeds_old["x"].shape == (5, 13, 6) and feeds_new["x"].shape == (5, 13, 8)
    res = onnx_surgery.surgery(old, new, progress=False)
    assert res.verification.samples == 13 and res.verification.preserved
    out = str(tmp_path / "out.onnx")
    res.save(out)
    x = np.random.default_rng(3).standard_normal((5, 7, 6)).astype(np.float32)
    x_new = np.zeros((5, 7, 8), dtype=np.float32)
    x_new[..., [OBS_NEW.index(u) for u in OBS_OLD]] = x
    assert np.abs(run(onnx.load(old), {"x": x})["q"] - run(onnx.load(out), {"x": x_new})["q"]).max() <= 1e-5
    # hidden units 2 and 3 exchanged in the recurrence only: it shows from the second step on
    bad = _swap(out, "R", 2, 2, 3, tmp_path / "bad.onnx")
    v = onnx_surgery.verify_models(old, bad)
    assert not v.preserved and v.max_abs_diff > 1e-3
    assert np.abs(run(onnx.load(old), {"x": x})["q"] - run(onnx.load(bad), {"x": x_new})["q"]).max() > 1e-3


def _cnn(channels: int, seed: int) -> onnx.ModelProto:
    """Conv 3x3 -> ReLU -> global average pool -> dense head, on 8x8 images."""
    rng = np.random.default_rng(seed)
    inits = [numpy_helper.from_array((rng.standard_normal((channels, 3, 3, 3)) / 5).astype(np.float32), "conv.w"),
             numpy_helper.from_array((rng.standard_normal(channels) * 0.1).astype(np.float32), "conv.b"),
             numpy_helper.from_array((rng.standard_normal((4, channels)) / 3).astype(np.float32), "fc.w")]
    nodes = [helper.make_node("Conv", ["image", "conv.w", "conv.b"], ["c"], name="/conv/Conv", kernel_shape=[3, 3],
                              pads=[1, 1, 1, 1]),
             helper.make_node("Relu", ["c"], ["r"], name="/conv/Relu"),
             helper.make_node("GlobalAveragePool", ["r"], ["p"], name="/pool"),
             helper.make_node("Flatten", ["p"], ["f"], name="/flatten"),
             helper.make_node("Gemm", ["f", "fc.w"], ["q"], name="/fc/Gemm", transB=1)]
    g = helper.make_graph(nodes, "cnn", [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, 8, 8])],
                          [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["N", 4])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m


def test_image_model_runs_four_images_and_catches_a_wrong_copy(tmp_path):
    old = _save(_cnn(8, 1), tmp_path / "old.onnx")
    new = _save(_cnn(10, 2), tmp_path / "new.onnx")
    res = onnx_surgery.surgery(old, new, progress=False)
    v = res.verification
    assert v.samples == 4 and v.preserved   # 8 x 8 positions per image: 4 images give every unit 256 vectors
    assert set(v.timings) >= {"session", "run", "compare"}
    out = str(tmp_path / "out.onnx")
    res.save(out)
    x = np.random.default_rng(3).standard_normal((6, 3, 8, 8)).astype(np.float32)
    assert np.abs(run(onnx.load(old), {"image": x})["q"] - run(onnx.load(out), {"image": x})["q"]).max() <= 1e-5
    bad = _swap(out, "conv.w", 1, 0, 2, tmp_path / "bad.onnx")   # two input colours of the filters exchanged
    v = onnx_surgery.verify_models(old, bad)
    assert not v.preserved and v.samples == 4
    assert np.abs(run(onnx.load(old), {"image": x})["q"] - run(onnx.load(bad), {"image": x})["q"]).max() > 1e-3
