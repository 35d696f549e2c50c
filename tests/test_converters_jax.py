"""onnx_surgery.converters.jax: Flax NNX -> annotated ONNX (jax2onnx) -> load_weights, surgeries, torch <-> Flax.

Slow (about 30 s of CPU): each Flax module is traced by jax2onnx (JAX's compilation) and checked
in onnxruntime."""

from __future__ import annotations

import json
import os
import warnings

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import onnx  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from flax import nnx  # noqa: E402
from helpers import compare_shared, layer_ids, run  # noqa: E402
from torch import nn  # noqa: E402
from torch_models import TorchCNN, TorchMLP  # noqa: E402

import onnx_surgery  # noqa: E402
from onnx_surgery.converters import ConversionError  # noqa: E402
from onnx_surgery.converters import jax as cj  # noqa: E402
from onnx_surgery.converters import torch as ct  # noqa: E402

warnings.filterwarnings("ignore")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make(build, seed: int):
    """``build(rngs)`` with trained-looking values in every parameter (Flax starts biases at 0 and
    LayerNorm at 1, 0), drawn from ``seed``. Built abstractly and filled from numpy: Flax's own
    initialisers compile one XLA program per shape, seconds per module on a loaded CPU."""
    module = nnx.eval_shape(lambda: build(nnx.Rngs(0)))
    rng = np.random.default_rng(seed)
    state = nnx.state(module, nnx.Param)
    nnx.update(module, jax.tree.map(lambda v: jnp.asarray(rng.uniform(-0.5, 0.5, v.shape), v.dtype), state))
    stats = nnx.state(module, nnx.BatchStat)  # running mean and variance: positive
    nnx.update(module, jax.tree.map(lambda v: jnp.asarray(rng.uniform(0.5, 1.5, v.shape), v.dtype), stats))
    return module


def params(module: nnx.Module) -> dict[str, np.ndarray]:
    state = nnx.state(module, (nnx.Param, nnx.BatchStat))
    return {".".join(map(str, p)): np.asarray(v.get_value()) for p, v in nnx.to_flat_state(state)}


def param_map(model: onnx.ModelProto) -> dict:
    return json.loads(next(p.value for p in model.metadata_props if p.key == "onnx_surgery.param_map"))


def outputs(out) -> list[np.ndarray]:
    return [np.asarray(o) for o in jax.tree.leaves(out)]


# --------------------------------------------------------------------------
# one module per layer kind
# --------------------------------------------------------------------------


class MLP(nnx.Module):
    def __init__(self, n_in: int, hidden: int, rngs: nnx.Rngs, n_out: int = 3):
        self.fc1 = nnx.Linear(n_in, hidden, rngs=rngs)
        self.fc2 = nnx.Linear(hidden, hidden, rngs=rngs)
        self.q = nnx.Linear(hidden, n_out, rngs=rngs)

    def __call__(self, obs):
        return self.q(jnp.tanh(self.fc2(jax.nn.relu(self.fc1(obs)))))


class CNN(nnx.Module):
    def __init__(self, rngs: nnx.Rngs, filters: int = 4):
        self.conv1 = nnx.Conv(2, filters, (3, 3), padding="VALID", rngs=rngs)
        self.conv2 = nnx.Conv(filters, 3, (3, 3), rngs=rngs)
        self.out = nnx.Linear(3, 2, rngs=rngs)

    def __call__(self, img):  # NHWC
        x = self.conv2(jax.nn.relu(self.conv1(img)))
        return self.out(x.mean(axis=(1, 2)))


class Normed(nnx.Module):
    def __init__(self, rngs: nnx.Rngs):
        self.fc = nnx.Linear(4, 6, rngs=rngs)
        self.norm = nnx.LayerNorm(6, rngs=rngs)
        self.head = nnx.Linear(6, 2, rngs=rngs)

    def __call__(self, obs):
        return self.head(self.norm(self.fc(obs)))


class Bag(nnx.Module):
    def __init__(self, rngs: nnx.Rngs):
        self.embed = nnx.Embed(10, 4, rngs=rngs)
        self.head = nnx.Linear(4, 3, rngs=rngs)

    def __call__(self, ids):
        return self.head(self.embed(ids).mean(axis=1))


class Attention(nnx.Module):
    def __init__(self, rngs: nnx.Rngs):
        self.attn = nnx.MultiHeadAttention(num_heads=2, in_features=8, qkv_features=8, decode=False, rngs=rngs)
        self.head = nnx.Linear(8, 2, rngs=rngs)

    def __call__(self, x):
        return self.head(self.attn(x).mean(axis=1))


class Step(nnx.Module):
    """One step of an LSTM cell: (h, c, x) -> (h', c')."""

    def __init__(self, rngs: nnx.Rngs, optimized: bool = False):
        cls = nnx.OptimizedLSTMCell if optimized else nnx.LSTMCell
        self.cell = cls(3, 4, rngs=rngs)

    def __call__(self, h, c, x):
        (c2, h2), _ = self.cell((c, h), x)
        return h2, c2


class Block(nnx.Module):
    def __init__(self, rngs: nnx.Rngs):
        self.linear = nnx.Linear(4, 4, rngs=rngs)

    def __call__(self, x):
        return jax.nn.gelu(self.linear(x))


class Encoder(nnx.Module):
    def __init__(self, rngs: nnx.Rngs):
        self.layers = nnx.List([Block(rngs), Block(rngs)])

    def __call__(self, x):
        for layer in self.layers:
            x = layer(x)
        return x


class Nested(nnx.Module):
    """Layer ids are attribute paths, list indices included."""

    def __init__(self, rngs: nnx.Rngs):
        self.encoder = Encoder(rngs)
        self.head = nnx.Linear(4, 2, rngs=rngs)

    def __call__(self, x):
        return self.head(self.encoder(x))


class Normalised(nnx.Module):
    """BatchNorm and Dropout: exported in inference mode whatever mode the module is in."""

    def __init__(self, rngs: nnx.Rngs):
        self.fc = nnx.Linear(3, 4, rngs=rngs)
        self.bn = nnx.BatchNorm(4, rngs=rngs)
        self.drop = nnx.Dropout(0.5, rngs=rngs)
        self.out = nnx.Linear(4, 2, rngs=rngs)

    def __call__(self, x):
        return self.out(self.drop(self.bn(self.fc(x))))


def _f32(*shape: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


CASES = {
    "linear": (lambda r: MLP(3, 5, r), lambda: (_f32(2, 3),), {"fc1", "fc2", "q"}),
    "conv": (lambda r: CNN(r), lambda: (_f32(2, 6, 6, 2),), {"conv1", "conv2", "out"}),
    "layernorm": (lambda r: Normed(r), lambda: (_f32(2, 4),), {"fc", "norm", "head"}),
    "embed": (
        lambda r: Bag(r),
        lambda: (np.random.default_rng(0).integers(0, 10, (2, 5)).astype(np.int32),),
        {"embed", "head"},
    ),
    "attention": (
        lambda r: Attention(r),
        lambda: (_f32(2, 5, 8),),
        {"attn.query", "attn.key", "attn.value", "attn.out", "head"},
    ),
    "nested": (
        lambda r: Nested(r),
        lambda: (_f32(2, 4),),
        {"encoder.layers.0.linear", "encoder.layers.1.linear", "head"},
    ),
    "batchnorm": (lambda r: Normalised(r), lambda: (_f32(2, 3),), {"fc", "bn", "out"}),
    "lstmcell": (
        lambda r: Step(r),
        lambda: (_f32(2, 4), _f32(2, 4, seed=1), _f32(2, 3, seed=2)),
        {f"cell.{g}" for g in ("ii", "if_", "ig", "io", "hi", "hf", "hg", "ho")},
    ),
    "optimizedlstmcell": (
        lambda r: Step(r, optimized=True),
        lambda: (_f32(2, 4), _f32(2, 4, seed=1), _f32(2, 3, seed=2)),
        {"cell"},  # one ONNX LSTM node
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_round_trip(name, tmp_path):
    build, inputs, ids = CASES[name]
    old = make(build, 1)
    args = inputs()
    model = cj.export(old, args, tmp_path / "m.onnx")
    old.eval()  # (a no-op but for BatchNorm and Dropout, which export in inference mode)
    assert set(layer_ids(model)) == ids
    # onnxruntime on the file reproduces the module
    feeds = dict(zip([v.name for v in model.graph.input], args))
    for got, want in zip(run(model, feeds).values(), outputs(old(*args))):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    fresh = make(build, 7)  # other random weights
    loaded = cj.load_weights(fresh, tmp_path / "m.onnx")
    fresh.eval()
    assert sorted(loaded) == sorted(params(old))
    for a, b in zip(outputs(fresh(*args)), outputs(old(*args))):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    for key, value in params(old).items():
        np.testing.assert_array_equal(params(fresh)[key], value)


def test_param_map_layouts():
    model = cj.export(make(lambda r: CNN(r), 1), _f32(2, 6, 6, 2))
    doc = json.loads(next(p.value for p in model.metadata_props if p.key == "onnx_surgery.param_map"))
    by = {e["param"]: e for e in doc["params"]}
    assert doc["framework"] == "jax" and doc["exporter"] == "jax2onnx"
    assert by["conv1.kernel"]["transform"] == "permute" and by["conv1.kernel"]["perm"] == [3, 2, 0, 1]
    assert by["out.kernel"]["transform"] == "identity"  # [in, out], read by Gemm with transB=0
    attn = json.loads(
        next(
            p.value
            for p in cj.export(make(lambda r: Attention(r), 1), _f32(2, 5, 8)).metadata_props
            if p.key == "onnx_surgery.param_map"
        )
    )
    kinds = {e["param"]: e["transform"] for e in attn["params"]}
    assert kinds["attn.query.kernel"] == kinds["attn.out.kernel"] == kinds["attn.query.bias"] == "reshape"


def test_export_leaves_the_module_untouched_and_names_units(tmp_path):
    m = make(lambda r: MLP(2, 4, r), 1)
    before = params(m)
    model = cj.export(m, _f32(3, 2), input_names=["obs"], output_names=["q"], units={"obs": ["x", "theta"]})
    for key, value in before.items():
        np.testing.assert_array_equal(params(m)[key], value)
    assert [v.name for v in model.graph.input] == ["obs"] and [v.name for v in model.graph.output] == ["q"]
    assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_param  # dynamic batch
    # float64 example data (numpy's default) makes a float32 graph, as JAX computes without x64
    wide = cj.export(m, np.zeros((3, 2)))
    assert wide.graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert json.loads(next(p.value for p in model.metadata_props if p.key == "onnx_surgery.units.obs")) == [
        "x",
        "theta",
    ]


def test_export_runs_in_inference_mode_and_restores_the_training_flags():
    m = make(lambda r: Normalised(r), 1)
    assert not m.bn.use_running_average and not m.drop.deterministic  # training mode
    before = params(m)
    model = cj.export(m, _f32(4, 3))  # checked against the inference-mode forward
    assert not m.bn.use_running_average and not m.drop.deterministic
    for key, value in before.items():  # a training forward would have moved the running statistics
        np.testing.assert_array_equal(params(m)[key], value)
    assert {e["param"]: e["kind"] for e in param_map(model)["params"]}["bn.mean"] == "buffer"


def test_conv_with_nchw_input():
    m = make(lambda r: CNN(r), 1)
    x = _f32(2, 6, 6, 2)
    model = cj.export(m, x, input_names=["img"], inputs_as_nchw=["img"])
    assert [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim][1:] == [2, 6, 6]
    got = run(model, {"img": x.transpose(0, 3, 1, 2)})
    np.testing.assert_allclose(next(iter(got.values())), np.asarray(m(x)), rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------
# surgery
# --------------------------------------------------------------------------

OLD_UNITS = ["x", "theta"]
NEW_UNITS = ["x", "x_dot", "theta", "theta_dot"]


def test_flax_surgery_more_inputs_and_a_wider_hidden_layer(tmp_path):
    old = make(lambda r: MLP(2, 8, r), 1)
    cj.export(old, _f32(2, 2), tmp_path / "old.onnx", units={"obs": OLD_UNITS})
    new = make(lambda r: MLP(4, 16, r), 2)
    cj.export(new, _f32(2, 4), tmp_path / "new.onnx", units={"obs": NEW_UNITS})
    result = onnx_surgery.surgery(tmp_path / "old.onnx", tmp_path / "new.onnx")
    assert result.verification is not None and result.verification.preserved, str(result)
    # our own onnxruntime comparison: same values on shared inputs, zero on the new ones
    old_model = onnx.load(tmp_path / "old.onnx")
    assert compare_shared(old_model, result.model, old_units=OLD_UNITS, new_units=NEW_UNITS, out_old="output_0") <= 1e-5
    cj.load_weights(new, result)
    x = _f32(9, 2, seed=3)
    x_new = np.zeros((9, 4), np.float32)
    x_new[:, [0, 2]] = x
    np.testing.assert_allclose(np.asarray(new(x_new)), np.asarray(old(x)), rtol=1e-5, atol=1e-5)


def _surgery(tmp_path, old, old_args, new, new_args, **kw):
    cj.export(old, old_args, tmp_path / "old.onnx", **kw)
    cj.export(new, new_args, tmp_path / "new.onnx", **kw)
    result = onnx_surgery.surgery(tmp_path / "old.onnx", tmp_path / "new.onnx")
    assert result.verification is not None and result.verification.preserved, str(result)
    cj.load_weights(new, result)
    return result


def test_flax_cnn_surgery_more_filters(tmp_path):
    old, new = make(lambda r: CNN(r), 1), make(lambda r: CNN(r, filters=6), 2)
    _surgery(tmp_path, old, _f32(2, 6, 6, 2), new, _f32(2, 6, 6, 2), input_names=["img"])
    x = _f32(3, 6, 6, 2, seed=5)
    np.testing.assert_allclose(np.asarray(new(x)), np.asarray(old(x)), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("optimized", [False, True], ids=["lstmcell", "optimizedlstmcell"])
def test_lstm_cell_step_surgery_more_inputs(optimized, tmp_path):
    class Cell(nnx.Module):
        def __init__(self, rngs: nnx.Rngs, n_in: int):
            self.cell = (nnx.OptimizedLSTMCell if optimized else nnx.LSTMCell)(n_in, 4, rngs=rngs)

        def __call__(self, h, c, x):
            (c2, h2), _ = self.cell((c, h), x)
            return h2, c2

    old, new = make(lambda r: Cell(r, 3), 1), make(lambda r: Cell(r, 5), 2)
    h, c = _f32(2, 4), _f32(2, 4, seed=1)
    _surgery(tmp_path, old, (h, c, _f32(2, 3)), new, (h, c, _f32(2, 5)))
    x = _f32(2, 3, seed=2)
    for a, b in zip(outputs(new(h, c, np.concatenate([x, np.zeros((2, 2), np.float32)], 1))), outputs(old(h, c, x))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("optimized", [False, True], ids=["lstmcell", "optimizedlstmcell"])
def test_lstm_cell_step_surgery_more_hidden_units(optimized, tmp_path):
    class Cell(nnx.Module):
        def __init__(self, rngs: nnx.Rngs, hidden: int):
            self.cell = (nnx.OptimizedLSTMCell if optimized else nnx.LSTMCell)(3, hidden, rngs=rngs)

        def __call__(self, h, c, x):
            (c2, h2), _ = self.cell((c, h), x)
            return h2, c2

    old, new = make(lambda r: Cell(r, 4), 1), make(lambda r: Cell(r, 6), 2)
    h, c, x = _f32(2, 4), _f32(2, 4, seed=1), _f32(2, 3, seed=2)
    if optimized:  # one ONNX LSTM node; LSTMCell keeps a Gemm per gate and projection
        model = cj.export(old, (h, c, x))
        assert layer_ids(model) == {"cell": ["LSTM"]}
        by = {e["param"]: e for e in param_map(model)["params"]}
        slots = [by[f"cell.{k}"]["slot"] for k in ("dense_i.kernel", "dense_h.kernel", "dense_h.bias")]
        assert slots == ["W", "R", "B_sum"]
        assert by["cell.dense_i.kernel"]["gate_perm"] == [0, 3, 1, 2]  # Flax i, f, g, o -> ONNX i, o, f, c
    _surgery(tmp_path, old, (h, c, x), new, (_f32(2, 6), _f32(2, 6, seed=1), x))  # two hidden units more
    pad = np.zeros((2, 2), np.float32)
    got = outputs(new(np.concatenate([h, pad], 1), np.concatenate([c, pad], 1), x))
    for a, b in zip(got, outputs(old(h, c, x))):
        np.testing.assert_allclose(a[:, :4], b, rtol=1e-5, atol=1e-5)


def test_attention_surgery_wider_head(tmp_path):
    class Att(nnx.Module):
        def __init__(self, rngs: nnx.Rngs, n_out: int):
            self.attn = nnx.MultiHeadAttention(num_heads=2, in_features=8, qkv_features=8, decode=False, rngs=rngs)
            self.head = nnx.Linear(8, n_out, rngs=rngs)

        def __call__(self, x):
            return self.head(self.attn(x).mean(axis=1))

    old, new = make(lambda r: Att(r, 2), 1), make(lambda r: Att(r, 3), 2)
    _surgery(tmp_path, old, _f32(2, 5, 8), new, _f32(2, 5, 8))
    x = _f32(3, 5, 8, seed=4)
    np.testing.assert_allclose(np.asarray(new(x))[:, :2], np.asarray(old(x)), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(new.attn.query.kernel.get_value()), old.attn.query.kernel.get_value())


@pytest.mark.parametrize(
    "old_shape, new_shape",
    [((2, 8, 8), (3, 12, 8)), ((2, 8, 8), (2, 8, 10))],
    ids=["one-more-head", "wider-input"],
)
def test_attention_surgery_more_heads_or_inputs(old_shape, new_shape, tmp_path):
    """(heads, qkv_features, in_features): a head more (head_dim 4 kept), or two more input features."""

    class Att(nnx.Module):
        def __init__(self, rngs: nnx.Rngs, heads: int, feats: int, d_in: int):
            self.attn = nnx.MultiHeadAttention(
                num_heads=heads, in_features=d_in, qkv_features=feats, out_features=8, decode=False, rngs=rngs
            )
            self.head = nnx.Linear(8, 2, rngs=rngs)

        def __call__(self, x):
            return self.head(self.attn(x).mean(axis=1))

    old, new = make(lambda r: Att(r, *old_shape), 1), make(lambda r: Att(r, *new_shape), 2)
    d_old, d_new = old_shape[2], new_shape[2]
    _surgery(tmp_path, old, _f32(2, 5, d_old), new, _f32(2, 5, d_new))
    x = _f32(3, 5, d_old, seed=4)
    x_new = np.concatenate([x, np.zeros((3, 5, d_new - d_old), np.float32)], axis=2)
    np.testing.assert_allclose(np.asarray(new(x_new)), np.asarray(old(x)), rtol=1e-5, atol=1e-5)



def torch_forward(module: nn.Module, x: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return module(torch.as_tensor(x)).numpy()


def test_torch_mlp_into_flax(tmp_path):
    torch.manual_seed(0)
    old = TorchMLP(2, 8).eval()
    ct.export(
        old, (torch.randn(2, 2),), tmp_path / "old.onnx", dynamo=False, output_names=["q"], units={"obs": OLD_UNITS}
    )
    new = make(lambda r: MLP(4, 12, r), 2)  # two observations more, 4 hidden units more
    cj.export(new, _f32(2, 4), tmp_path / "new.onnx", output_names=["q"], units={"obs": NEW_UNITS})
    result = onnx_surgery.surgery(tmp_path / "old.onnx", tmp_path / "new.onnx")
    assert result.verification is not None and result.verification.preserved, str(result)
    cj.load_weights(new, result)
    x = _f32(9, 2, seed=3)
    x_new = np.zeros((9, 4), np.float32)
    x_new[:, [0, 2]] = x
    np.testing.assert_allclose(np.asarray(new(x_new)), torch_forward(old, x), rtol=1e-5, atol=1e-5)
    # torch weight [out, in] arrives as the Flax kernel [in, out]
    np.testing.assert_allclose(np.asarray(new.fc1.kernel.get_value())[[0, 2], :8], old.fc1.weight.detach().numpy().T)


def test_flax_mlp_into_torch(tmp_path):
    old = make(lambda r: MLP(2, 8, r), 1)
    cj.export(old, _f32(2, 2), tmp_path / "old.onnx", output_names=["q"], units={"obs": OLD_UNITS})
    torch.manual_seed(0)
    new = TorchMLP(4, 10).eval()
    ct.export(
        new, (torch.randn(2, 4),), tmp_path / "new.onnx", dynamo=False, output_names=["q"], units={"obs": NEW_UNITS}
    )
    result = onnx_surgery.surgery(tmp_path / "old.onnx", tmp_path / "new.onnx")
    assert result.verification is not None and result.verification.preserved, str(result)
    ct.load_weights(new, result)
    x = _f32(9, 2, seed=3)
    x_new = np.zeros((9, 4), np.float32)
    x_new[:, [0, 2]] = x
    np.testing.assert_allclose(torch_forward(new, x_new), np.asarray(old(x)), rtol=1e-5, atol=1e-5)



def test_torch_cnn_into_flax_with_more_filters(tmp_path):
    torch.manual_seed(0)
    old = TorchCNN(filters=4).eval()
    ct.export(old, (torch.randn(2, 2, 7, 7),), tmp_path / "old.onnx", dynamo=False, output_names=["output_0"])
    new = make(lambda r: CNN(r, filters=6), 2)
    # the ONNX input is made channels-first like torch's (jax2onnx adds the Transpose)
    cj.export(new, _f32(2, 7, 7, 2), tmp_path / "new.onnx", input_names=["img"], inputs_as_nchw=["img"])
    result = onnx_surgery.surgery(tmp_path / "old.onnx", tmp_path / "new.onnx")
    assert result.verification is not None and result.verification.preserved, str(result)
    cj.load_weights(new, result)
    x = _f32(3, 7, 7, 2, seed=5)  # NHWC for Flax
    np.testing.assert_allclose(np.asarray(new(x)), torch_forward(old, x.transpose(0, 3, 1, 2)), rtol=1e-5, atol=1e-5)
    # OIHW -> HWIO
    np.testing.assert_allclose(
        np.asarray(new.conv1.kernel.get_value())[..., :4], old.conv1.weight.detach().numpy().transpose(2, 3, 1, 0)
    )


# --------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------


def test_bad_input_is_a_one_line_conversion_error(tmp_path):
    m = make(lambda r: MLP(2, 4, r), 0)
    model = cj.export(m, _f32(2, 2))
    cases = [
        lambda: cj.export(nn.Linear(2, 3), _f32(2, 2)),  # not an NNX module
        lambda: cj.export(m, [[0.0, 1.0]]),  # not an array
        lambda: cj.export(m, _f32(2, 3)),  # does not run on it
        lambda: cj.export(m, _f32(2, 2), input_names=["a", "b"]),
        lambda: cj.export(m, _f32(2, 2), dynamic_batch="yes"),
        lambda: cj.export(make(lambda r: nnx.RNN(nnx.LSTMCell(2, 3, rngs=r)), 0), _f32(2, 5, 2)),  # a scan over time
        lambda: cj.load_weights(m, tmp_path / "missing.onnx"),
        lambda: cj.load_weights(m, 42),
        lambda: cj.load_weights("not a module", model),
        lambda: cj.load_weights(m, ct.export(nn.Linear(2, 3), (torch.randn(2, 2),))),  # another framework
    ]
    for case in cases:
        with pytest.raises(ConversionError) as info:
            case()
        assert "\n" not in str(info.value), str(info.value)
    with pytest.raises(ConversionError, match="export the cell's step"):
        cases[5]()


def test_load_into_another_architecture_is_all_or_nothing():
    model = cj.export(make(lambda r: MLP(2, 8, r), 1), _f32(2, 2))
    other = make(lambda r: MLP(2, 6, r), 1)
    before = params(other)
    with pytest.raises(ConversionError, match="does not fit"):
        cj.load_weights(other, model)
    for key, value in before.items():
        np.testing.assert_array_equal(params(other)[key], value)
    with pytest.raises(ConversionError, match="does not exist"):
        cj.load_weights(make(lambda r: Normed(r), 0), model)
