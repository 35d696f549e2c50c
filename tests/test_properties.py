"""Property tests: random dense architectures, random preservable edits, four ways to build the
ONNX (onnx.helper, torch dynamo, torch legacy, tf2onnx). The shared outputs must match within 1e-5
by the test's own onnxruntime comparison.

Slow (about 20 s of CPU): hypothesis draws 77 cases; the dynamo and tf2onnx ones export real models."""
from __future__ import annotations

from dataclasses import dataclass, replace

from hypothesis import HealthCheck, given, settings, strategies as st

import onnx_surgery as S
from helpers import compare_shared, dense_model, keras_export, set_units, torch_export


@dataclass(frozen=True)
class Arch:
    inputs: tuple[str, ...]
    hidden: tuple[tuple[str, int], ...]   # (layer name, width)
    outputs: tuple[str, ...]


@st.composite
def arch_and_edit(draw):
    n_in = draw(st.integers(1, 5))
    depth = draw(st.integers(1, 3))
    hidden = tuple((f"h{i}", draw(st.integers(1, 8))) for i in range(depth))
    old = Arch(tuple(f"in{i}" for i in range(n_in)), hidden, tuple(f"a{i}" for i in range(draw(st.integers(1, 3)))))
    new = old
    edits = draw(st.lists(st.sampled_from(["add_inputs", "permute", "widen", "insert", "add_outputs"]), min_size=1, max_size=3, unique=True))
    for edit in edits:
        if edit == "add_inputs":
            ids = list(new.inputs)
            for k in range(draw(st.integers(1, 3))):
                ids.insert(draw(st.integers(0, len(ids))), f"new{k}")
            new = replace(new, inputs=tuple(ids))
        elif edit == "permute":
            new = replace(new, inputs=tuple(draw(st.permutations(list(new.inputs)))))
        elif edit == "widen":
            i = draw(st.integers(0, len(new.hidden) - 1))
            h = list(new.hidden)
            h[i] = (h[i][0], h[i][1] + draw(st.integers(1, 6)))
            new = replace(new, hidden=tuple(h))
        elif edit == "insert":
            i = draw(st.integers(0, len(new.hidden) - 1))
            h = list(new.hidden)
            h.insert(i + 1, (f"ins{i}", h[i][1]))
            new = replace(new, hidden=tuple(h))
        elif edit == "add_outputs":
            new = replace(new, outputs=new.outputs + tuple(f"newa{k}" for k in range(draw(st.integers(1, 2)))))
    return old, new, draw(st.integers(0, 2**16))


def build_helper(a: Arch, seed: int, gemm: bool):
    sizes = [len(a.inputs)] + [w for _, w in a.hidden] + [len(a.outputs)]
    return dense_model(sizes, gemm=gemm, names=[n for n, _ in a.hidden] + ["out"], seed=seed,
                       ids={"obs": list(a.inputs), "q": list(a.outputs)})


def build_torch(a: Arch, seed: int, dynamo: bool):
    import torch
    from torch import nn

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            sizes = [len(a.inputs)] + [w for _, w in a.hidden]
            for (name, w), n_in in zip(a.hidden, sizes):
                setattr(self, name, nn.Linear(n_in, w))
            self.out = nn.Linear(sizes[-1], len(a.outputs))

        def forward(self, x):
            for name, _ in a.hidden:
                x = torch.relu(getattr(self, name)(x))
            return self.out(x)
    torch.manual_seed(seed)
    model = torch_export(Net(), (torch.zeros(2, len(a.inputs)),), dynamo=dynamo)
    return set_units(model, obs=list(a.inputs), q=list(a.outputs))


def build_keras(a: Arch, seed: int):
    import keras
    keras.utils.set_random_seed(seed)
    layers = [keras.Input((len(a.inputs),))]
    layers += [keras.layers.Dense(w, activation="relu", name=n, bias_initializer="random_normal") for n, w in a.hidden]
    layers.append(keras.layers.Dense(len(a.outputs), name="out", bias_initializer="random_normal"))
    model = keras_export(keras.Sequential(layers), (len(a.inputs),))
    return set_units(model, obs=list(a.inputs), q=list(a.outputs))


def check(old_arch, new_arch, old, new):
    res = S.surgery(old, new)
    assert res.plan.expected_preserved, res.plan.reasons
    diff = compare_shared(old, res.model, old_units=list(old_arch.inputs), new_units=list(new_arch.inputs),
                          out_old_units=list(old_arch.outputs), out_new_units=list(new_arch.outputs))
    assert diff < 1e-5, diff
    assert res.verification.preserved


SETTINGS = dict(deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)


@settings(max_examples=60, **SETTINGS)
@given(arch_and_edit(), st.booleans())
def test_helper_built(case, gemm):
    old_arch, new_arch, seed = case
    check(old_arch, new_arch, build_helper(old_arch, seed, gemm), build_helper(new_arch, seed + 1, gemm))


@settings(max_examples=3, **SETTINGS)
@given(arch_and_edit())
def test_torch_dynamo(case):
    old_arch, new_arch, seed = case
    check(old_arch, new_arch, build_torch(old_arch, seed, True), build_torch(new_arch, seed + 1, True))


@settings(max_examples=10, **SETTINGS)
@given(arch_and_edit())
def test_torch_legacy(case):
    old_arch, new_arch, seed = case
    check(old_arch, new_arch, build_torch(old_arch, seed, False), build_torch(new_arch, seed + 1, False))


@settings(max_examples=4, **SETTINGS)
@given(arch_and_edit())
def test_tf2onnx(case):
    old_arch, new_arch, seed = case
    check(old_arch, new_arch, build_keras(old_arch, seed), build_keras(new_arch, seed + 1))


def test_untrained_keras_model_loses_biases_and_surgery_restores_them():
    """tf2onnx drops all-zero biases: the new model has none, the result gets the old ones."""
    import keras
    old_arch = Arch(("a", "b"), (("h0", 4),), ("x",))
    old = build_keras(old_arch, 0)
    keras.utils.set_random_seed(1)
    fresh = keras.Sequential([keras.Input((3,)), keras.layers.Dense(4, activation="relu", name="h0"), keras.layers.Dense(1, name="out")])
    new = set_units(keras_export(fresh, (3,)), obs=["a", "b", "c"], q=["x"])
    assert not any(n.op_type == "Add" for n in new.graph.node)
    res = S.surgery(old, new)
    assert sum(n.op_type == "Add" for n in res.model.graph.node) == 2
    assert compare_shared(old, res.model, old_units=["a", "b"], new_units=["a", "b", "c"]) < 1e-5
