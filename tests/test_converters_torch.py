"""converters.torch: export with ids and a parameter map, load weights back (both exporters).

Slow (several minutes at load 13): every module kind is exported with both exporters and checked in
onnxruntime; the dynamo exporter's traces of recurrent layers take most of it."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import numpy_helper
from torch import nn

from helpers import layer_ids, perturb  # noqa: E402

from onnx_surgery.converters import ConversionError  # noqa: E402
from onnx_surgery.converters import torch as ct  # noqa: E402

warnings.filterwarnings("ignore")
TOL = dict(rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------- models

class MLP(nn.Module):
    def __init__(self, n_in=4, hidden=8, n_out=3):
        super().__init__()
        self.fc1 = nn.Linear(n_in, hidden)
        self.head = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, n_out))

    def forward(self, obs):
        return self.head(torch.relu(self.fc1(obs)))


class ConvNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.features = nn.Sequential(nn.Conv2d(2, 4, 3), nn.ReLU(), nn.Conv2d(4, 3, 3, padding=1))
        self.fc = nn.Linear(3 * 4 * 4, 2)

    def forward(self, img):
        return self.fc(torch.flatten(self.features(img), 1))


class LSTMNet(nn.Module):
    def __init__(self, hidden=5):
        super().__init__()
        self.lstm = nn.LSTM(3, hidden, num_layers=2, bidirectional=True, batch_first=True)
        self.out = nn.Linear(2 * hidden, 2)

    def forward(self, seq):
        y, (h, c) = self.lstm(seq)
        return self.out(y), h, c


class GRUNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.gru = nn.GRU(3, 4, batch_first=True)
        self.out = nn.Linear(4, 2)

    def forward(self, seq):
        y, h = self.gru(seq)
        return self.out(y[:, -1]), h


class BNNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(2, 3, 3)
        self.bn = nn.BatchNorm2d(3)
        self.fc = nn.Linear(3, 2)
        self.bn1d = nn.BatchNorm1d(2)

    def forward(self, img):
        x = torch.relu(self.bn(self.conv(img)))
        return self.bn1d(self.fc(x.mean(dim=(2, 3))))


class EmbNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.emb = nn.Embedding(10, 4)
        self.fc = nn.Linear(4, 2)

    def forward(self, tokens):
        return self.fc(self.emb(tokens).mean(dim=1))


def _seeded(cls, seed, **kw):
    torch.manual_seed(seed)
    m = cls(**kw)
    for mod in m.modules():  # non-trivial running statistics
        if isinstance(mod, nn.modules.batchnorm._BatchNorm):
            mod.running_mean.uniform_(-1, 1)
            mod.running_var.uniform_(0.5, 2.0)
    return m.eval()


def _inputs(name, batch=3):
    g = torch.Generator().manual_seed(1)
    if name == "linear":
        return (torch.randn(batch, 4, generator=g),)
    if name in ("conv2d", "batchnorm"):
        size = 6 if name == "conv2d" else 5
        return (torch.randn(batch, 2, size, size, generator=g),)
    if name in ("lstm", "gru"):  # short sequences: torch.export unrolls RNNs while tracing
        return (torch.randn(batch, 3, 3, generator=g),)
    return (torch.randint(0, 10, (batch, 5), generator=g),)


CASES = {
    "linear": (MLP, {"fc1", "head.0", "head.2"}),
    "conv2d": (ConvNet, {"features.0", "features.2", "fc"}),
    "lstm": (LSTMNet, {"lstm.l0", "lstm.l1", "out"}),
    "gru": (GRUNet, {"gru", "out"}),
    "batchnorm": (BNNet, {"conv", "bn", "fc", "bn1d"}),
    "embedding": (EmbNet, {"emb", "fc"}),
}


# --------------------------------------------------------------------------- helpers

_EXPORTS: dict = {}


def exported(name, dynamo):
    """(module, exported model) for a CASES entry, exported once per session."""
    key = (name, dynamo)
    if key not in _EXPORTS:
        module = _seeded(CASES[name][0], 0)
        _EXPORTS[key] = (module, ct.export(module, _inputs(name), dynamo=dynamo))
    return _EXPORTS[key]


def run(model, feeds):
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(None, {k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in feeds.items()})


def torch_out(module, args):
    with torch.no_grad():
        out = module(*args)
    out = out if isinstance(out, tuple) else (out,)
    return [o.numpy() for o in out]


def param_map(model):
    meta = {p.key: p.value for p in model.metadata_props}
    return json.loads(meta["onnx_surgery.param_map"])






def state(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def same_state(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# --------------------------------------------------------------------------- round trips

@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
@pytest.mark.parametrize("name", list(CASES))
def test_round_trip(name, dynamo, tmp_path):
    cls, expected_ids = CASES[name]
    module, model = exported(name, dynamo)
    args = _inputs(name)
    path = tmp_path / f"{name}.onnx"
    onnx.save(model, path)
    onnx.checker.check_model(onnx.load(path), full_check=True)

    # the exported file computes the module, at another batch size too
    feeds = dict(zip([i.name for i in model.graph.input], args))
    for got, ref in zip(run(model, feeds), torch_out(module, args)):
        np.testing.assert_allclose(got, ref, **TOL)
    args5 = _inputs(name, batch=5)
    feeds5 = dict(zip([i.name for i in model.graph.input], args5))
    for got, ref in zip(run(model, feeds5), torch_out(module, args5)):
        np.testing.assert_allclose(got, ref, **TOL)

    # every trainable node carries its module's id
    assert set(layer_ids(model)) == expected_ids
    entries = param_map(model)["params"]
    assert {e["param"] for e in entries} == {
        n for n, t in module.state_dict().items() if t.is_floating_point()}
    assert all(e["initializer"] for e in entries)

    # perturbed weights go into a fresh module of the same architecture
    perturbed = perturb(model)
    ppath = tmp_path / "perturbed.onnx"
    onnx.save(perturbed, ppath)
    fresh = _seeded(cls, 123)
    loaded = ct.load_weights(fresh, ppath)
    assert set(loaded) == {e["param"] for e in entries}
    for got, ref in zip(run(perturbed, feeds), torch_out(fresh, args)):
        np.testing.assert_allclose(ref, got, **TOL)
    # and the parameters are the originals + 1 (transforms undone exactly)
    orig = module.state_dict()
    for k, v in fresh.state_dict().items():
        if v.is_floating_point():
            torch.testing.assert_close(v, orig[k] + 1.0, rtol=0, atol=1e-6)


@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
def test_layout_annotations(dynamo):
    # LSTM: one ONNX node per torch layer, both directions in it; transforms recorded
    _, model = exported("lstm", dynamo)
    lstm_nodes = [n for n in model.graph.node if n.op_type == "LSTM"]
    assert len(lstm_nodes) == 2
    assert all(onnx.helper.get_attribute_value(
        next(a for a in n.attribute if a.name == "direction")) == b"bidirectional" for n in lstm_nodes)
    by_param = {e["param"]: e for e in param_map(model)["params"]}
    e = by_param["lstm.weight_hh_l1_reverse"]
    assert (e["transform"], e["slot"], e["direction"], e["gate_perm"]) == ("rnn", "R", 1, [0, 3, 1, 2])
    assert by_param["lstm.bias_hh_l0"]["slot"] == "Rb"
    # GRU: gate reorder r,z,n -> z,r,h and torch's linear_before_reset
    _, model = exported("gru", dynamo)
    gru = next(n for n in model.graph.node if n.op_type == "GRU")
    assert {a.name: a.i for a in gru.attribute}.get("linear_before_reset") == 1
    assert {e["param"]: e for e in param_map(model)["params"]}["gru.weight_ih_l0"]["gate_perm"] == [1, 0, 2]


@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
def test_batchnorm_and_zero_bias_survive(dynamo):
    module = _seeded(BNNet, 0)
    with torch.no_grad():
        module.conv.bias.zero_()
        module.fc.bias.zero_()
        module.bn.reset_running_stats()  # mean 0 == bias 0, var 1 == weight 1
    model = ct.export(module, _inputs("batchnorm"), dynamo=dynamo)
    ops = [n.op_type for n in model.graph.node]
    assert ops.count("BatchNormalization") == 2
    conv = next(n for n in model.graph.node if n.op_type == "Conv")
    assert len(conv.input) == 3 and conv.input[2]
    entries = {e["param"]: e for e in param_map(model)["params"]}
    for p in ("conv.bias", "fc.bias", "bn.running_mean", "bn.running_var", "bn.bias", "bn.weight"):
        assert entries[p]["initializer"], p
    # each tensor has its own initializer, none merged
    held = [entries[p]["initializer"] for p in ("bn.running_mean", "bn.bias", "bn.weight", "bn.running_var")]
    assert len(set(held)) == 4
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    np.testing.assert_array_equal(inits[entries["conv.bias"]["initializer"]], 0)
    np.testing.assert_array_equal(inits[entries["bn.running_var"]["initializer"]], 1)


def test_matmul_weight_is_transposed_and_add_gets_the_id():
    class Seq(nn.Module):  # a Linear on a 3-D input becomes MatMul + Add
        def __init__(self):
            super().__init__()
            self.proj = nn.Linear(4, 6)

        def forward(self, x):
            return self.proj(x)

    module = _seeded(Seq, 0)
    x = torch.randn(2, 5, 4)
    model = ct.export(module, (x,), dynamo=True)
    assert layer_ids(model) == {"proj": ["MatMul", "Add"]}
    entry = {e["param"]: e for e in param_map(model)["params"]}["proj.weight"]
    assert entry["transform"] == "transpose"
    init = {i.name: i for i in model.graph.initializer}[entry["initializer"]]
    assert list(init.dims) == [4, 6]


def test_units_names_and_dynamic_batch(tmp_path):
    module = _seeded(MLP, 0)
    model = ct.export(module, (torch.randn(1, 4),), tmp_path / "m.onnx",
                      units={"obs": ["x", "v", "theta", "omega"], "q": ["left", "right", "stay"]},
                      output_names=["q"], dynamo=True)
    meta = {p.key: p.value for p in model.metadata_props}
    assert json.loads(meta["onnx_surgery.units.obs"]) == ["x", "v", "theta", "omega"]
    assert json.loads(meta["onnx_surgery.units.q"]) == ["left", "right", "stay"]
    assert [i.name for i in model.graph.input] == ["obs"]
    assert [o.name for o in model.graph.output] == ["q"]
    assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_param
    assert run(model, {"obs": torch.randn(7, 4)})[0].shape == (7, 3)
    with pytest.raises(ConversionError, match="nope"):
        ct.export(module, (torch.randn(2, 4),), units={"nope": ["a"]})


def test_sequence_first_lstm_batch_axis():
    module = _seeded(nn.LSTM, 0, input_size=3, hidden_size=4)  # [T, B, I]
    x = torch.randn(6, 2, 3)
    model = ct.export(module, (x,), dynamo=False, input_names=["seq"], dynamic_batch={"seq": 1})
    assert layer_ids(model) == {"lstm": ["LSTM"]}
    got = run(model, {"seq": torch.randn(6, 5, 3)})
    assert got[0].shape == (6, 5, 4)


# --------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
def test_load_into_other_architecture_is_refused(dynamo, tmp_path):
    model = exported("linear", dynamo)[1]
    onnx.save(model, tmp_path / "m.onnx")

    wider = _seeded(MLP, 1, hidden=9)
    before = state(wider)
    with pytest.raises(ConversionError, match=r"fc1\.weight") as err:
        ct.load_weights(wider, tmp_path / "m.onnx")
    assert "\n" not in str(err.value)
    assert same_state(before, state(wider))

    class Extra(MLP):
        def __init__(self):
            super().__init__()
            self.extra = nn.Linear(3, 3)

    extra = _seeded(Extra, 1)
    before = state(extra)
    with pytest.raises(ConversionError, match=r"extra\.weight"):
        ct.load_weights(extra, model)
    assert same_state(before, state(extra))
    # strict=False skips the tensor the file lacks and loads the rest
    loaded = ct.load_weights(extra, model, strict=False)
    assert "extra.weight" not in loaded and "fc1.weight" in loaded

    lstm_small = _seeded(LSTMNet, 1, hidden=4)
    lstm_model = exported("lstm", dynamo)[1]
    before = state(lstm_small)
    with pytest.raises(ConversionError, match=r"lstm\.weight_ih_l0"):
        ct.load_weights(lstm_small, lstm_model)
    assert same_state(before, state(lstm_small))


def test_load_errors_are_conversion_errors(tmp_path):
    assert issubclass(ConversionError, ValueError)
    with pytest.raises(ConversionError, match="not found"):
        ct.load_weights(_seeded(MLP, 0), tmp_path / "missing.onnx")
    bare = onnx.helper.make_model(onnx.helper.make_graph([], "g", [], []))
    with pytest.raises(ConversionError, match="param_map"):
        ct.load_weights(_seeded(MLP, 0), bare)
    with pytest.raises(ConversionError):
        ct.export("not a module", (torch.randn(1, 4),))


def test_export_leaves_the_module_untouched():
    module = _seeded(BNNet, 0)
    module.train()
    before = state(module)
    ct.export(module, _inputs("batchnorm"), dynamo=False)
    assert same_state(before, state(module))
    assert module.training and module.bn.training


def test_importing_converters_imports_no_framework():
    code = ("import sys; import onnx_surgery.converters as converters; "
            "assert converters.ConversionError; "
            "bad = [m for m in ('torch', 'tensorflow', 'keras') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ})


def test_param_map_from_another_file():
    # a file whose metadata was lost still loads with the exported new model's map
    module, model = exported("linear", False)
    bare = onnx.ModelProto()
    bare.CopyFrom(perturb(model))
    del bare.metadata_props[:]
    fresh = _seeded(MLP, 5)
    ct.load_weights(fresh, bare, param_map=model)
    torch.testing.assert_close(fresh.fc1.weight, module.fc1.weight + 1.0, rtol=0, atol=1e-6)
