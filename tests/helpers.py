"""Model builders and the tests' own onnxruntime comparison (independent of onnx_surgery.verify)."""
from __future__ import annotations

import json
import os
import subprocess
import warnings

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

warnings.filterwarnings("ignore")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def set_units(model: onnx.ModelProto, **units) -> onnx.ModelProto:
    for name, ids in units.items():
        e = model.metadata_props.add()
        e.key, e.value = f"onnx_surgery.units.{name}", json.dumps(list(ids))
    return model


def set_layer_id(model: onnx.ModelProto, node_name: str, lid: str) -> None:
    for n in model.graph.node:
        if n.name == node_name:
            e = n.metadata_props.add()
            e.key, e.value = "onnx_surgery.layer_id", lid


def dense_model(sizes: list[int], *, gemm=True, ids=None, seed=0, bias=True, names=None) -> onnx.ModelProto:
    """A ReLU MLP built with onnx.helper: Gemm (transB=1, torch layout) or MatMul+Add (tf2onnx layout)."""
    rng = np.random.default_rng(seed)
    nodes, inits = [], []
    x = "obs"
    names = names or [f"fc{i}" for i in range(len(sizes) - 1)]
    for i, (a, b) in enumerate(zip(sizes, sizes[1:])):
        lid = names[i]
        w = (rng.standard_normal((b, a) if gemm else (a, b)) / np.sqrt(a)).astype(np.float32)
        bv = (rng.standard_normal(b) * 0.1).astype(np.float32)
        inits.append(numpy_helper.from_array(w, f"{lid}.w"))
        y = f"{lid}.y"
        if gemm:
            ins = [x, f"{lid}.w"] + ([f"{lid}.b"] if bias else [])
            nodes.append(helper.make_node("Gemm", ins, [y], name=f"/{lid}/Gemm", transB=1))
        else:
            nodes.append(helper.make_node("MatMul", [x, f"{lid}.w"], [y + "m" if bias else y], name=f"m/{lid}/MatMul"))
            if bias:
                nodes.append(helper.make_node("Add", [y + "m", f"{lid}.b"], [y], name=f"m/{lid}/BiasAdd"))
        if bias:
            inits.append(numpy_helper.from_array(bv, f"{lid}.b"))
        x = y
        if i < len(sizes) - 2:
            nodes.append(helper.make_node("Relu", [y], [y + "r"], name=f"relu{i}"))
            x = y + "r"
    nodes.append(helper.make_node("Identity", [x], ["q"], name="out"))
    graph = helper.make_graph(nodes, "mlp", [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", sizes[0]])],
                              [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["N", sizes[-1]])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if ids:
        set_units(model, **ids)
    return model


def forked_cli(*args, cwd=None, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """`onnx-surgery ARGS` in its own process (exit code, stdout, stderr, files written), forked from a
    server that imported the package once (tests/hostile/make_corpus.py): a fresh `python -m
    onnx_surgery` pays about 2 s of CPU for its imports. The tests of the entry point itself and of
    the exit codes keep a fresh interpreter (test_cli.py's `fresh`)."""
    import make_corpus
    return make_corpus.run_cli_forked([str(a) for a in args], cwd, timeout)


def run(model, feeds: dict) -> dict:
    data = model.SerializeToString() if isinstance(model, onnx.ModelProto) else str(model)
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    return dict(zip([o.name for o in sess.get_outputs()], sess.run(None, feeds)))


def compare_shared(old, new, *, old_units: list[str], new_units: list[str], shape_rest=(), n=32, seed=1,
                   input_name="obs", new_input_name=None, out_old="q", out_new=None, out_old_units=None,
                   out_new_units=None, out_axis=-1, in_axis=-1, extra_new_inputs=None) -> float:
    """Feed both models the same values on shared input ids, zero on new ids; return the max abs
    difference of the outputs on shared output ids. Written here, not borrowed from the tool."""
    rng = np.random.default_rng(seed)
    old_x = rng.standard_normal((n, *shape_rest[:-1], len(old_units)) if in_axis == -1 else
                                (n, len(old_units), *shape_rest)).astype(np.float32)
    new_shape = list(old_x.shape)
    new_shape[in_axis] = len(new_units)
    new_x = np.zeros(new_shape, dtype=np.float32)
    for j, u in enumerate(new_units):
        if u in old_units:
            src = np.take(old_x, [old_units.index(u)], axis=in_axis)
            idx = [slice(None)] * new_x.ndim
            idx[in_axis] = slice(j, j + 1)
            new_x[tuple(idx)] = src
    feeds_new = {new_input_name or input_name: new_x}
    feeds_new.update(extra_new_inputs or {})
    a = run(old, {input_name: old_x})[out_old]
    b = run(new, feeds_new)[out_new or out_old]
    if out_old_units is not None:
        shared = [u for u in out_old_units if u in out_new_units]
        a = np.take(a, [out_old_units.index(u) for u in shared], axis=out_axis)
        b = np.take(b, [out_new_units.index(u) for u in shared], axis=out_axis)
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.abs(a - b).max())


def torch_export(module, example, *, dynamo: bool, inputs=("obs",), outputs=("q",)) -> onnx.ModelProto:
    import tempfile

    import torch
    module.eval()
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "m.onnx")
        kwargs = {}
        if dynamo:
            batch = torch.export.Dim("batch", min=1, max=4096)
            kwargs["dynamic_shapes"] = tuple({0: batch} for _ in example)
        else:
            kwargs["dynamic_axes"] = {n: {0: "batch"} for n in list(inputs) + list(outputs)}
        with torch.no_grad(), quiet():
            torch.onnx.export(module, example, path, input_names=list(inputs), output_names=list(outputs),
                              dynamo=dynamo, opset_version=18 if dynamo else 17, **kwargs)
        return onnx.load(path)


def keras_export(model, input_shape, *, input_name="obs", output_name="q") -> onnx.ModelProto:
    import tensorflow as tf
    import tf2onnx
    spec = [tf.TensorSpec((None, *input_shape), tf.float32, name=input_name)]

    @tf.function(input_signature=spec)
    def f(x):
        return {output_name: model(x)}
    with quiet():
        proto, _ = tf2onnx.convert.from_function(f, input_signature=spec, opset=17)
    return proto


class quiet:
    """Silence exporters' chatter on stdout/stderr (they print progress lines)."""

    def __enter__(self):
        import sys
        self._fds = [os.dup(1), os.dup(2)]
        sys.stdout.flush()
        sys.stderr.flush()
        self._null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(self._null, 1)
        os.dup2(self._null, 2)

    def __exit__(self, *exc):
        import sys
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(self._fds[0], 1)
        os.dup2(self._fds[1], 2)
        for fd in self._fds + [self._null]:
            os.close(fd)
        return False


def layer_ids(model) -> dict[str, list[str]]:
    """layer id -> op types of the nodes that carry it (the converters' annotations)."""
    ids: dict[str, list[str]] = {}
    for n in model.graph.node:
        for p in n.metadata_props:
            if p.key == "onnx_surgery.layer_id":
                ids.setdefault(p.value, []).append(n.op_type)
    return ids


def perturb(model, delta=1.0):
    """A copy of `model` with `delta` added to every initializer that holds a framework tensor."""
    meta = {p.key: p.value for p in model.metadata_props}
    names = set()
    for e in json.loads(meta["onnx_surgery.param_map"])["params"]:
        if e["initializer"]:
            names.add(e["initializer"])
            names.update(e.get("copies", []))
            names.update(e.get("transposed_copies", []))
    out = onnx.ModelProto()
    out.CopyFrom(model)
    for init in out.graph.initializer:
        if init.name in names:
            arr = numpy_helper.to_array(init)
            init.CopyFrom(numpy_helper.from_array(arr + arr.dtype.type(delta), init.name))
    return out
