"""Keras MultiHeadAttention and LayerNormalization blocks through converters.keras (tf2onnx):
export, load_weights round trip, and surgeries."""
from __future__ import annotations

import functools
import os
import warnings

import numpy as np

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
import keras  # noqa: E402

from helpers import layer_ids, perturb, run  # noqa: E402

from onnx_surgery.converters import keras as ck  # noqa: E402

warnings.filterwarnings("ignore")
TOKENS = 6


def block(d=16, heads=2, ff=32, seed=0):
    """A pre-norm transformer block over TOKENS entities, pooled into 3 outputs."""
    keras.utils.set_random_seed(seed)
    x = keras.Input((TOKENS, 4), name="obs")
    e = keras.layers.Dense(d, name="embed")(x)
    h = keras.layers.LayerNormalization(name="ln1")(e)
    a = keras.layers.MultiHeadAttention(num_heads=heads, key_dim=8, name="mha")(h, h)
    e2 = keras.layers.Add(name="res1")([e, a])
    h2 = keras.layers.LayerNormalization(name="ln2")(e2)
    f = keras.layers.Dense(ff, activation="relu", name="ff1")(h2)
    f = keras.layers.Dense(d, name="ff2")(f)
    y = keras.layers.Add(name="res2")([e2, f])
    out = keras.layers.Dense(3, name="head")(keras.layers.GlobalAveragePooling1D(name="pool")(y))
    model = keras.Model(x, out)
    for v in model.weights:   # trained-looking: norms' gains and biases away from 1 and 0
        v.assign(v.numpy() + np.random.default_rng(seed).normal(0, 0.2, v.shape).astype(np.float32))
    return model


@functools.lru_cache(maxsize=None)
def exported(**kw):
    model = block(**kw)
    return model, ck.export(model, input_names=["obs"], output_names=["q"])


def obs(n=5, seed=1):
    return np.random.default_rng(seed).standard_normal((n, TOKENS, 4)).astype(np.float32)


def test_export_and_round_trip():
    model, onnx_model = exported()
    ids = layer_ids(onnx_model)
    assert {"mha/query", "mha/key", "mha/value", "mha/attention_output"} <= set(ids)
    assert ids["mha/query"] == ["MatMul", "Add"]   # the head bias [heads, head_dim] is a dense bias
    x = obs()
    np.testing.assert_allclose(run(onnx_model, {"obs": x})["q"], np.asarray(model(x)), atol=1e-5, rtol=1e-5)
    shifted = perturb(onnx_model, 0.01)
    fresh = block(seed=3)
    ck.load_weights(fresh, shifted)
    np.testing.assert_allclose(np.asarray(fresh(x)), run(shifted, {"obs": x})["q"], atol=1e-5, rtol=1e-5)


def _exact_surgery(**new_kw):
    """The old block's weights carried into a changed block: the tool verifies, and so does this test."""
    import onnx_surgery
    _, old = exported()
    _, new = exported(seed=5, **new_kw)
    x = obs(n=7, seed=4)
    q_old = run(old, {"obs": x})["q"]
    assert np.abs(run(new, {"obs": x})["q"] - q_old).max() > 1e-2   # the fresh model is another function
    res = onnx_surgery.surgery(old, new)
    assert res.plan.expected_preserved, res.plan.reasons
    assert res.verification.preserved and res.verification.max_abs_diff <= 1e-5
    np.testing.assert_allclose(run(res.model, {"obs": x})["q"], q_old, atol=1e-5, rtol=1e-5)


def test_wider_feedforward():
    _exact_surgery(ff=48)


def test_more_heads_same_head_dim():
    # 2 -> 3 heads of key_dim 8: the attention width grows from 16 to 24 (tf2onnx merges heads into the batch axis)
    _exact_surgery(heads=3)
