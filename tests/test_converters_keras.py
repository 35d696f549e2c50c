"""converters.keras: Keras 3 -> tf2onnx with ids and a parameter map, weights back with set_weights.

Slow (about a minute): TensorFlow's import and tf2onnx's conversion of each model (a GRU's Loop is
fused back into a GRU node)."""
from __future__ import annotations

import json
import os
import warnings

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import numpy as np  # noqa: E402
import onnx  # noqa: E402
import onnxruntime as ort  # noqa: E402
import pytest  # noqa: E402

from helpers import layer_ids, perturb  # noqa: E402

import keras  # noqa: E402

from onnx_surgery.converters import ConversionError  # noqa: E402
from onnx_surgery.converters import keras as ck  # noqa: E402

warnings.filterwarnings("ignore")
TOL = dict(rtol=1e-5, atol=1e-5)
L = keras.layers


# --------------------------------------------------------------------------- models

def dense(n_in=4, hidden=8):
    inp = keras.Input((n_in,), name="obs")
    x = L.Dense(hidden, activation="relu", name="fc1")(inp)
    x = L.Dense(hidden, activation="tanh", name="fc2")(x)
    return keras.Model(inp, L.Dense(3, name="q")(x))


def conv(filters=4):
    inp = keras.Input((8, 8, 2), name="img")
    x = L.Conv2D(filters, 3, activation="relu", name="conv1")(inp)
    x = L.Conv2D(3, 3, padding="same", name="conv2")(x)
    x = L.Flatten()(x)
    return keras.Model(inp, L.Dense(2, name="out")(x))


def lstm(units=4):
    inp = keras.Input((5, 3), name="seq")
    x = L.LSTM(units, return_sequences=True, name="lstm1")(inp)
    x = L.LSTM(3, name="lstm2")(x)
    return keras.Model(inp, L.Dense(2, name="out")(x))


def gru(units=4):
    inp = keras.Input((5, 3), name="seq")
    x = L.GRU(units, return_sequences=True, name="gru1")(inp)  # reset_after=True (default)
    x = L.GRU(3, reset_after=False, name="gru2")(x)
    return keras.Model(inp, L.Dense(2, name="out")(x))


def batchnorm():
    inp = keras.Input((6, 6, 2), name="img")
    x = L.Conv2D(3, 3, name="conv")(inp)
    x = L.BatchNormalization(name="bn")(x)
    x = L.Flatten()(x)
    x = L.Dense(4, name="fc")(x)
    x = L.BatchNormalization(name="bn1d")(x)
    return keras.Model(inp, L.Dense(2, name="out")(x))


CASES = {
    "dense": (dense, {"fc1": ["MatMul", "Add"], "fc2": ["MatMul", "Add"], "q": ["MatMul", "Add"]}),
    "conv2d": (conv, {"conv1": ["Conv"], "conv2": ["Conv"], "out": ["MatMul", "Add"]}),
    "lstm": (lstm, {"lstm1": ["LSTM"], "lstm2": ["LSTM"], "out": ["MatMul", "Add"]}),
    "gru": (gru, {"gru1": ["GRU"], "gru2": ["GRU"], "out": ["MatMul", "Add"]}),
    "batchnorm": (batchnorm, {"conv": ["Conv"], "bn": ["BatchNormalization"], "fc": ["MatMul", "Add"],
                              "bn1d": ["BatchNormalization"], "out": ["MatMul", "Add"]}),
}


def build(name, seed, **kw):
    keras.utils.set_random_seed(seed)
    model = CASES[name][0](**kw)
    rng = np.random.default_rng(seed)
    weights = []
    for v in model.weights:  # non-zero biases, non-trivial BatchNorm statistics
        w = np.array(v.numpy())
        if v.path.endswith("moving_variance"):
            w = rng.uniform(0.5, 2.0, w.shape)
        elif w.ndim == 1 or v.path.endswith("/bias"):
            w = rng.uniform(-0.5, 0.5, w.shape)
        weights.append(w.astype(np.float32))
    model.set_weights(weights)
    return model


def sample(model, batch=3, seed=1):
    rng = np.random.default_rng(seed)
    return rng.standard_normal((batch, *model.inputs[0].shape[1:])).astype(np.float32)


# --------------------------------------------------------------------------- helpers

_EXPORTS: dict = {}


def exported(name):
    if name not in _EXPORTS:
        model = build(name, 0)
        _EXPORTS[name] = (model, ck.export(model))
    return _EXPORTS[name]


def run(model, x):
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(None, {model.graph.input[0].name: x})[0]


def param_map(model):
    return json.loads({p.key: p.value for p in model.metadata_props}["onnx_surgery.param_map"])






def weights_of(model):
    return [np.array(w) for w in model.get_weights()]


# --------------------------------------------------------------------------- round trips

@pytest.mark.parametrize("name", list(CASES))
def test_round_trip(name, tmp_path):
    model, onnx_model = exported(name)
    x = sample(model)
    onnx.checker.check_model(onnx_model, full_check=True)
    np.testing.assert_allclose(run(onnx_model, x), model(x, training=False).numpy(), **TOL)
    x7 = sample(model, batch=7, seed=2)  # dynamic batch
    np.testing.assert_allclose(run(onnx_model, x7), model(x7, training=False).numpy(), **TOL)

    assert [i.name for i in onnx_model.graph.input] == [model.inputs[0].name]
    assert [o.name for o in onnx_model.graph.output] == ["output_0"]
    assert layer_ids(onnx_model) == CASES[name][1]
    assert "Loop" not in {n.op_type for n in onnx_model.graph.node}
    entries = param_map(onnx_model)["params"]
    assert {e["param"] for e in entries} == {v.path for v in model.weights}
    assert all(e["initializer"] for e in entries)

    perturbed = perturb(onnx_model)
    path = tmp_path / "perturbed.onnx"
    onnx.save(perturbed, path)
    fresh = build(name, 123)
    loaded = ck.load_weights(fresh, path)
    assert set(loaded) == {v.path for v in model.weights}
    np.testing.assert_allclose(fresh(x, training=False).numpy(), run(perturbed, x), **TOL)
    # each variable is the original + 1; a single Keras RNN bias is W_bias + R_bias: + 2
    delta = {e["param"]: 2.0 if e.get("slot") == "B_sum" else 1.0 for e in entries}
    for v, a, b in zip(model.weights, weights_of(fresh), weights_of(model)):
        np.testing.assert_allclose(a, b + delta[v.path], rtol=0, atol=1e-6)


def test_transforms_recorded():
    by = {e["param"]: e for e in param_map(exported("conv2d")[1])["params"]}
    assert by["conv1/kernel"]["transform"] == "permute" and by["conv1/kernel"]["perm"] == [3, 2, 0, 1]
    assert by["out/kernel"]["transform"] == "identity"  # Dense [in, out] == MatMul B
    by = {e["param"]: e for e in param_map(exported("lstm")[1])["params"]}
    k = by["lstm1/lstm_cell/kernel"]
    assert (k["transform"], k["slot"], k["layout"], k["gate_perm"]) == ("rnn", "W", "in_out", [0, 3, 1, 2])
    assert by["lstm1/lstm_cell/bias"]["slot"] == "B_sum"
    by = {e["param"]: e for e in param_map(exported("gru")[1])["params"]}
    assert by["gru1/gru_cell/bias"]["slot"] == "B_rows" and by["gru2/gru_cell/bias"]["slot"] == "B_sum"
    grus = [n for n in exported("gru")[1].graph.node if n.op_type == "GRU"]
    assert [{a.name: a.i for a in n.attribute}["linear_before_reset"] for n in grus] == [1, 0]


def test_zero_bias_and_batchnorm_are_kept():
    model = build("batchnorm", 0)
    fresh = [np.zeros_like(w) if v.path.endswith(("bias", "beta", "moving_mean")) else
             np.ones_like(w) if v.path.endswith(("gamma", "moving_variance")) else w
             for v, w in zip(model.weights, model.get_weights())]
    model.set_weights(fresh)
    onnx_model = ck.export(model)
    ops = [n.op_type for n in onnx_model.graph.node]
    assert ops.count("BatchNormalization") == 2 and ops.count("Add") == 2
    conv_node = next(n for n in onnx_model.graph.node if n.op_type == "Conv")
    assert len(conv_node.input) == 3
    held = [e["initializer"] for e in param_map(onnx_model)["params"]]
    assert all(held) and len(set(held)) == len(held)
    x = sample(model)
    np.testing.assert_allclose(run(onnx_model, x), model(x, training=False).numpy(), **TOL)


def test_names_units_and_save(tmp_path):
    model = build("dense", 0)
    path = tmp_path / "dense.onnx"
    onnx_model = ck.export(model, path, input_names=["state"], output_names=["q_values"],
                           units={"state": ["x", "v", "theta", "omega"], "q_values": ["l", "r", "s"]})
    saved = onnx.load(path)
    assert [i.name for i in saved.graph.input] == ["state"]
    assert [o.name for o in saved.graph.output] == ["q_values"]
    meta = {p.key: p.value for p in saved.metadata_props}
    assert json.loads(meta["onnx_surgery.units.state"]) == ["x", "v", "theta", "omega"]
    assert json.loads(meta["onnx_surgery.units.q_values"]) == ["l", "r", "s"]
    assert onnx_model.graph.input[0].type.tensor_type.shape.dim[0].dim_param


def test_auto_named_layers_load_by_position():
    def unnamed():
        inp = keras.Input((4,))
        return keras.Model(inp, L.Dense(2)(L.Dense(5, activation="relu")(inp)))

    a, b = unnamed(), unnamed()
    assert [v.path for v in a.weights] != [v.path for v in b.weights]  # dense vs dense_2
    onnx_model = ck.export(a)
    ck.load_weights(b, perturb(onnx_model))
    for x, y in zip(weights_of(b), weights_of(a)):
        np.testing.assert_allclose(x, y + 1.0, atol=1e-6)


def test_gru_that_cannot_be_fused_stays_a_loop():
    inp = keras.Input((5, 3), name="seq")
    model = keras.Model(inp, L.GRU(4, go_backwards=True, name="back")(inp))
    with pytest.warns(UserWarning, match="back"):
        onnx_model = ck.export(model)  # checked against Keras by onnxruntime inside export
    assert "Loop" in {n.op_type for n in onnx_model.graph.node}
    x = sample(model)
    np.testing.assert_allclose(run(onnx_model, x), model(x, training=False).numpy(), **TOL)


# --------------------------------------------------------------------------- bad input

def test_load_into_other_architecture_is_refused():
    _, onnx_model = exported("dense")
    wider = build("dense", 1, hidden=9)
    before = weights_of(wider)
    with pytest.raises(ConversionError, match="fc1/kernel") as err:
        ck.load_weights(wider, onnx_model)
    assert "\n" not in str(err.value)
    assert all(np.array_equal(a, b) for a, b in zip(before, weights_of(wider)))

    _, lstm_model = exported("lstm")
    small = build("lstm", 1, units=5)
    before = weights_of(small)
    with pytest.raises(ConversionError, match="lstm1/lstm_cell/kernel"):
        ck.load_weights(small, lstm_model)
    assert all(np.array_equal(a, b) for a, b in zip(before, weights_of(small)))

    with pytest.raises(ConversionError, match="torch"):
        import torch  # noqa: F401  (a torch-written map is refused by the Keras loader)
        from onnx_surgery.converters import torch as ct
        ck.load_weights(build("dense", 0), ct.export(torch.nn.Linear(4, 3), (torch.randn(2, 4),)))
    with pytest.raises(ConversionError, match="keras.Model"):
        ck.export("not a model")
