"""Layer kinds are a registry: a new kind is one class and one registration (issue 20, point 1)."""
from __future__ import annotations

from dataclasses import is_dataclass
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

import onnx_surgery as S
from onnx_surgery.graph import GraphIndex
from onnx_surgery.kinds import (
    Layer,
    LayerAttrs,
    LayerKind,
    Slot,
    all_kinds,
    kind_of,
    register,
    unregister,
)
from onnx_surgery.kinds.base import ROLES, init_shape, is_weight

MODELS = Path(__file__).resolve().parent.parent / "models"


class ChannelGain(LayerKind):
    """A toy kind: Mul of an NCHW tensor by a [C, 1, 1] constant, one gain per channel."""
    name = "channel_gain"
    ops = ("Mul",)
    slots = {"gain": ("out", "none")}

    def find(self, gi: GraphIndex, k: int, node: onnx.NodeProto) -> Layer | None:
        data, w = node.input
        if not is_weight(gi, w) or len(init_shape(gi, w)) != 3 or init_shape(gi, w)[1:] != [1, 1]:
            return None
        c = init_shape(gi, w)[0]
        return Layer("", self.name, k, [k], data, 1, [(node.output[0], 1)],
                     {"gain": Slot("gain", w, ("out", "none", "none"), shape=(c, 1, 1))},
                     tied=True, attrs=LayerAttrs(c, c))


def _conv_gain_model(channels: int, seed: int) -> onnx.ModelProto:
    """x [N, 3, 5, 5] -> Conv 3x3 -> Mul by a per-channel gain -> Relu -> global mean -> Gemm -> q [N, 2]."""
    rng = np.random.default_rng(seed)
    inits = [numpy_helper.from_array(rng.standard_normal((channels, 3, 3, 3)).astype(np.float32), "conv.w"),
             numpy_helper.from_array(rng.standard_normal(channels).astype(np.float32), "conv.b"),
             numpy_helper.from_array(rng.uniform(0.5, 2, (channels, 1, 1)).astype(np.float32), "gain.g"),
             numpy_helper.from_array(rng.standard_normal((2, channels)).astype(np.float32), "fc.w"),
             numpy_helper.from_array(rng.standard_normal(2).astype(np.float32), "fc.b")]
    nodes = [helper.make_node("Conv", ["x", "conv.w", "conv.b"], ["c"], name="/conv/Conv", pads=[1, 1, 1, 1]),
             helper.make_node("Mul", ["c", "gain.g"], ["g"], name="/gain/Mul"),
             helper.make_node("Relu", ["g"], ["r"], name="relu"),
             helper.make_node("GlobalAveragePool", ["r"], ["p"], name="pool"),
             helper.make_node("Flatten", ["p"], ["f"], name="flatten"),
             helper.make_node("Gemm", ["f", "fc.w", "fc.b"], ["q"], name="/fc/Gemm", transB=1)]
    graph = helper.make_graph(nodes, "conv_gain", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3, 5, 5])],
                              [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["N", 2])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def _gain(model: onnx.ModelProto) -> np.ndarray:
    return next(numpy_helper.to_array(t) for t in model.graph.initializer if t.name == "gain.g")


@pytest.fixture
def channel_gain():
    kind = register(ChannelGain())
    try:
        yield kind
    finally:
        unregister(kind.name)


def test_a_registered_toy_kind_has_its_weights_transferred(channel_gain):
    old, new = _conv_gain_model(4, seed=1), _conv_gain_model(6, seed=2)
    res = S.surgery(old, new)
    gain = next(lp for lp in res.plan.layers if lp.kind == "channel_gain")
    assert gain.status == "transferred"
    assert np.array_equal(_gain(res.model)[:4], _gain(old))
    assert np.array_equal(_gain(res.model)[4:], _gain(new)[4:])   # new channels keep the new model's gains
    assert res.verification.preserved


def test_without_the_kind_the_gain_is_not_a_layer():
    old, new = _conv_gain_model(4, seed=1), _conv_gain_model(6, seed=2)
    plan = S.plan(old, new)
    assert "channel_gain" not in {lp.kind for lp in plan.layers}
    with pytest.raises(KeyError):
        kind_of("channel_gain")


def _declared(role: str) -> str:
    """The role as kinds declare it: kernel taps k0, k1, ... are "k"."""
    return "k" if role[:1] == "k" and role[1:].isdigit() else role


def test_every_registered_kind_declares_its_ops_slots_and_roles():
    kinds = all_kinds()
    assert len({k.name for k in kinds}) == len(kinds) >= 12
    for kind in kinds:
        assert kind.name and kind.ops, kind
        assert kind.slots, f"{kind.name} declares no slots"
        for slot, roles in kind.slots.items():
            assert roles and set(roles) <= set(ROLES) | {"k"}, (kind.name, slot, roles)


@pytest.mark.parametrize("path", sorted(MODELS.glob("*.onnx")), ids=lambda p: p.stem)
def test_found_layers_hold_only_their_kinds_declared_slots(path):
    model = onnx.load(str(path))
    layers = S.plan(model, model).old.layers
    assert layers
    for layer in layers:
        kind = layer.kind_spec
        assert is_dataclass(layer.attrs) and isinstance(layer.attrs, LayerAttrs)
        for slot in layer.slots.values():
            assert slot.name in kind.slots, (layer.id, kind.name, slot.name)
            assert {_declared(r) for r in slot.roles} <= set(kind.slots[slot.name]), (layer.id, slot)
