"""Keras grayscale images through plain tf2onnx: with one channel, tf2onnx writes the NHWC-to-NCHW
Transpose as a Reshape ([N, 28, 28, 1] -> [N, 1, 28, 28]); the unit axis (the channel) goes with it.

The models are raw `tf2onnx.convert.from_function` exports (tests/helpers.keras_export), not the converter's."""
from __future__ import annotations

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import numpy as np  # noqa: E402

import onnx_surgery  # noqa: E402
from helpers import keras_export, run  # noqa: E402


def mnist_cnn(filters: int, seed: int):
    """Canal and Taschin's (2020) MNIST case in miniature: conv layers on a one-channel image, then a head."""
    import keras
    keras.utils.set_random_seed(seed)
    return keras.Sequential([keras.Input((28, 28, 1)),
                             keras.layers.Conv2D(filters, 3, padding="same", activation="relu", name="c1"),
                             keras.layers.MaxPooling2D(4, name="pool"),
                             keras.layers.Conv2D(4, 3, padding="same", activation="relu", name="c2"),
                             keras.layers.Flatten(name="flat"),
                             keras.layers.Dense(4, name="out")])


def test_raw_tf2onnx_grayscale_cnn_widened_preserves_the_function():
    old = keras_export(mnist_cnn(3, 0), (28, 28, 1), input_name="img")
    new = keras_export(mnist_cnn(6, 1), (28, 28, 1), input_name="img")   # c1 widened: 3 -> 6 filters
    first = [n.op_type for n in old.graph.node[:2]]
    assert first == ["Reshape", "Conv"], first   # the case: no Transpose in front of the first Conv
    plan = onnx_surgery.plan(old, new)
    assert plan.old.inputs["img"].axis == 3 and plan.new.inputs["img"].axis == 3   # the channel, found behind the Reshape
    result = onnx_surgery.surgery(old, new)
    x = np.random.default_rng(0).random((5, 28, 28, 1), dtype=np.float32)
    a, b = run(old, {"img": x})["q"], run(result.model, {"img": x})["q"]
    assert a.shape == b.shape == (5, 4)
    assert float(np.abs(a - b).max()) < 1e-5
    assert float(np.abs(a - run(new, {"img": x})["q"]).max()) > 1e-3   # the new model alone computes something else
