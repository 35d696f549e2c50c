"""Benchmark model pairs, built with onnx.helper and numpy (no framework needed).

Every builder writes an (old, new) pair of ONNX files: the old model stands for
the trained one, the new for the changed, untrained architecture. Weights are
random; what is measured is the cost of moving them, not what they compute.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper

from onnx_surgery.contract import LAYER_ID

F32 = TensorProto.FLOAT


def _rand(rng, shape, scale):
    return (rng.standard_normal(shape, dtype=np.float32) * np.float32(scale))


def _init(name, arr):
    t = onnx.TensorProto()
    t.name, t.data_type = name, F32
    t.dims.extend(arr.shape)
    t.raw_data = np.ascontiguousarray(arr, dtype=np.float32).tobytes()
    return t


def _tag(node, lid):
    p = node.metadata_props.add()
    p.key, p.value = LAYER_ID, lid
    return node


def _model(nodes, inits, inputs, outputs, name):
    graph = helper.make_graph(nodes, name, inputs, outputs, initializer=inits)
    m = helper.make_model(graph, opset_imports=[helper.make_operatorsetid("", 17)], producer_name="onnx-surgery-bench")
    m.ir_version = 8
    return m


def n_params(model: onnx.ModelProto) -> int:
    total = 0
    for t in model.graph.initializer:
        n = 1
        for d in t.dims:
            n *= d
        total += n
    return total


# -- OpenAI-Five-scale policy: input MLP -> 4096-unit LSTM -> dense heads ----------------

FIVE = dict(obs=1536, hidden=4096, lstm=4096, actions=256)


def five(obs: int, actions: int, seed: int, hidden=4096, lstm=4096) -> onnx.ModelProto:
    rng = np.random.default_rng(seed)
    inits, nodes = [], []
    x = "obs"
    dims = [(obs, hidden, "mlp1"), (hidden, lstm, "mlp2")]
    for i, (a, b, lid) in enumerate(dims):
        inits += [_init(f"{lid}.weight", _rand(rng, (a, b), 1 / np.sqrt(a))), _init(f"{lid}.bias", _rand(rng, (b,), 0.01))]
        nodes.append(_tag(helper.make_node("MatMul", [x, f"{lid}.weight"], [f"{lid}.mm"], name=f"/{lid}/MatMul"), lid))
        nodes.append(helper.make_node("Add", [f"{lid}.mm", f"{lid}.bias"], [f"{lid}.out"], name=f"/{lid}/Add"))
        nodes.append(helper.make_node("Relu", [f"{lid}.out"], [f"{lid}.act"], name=f"/{lid}/Relu"))
        x = f"{lid}.act"
    h = lstm
    inits += [_init("lstm.W", _rand(rng, (1, 4 * h, lstm), 1 / np.sqrt(lstm))),
              _init("lstm.R", _rand(rng, (1, 4 * h, h), 1 / np.sqrt(h))),
              _init("lstm.B", _rand(rng, (1, 8 * h), 0.01))]
    nodes.append(_tag(helper.make_node("LSTM", [x, "lstm.W", "lstm.R", "lstm.B"], ["lstm.Y"], name="/lstm/LSTM",
                                       hidden_size=h), "lstm"))
    axes = onnx.numpy_helper.from_array(np.array([1], dtype=np.int64), "lstm.squeeze_axes")
    inits.append(axes)
    nodes.append(helper.make_node("Squeeze", ["lstm.Y", "lstm.squeeze_axes"], ["core"], name="/lstm/Squeeze"))
    outs = []
    for lid, n in (("policy", actions), ("value", 1)):
        inits += [_init(f"{lid}.weight", _rand(rng, (h, n), 1 / np.sqrt(h))), _init(f"{lid}.bias", _rand(rng, (n,), 0.01))]
        nodes.append(_tag(helper.make_node("MatMul", ["core", f"{lid}.weight"], [f"{lid}.mm"], name=f"/{lid}/MatMul"), lid))
        nodes.append(helper.make_node("Add", [f"{lid}.mm", f"{lid}.bias"], [lid], name=f"/{lid}/Add"))
        outs.append(helper.make_tensor_value_info(lid, F32, ["seq", "batch", n]))
    inputs = [helper.make_tensor_value_info("obs", F32, ["seq", "batch", obs])]
    return _model(nodes, inits, inputs, outs, "five")


def five_pair(folder: Path, scale: float = 1.0) -> tuple[Path, Path]:
    """~159M parameters at scale 1; the new model has 16 more observations and 2 more actions."""
    h = max(8, int(FIVE["lstm"] * scale))
    obs = max(8, int(FIVE["obs"] * scale))
    act = max(4, int(FIVE["actions"] * scale))
    old = five(obs, act, 1, hidden=h, lstm=h)
    new = five(obs + 16, act + 2, 2, hidden=h, lstm=h)
    return _save_pair(folder, "five", old, new)


# -- a deep plain conv stack of ResNet-50's size, one stage widened ------------------------

CNN_STAGES = [(64, 3), (128, 4), (256, 6), (512, 8)]


def cnn(stages, seed: int, classes: int = 1000, image: int = 32) -> onnx.ModelProto:
    rng = np.random.default_rng(seed)
    inits, nodes = [], []
    x, c_in = "image", 3
    for s, (c, n) in enumerate(stages):
        for j in range(n):
            lid = f"s{s}c{j}"
            stride = 2 if (j == 0 and s > 0) else 1
            inits.append(_init(f"{lid}.weight", _rand(rng, (c, c_in, 3, 3), np.sqrt(2 / (9 * c_in)))))
            nodes.append(_tag(helper.make_node("Conv", [x, f"{lid}.weight"], [f"{lid}.conv"], name=f"/{lid}/Conv",
                                               kernel_shape=[3, 3], pads=[1, 1, 1, 1], strides=[stride, stride]), lid))
            bn = f"{lid}.bn"
            inits += [_init(f"{bn}.scale", 1 + _rand(rng, (c,), 0.1)), _init(f"{bn}.bias", _rand(rng, (c,), 0.1)),
                      _init(f"{bn}.mean", _rand(rng, (c,), 0.1)), _init(f"{bn}.var", 1 + np.abs(_rand(rng, (c,), 0.1)))]
            nodes.append(_tag(helper.make_node("BatchNormalization", [f"{lid}.conv", f"{bn}.scale", f"{bn}.bias", f"{bn}.mean",
                                                                      f"{bn}.var"], [f"{bn}.out"], name=f"/{bn}/BN"), bn))
            nodes.append(helper.make_node("Relu", [f"{bn}.out"], [f"{lid}.act"], name=f"/{lid}/Relu"))
            x, c_in = f"{lid}.act", c
    nodes.append(helper.make_node("Conv", [x, "expand.weight"], ["expand.out"], name="/expand/Conv", kernel_shape=[1, 1]))
    _tag(nodes[-1], "expand")
    inits.append(_init("expand.weight", _rand(rng, (2048, c_in, 1, 1), np.sqrt(2 / c_in))))
    nodes.append(helper.make_node("Relu", ["expand.out"], ["expand.act"]))
    nodes.append(helper.make_node("GlobalAveragePool", ["expand.act"], ["pool"]))
    nodes.append(helper.make_node("Flatten", ["pool"], ["flat"], axis=1))
    inits += [_init("fc.weight", _rand(rng, (classes, 2048), 1 / np.sqrt(2048))), _init("fc.bias", _rand(rng, (classes,), 0.01))]
    nodes.append(_tag(helper.make_node("Gemm", ["flat", "fc.weight", "fc.bias"], ["logits"], name="/fc/Gemm", transB=1), "fc"))
    inputs = [helper.make_tensor_value_info("image", F32, ["batch", 3, image, image])]
    outputs = [helper.make_tensor_value_info("logits", F32, ["batch", classes])]
    return _model(nodes, inits, inputs, outputs, "cnn")


def cnn_pair(folder: Path, small: bool = False) -> tuple[Path, Path]:
    """~25M parameters; the new model's third stage is 320 channels wide instead of 256."""
    stages = [(16, 1), (32, 2), (64, 2), (128, 2)] if small else CNN_STAGES
    wide = [(c if i != 2 else c + c // 4, n) for i, (c, n) in enumerate(stages)]
    return _save_pair(folder, "cnn", cnn(stages, 1), cnn(wide, 2))


# -- a wide MLP, written as external data when over 2 GB --------------------------------------

def _mlp_layers(width: int, depth: int, inputs: int, outputs: int, widen: int):
    """(layer id, in, out) of an MLP: in -> width x depth -> out; hidden layer 2 is `widen` units wider."""
    sizes = [inputs] + [width] * depth + [outputs]
    if widen and depth >= 2:
        sizes[2] += widen
    return [(f"fc{i}", sizes[i], sizes[i + 1]) for i in range(len(sizes) - 1)]


def write_mlp(path: Path, width: int, depth: int, seed: int, *, inputs=64, outputs=64, widen=0,
              external: bool | None = None) -> Path:
    """Write an MLP tensor by tensor. With external=True (default: when over 2 GB) its tensors go to
    `<name>.data` beside it, 4 KiB aligned, generated in slabs so that the builder itself stays small."""
    layers = _mlp_layers(width, depth, inputs, outputs, widen)
    total = sum(4 * (a * b + b) for _, a, b in layers)
    if external is None:
        external = total > 2**31 - 2**24
    rng = np.random.default_rng(seed)
    # a pool of random values reused slab by slab: generating 1e9 normals would dominate the build
    pool = rng.standard_normal(1 << 22, dtype=np.float32)
    nodes, inits = [], []
    x = "x"
    data_name = path.name + ".data"
    fh = open(path.parent / data_name, "wb") if external else None
    offset = 0

    def slabs(n, scale, slab=1 << 24):
        shift = int(rng.integers(0, pool.size))
        for done in range(0, n, slab):
            k = min(slab, n - done)
            idx = (np.arange(done, done + k, dtype=np.int64) * 7 + shift) % pool.size
            yield (pool[idx] * np.float32(scale)).tobytes()

    def tensor(name, shape, scale):
        nonlocal offset
        t = onnx.TensorProto()
        t.name, t.data_type = name, F32
        t.dims.extend(shape)
        n = int(np.prod(shape))
        if not external:
            t.raw_data = b"".join(slabs(n, scale))
            return t
        pad = (-offset) % 4096
        fh.write(b"\0" * pad)
        offset += pad
        start = offset
        for chunk in slabs(n, scale):
            fh.write(chunk)
        offset += 4 * n
        t.data_location = TensorProto.EXTERNAL
        for k, v in (("location", data_name), ("offset", str(start)), ("length", str(4 * n))):
            e = t.external_data.add()
            e.key, e.value = k, v
        return t

    for lid, a, b in layers:
        inits.append(tensor(f"{lid}.weight", (b, a), 1 / np.sqrt(a)))
        inits.append(tensor(f"{lid}.bias", (b,), 0.01))
        out = lid if lid == layers[-1][0] else f"{lid}.out"
        nodes.append(_tag(helper.make_node("Gemm", [x, f"{lid}.weight", f"{lid}.bias"], [out], name=f"/{lid}/Gemm",
                                           transB=1), lid))
        if lid != layers[-1][0]:
            nodes.append(helper.make_node("Relu", [out], [f"{lid}.act"], name=f"/{lid}/Relu"))
            x = f"{lid}.act"
    if fh is not None:
        fh.close()
    m = _model(nodes, inits, [helper.make_tensor_value_info("x", F32, ["batch", inputs])],
               [helper.make_tensor_value_info(layers[-1][0], F32, ["batch", outputs])], "mlp")
    with open(path, "wb") as f:
        f.write(m.SerializeToString())
    return path


def mlp_pair(folder: Path, width: int, depth: int = 4, widen: int | None = None, external: bool | None = None,
             name: str = "mlp") -> tuple[Path, Path]:
    """Old and new MLP; in the new one hidden layer fc1 (and so fc2's input) is wider."""
    widen = max(1, width // 16) if widen is None else widen
    folder.mkdir(parents=True, exist_ok=True)
    old = write_mlp(folder / f"{name}_old.onnx", width, depth, 1, external=external)
    new = write_mlp(folder / f"{name}_new.onnx", width, depth, 2, widen=widen, external=external)
    return old, new


def mlp_params(width: int, depth: int = 4, inputs=64, outputs=64, widen=0) -> int:
    return sum(a * b + b for _, a, b in _mlp_layers(width, depth, inputs, outputs, widen))


def _save_pair(folder: Path, name: str, old: onnx.ModelProto, new: onnx.ModelProto) -> tuple[Path, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for tag, m in (("old", old), ("new", new)):
        p = folder / f"{name}_{tag}.onnx"
        with open(p, "wb") as f:
            f.write(m.SerializeToString())
        paths.append(p)
    return paths[0], paths[1]


def files_bytes(path: Path) -> int:
    """The bytes of a model: its file and its external data files."""
    total = os.path.getsize(path)
    data = Path(str(path) + ".data")
    if data.exists():
        total += os.path.getsize(data)
    return total
