"""Conv, recurrent, normalisation and embedding layers from real exporters (issue 3).

Slow (about 30 s of CPU): each layer kind under both torch exporters; the dynamo exporter's
traces of recurrent layers take most of it."""
import numpy as np
import pytest
import torch
from onnx import numpy_helper
from torch import nn

import onnx_surgery as S
from helpers import compare_shared, keras_export, run, set_units, torch_export

EXPORTERS = [pytest.param(False, id="legacy"), pytest.param(True, id="dynamo")]


class CNN(nn.Module):
    def __init__(self, c_in=1, c1=4, c2=4, n=3, bn=False, depthwise=False, extra_conv=False):
        super().__init__()
        self.c1 = nn.Conv2d(c_in, c1, 3, padding=1)
        self.dw = nn.Conv2d(c1, c1, 3, padding=1, groups=c1) if depthwise else None
        self.extra = nn.Conv2d(c1, c1, 3, padding=1) if extra_conv else None
        self.c2 = nn.Conv2d(c1, c2, 3)
        self.bn = nn.BatchNorm2d(c2) if bn else None
        self.fc = nn.Linear(c2 * 3 * 3, n)

    def forward(self, x):
        x = torch.relu(self.c1(x))
        if self.dw is not None:
            x = torch.relu(self.dw(x))
        if self.extra is not None:
            x = torch.relu(self.extra(x))
        x = self.c2(x)
        if self.bn is not None:
            x = self.bn(x)
        x = nn.functional.max_pool2d(torch.relu(x), 2)
        return self.fc(torch.flatten(x, 1))


def _cnn_pair(dynamo, old_kw, new_kw, c_in_old=1, c_in_new=1):
    torch.manual_seed(0)
    old_m = CNN(c_in=c_in_old, **old_kw).eval()
    if old_m.bn is not None:
        with torch.no_grad():
            old_m.bn.running_mean.uniform_(-1, 1)
            old_m.bn.running_var.uniform_(0.5, 2)
            old_m.bn.weight.uniform_(0.5, 2)
    new_m = CNN(c_in=c_in_new, **new_kw).eval()
    old = torch_export(old_m, (torch.zeros(2, c_in_old, 8, 8),), dynamo=dynamo)
    new = torch_export(new_m, (torch.zeros(2, c_in_new, 8, 8),), dynamo=dynamo)
    return old, new


@pytest.mark.parametrize("dynamo", EXPORTERS)
def test_widened_conv_before_flatten_and_dense(dynamo):
    old, new = _cnn_pair(dynamo, dict(c2=4), dict(c2=7))
    res = S.surgery(old, new)
    assert res.plan.expected_preserved and res.verification.preserved
    fc = next(lp for lp in res.plan.layers if lp.id == "fc")
    assert fc.units["in"].copied == 36 and fc.units["in"].initialised == 27
    assert compare_shared(old, res.model, old_units=["0"], new_units=["0"], shape_rest=(8, 8), in_axis=1) < 1e-5


def test_added_input_channels():
    old, new = _cnn_pair(False, {}, {}, c_in_old=1, c_in_new=3)
    old = set_units(old, obs=["gray"])
    new = set_units(new, obs=["gray", "depth", "mask"])
    res = S.surgery(old, new)
    assert res.verification.preserved
    assert compare_shared(old, res.model, old_units=["gray"], new_units=["gray", "depth", "mask"], shape_rest=(8, 8), in_axis=1) < 1e-5


def test_batchnorm_after_widened_conv():
    # the legacy exporter folds BatchNorm into the conv unless constant folding is off; then its statistics are Constant nodes
    torch.manual_seed(0)
    old_m, new_m = CNN(c2=4, bn=True).eval(), CNN(c2=6, bn=True).eval()
    with torch.no_grad():
        old_m.bn.running_mean.uniform_(-1, 1)
        old_m.bn.running_var.uniform_(0.5, 2)
    paths = []
    import tempfile, os, onnx
    tmp = tempfile.mkdtemp()
    for m, name in ((old_m, "o"), (new_m, "n")):
        p = os.path.join(tmp, name + ".onnx")
        torch.onnx.export(m, (torch.zeros(2, 1, 8, 8),), p, dynamo=False, input_names=["obs"], output_names=["q"],
                          do_constant_folding=False,
                          dynamic_axes={"obs": {0: "b"}, "q": {0: "b"}})
        paths.append(onnx.load(p))
    old, new = paths
    assert any(n.op_type == "BatchNormalization" for n in new.graph.node)
    res = S.surgery(old, new)
    bn = next(lp for lp in res.plan.layers if lp.kind == "batchnorm")
    assert bn.units["out"].copied == 4 and bn.units["out"].initialised == 2
    assert res.verification.preserved
    assert compare_shared(old, res.model, old_units=["0"], new_units=["0"], shape_rest=(8, 8), in_axis=1) < 1e-5


@pytest.mark.parametrize("dynamo", EXPORTERS)
def test_depthwise_conv_channels_follow_their_inputs(dynamo):
    old, new = _cnn_pair(dynamo, dict(c1=4, depthwise=True), dict(c1=6, depthwise=True))
    res = S.surgery(old, new)
    dw = next(lp for lp in res.plan.layers if lp.id == "dw")
    assert dw.new.tied and dw.units["out"].copied == 4
    assert res.verification.preserved
    assert compare_shared(old, res.model, old_units=["0"], new_units=["0"], shape_rest=(8, 8), in_axis=1) < 1e-5


def test_inserted_conv_is_a_centred_dirac():
    old, new = _cnn_pair(False, {}, dict(extra_conv=True))
    res = S.surgery(old, new)
    assert res.plan.expected_preserved and res.verification.preserved
    w = next(numpy_helper.to_array(t) for t in res.model.graph.initializer
             if t.name in {s.new_tensor for lp in res.plan.layers if lp.id == "extra" for s in lp.slots if s.name == "weight"})
    assert w[:, :, 1, 1].tolist() == np.eye(4).tolist() and w.sum() == 4


def test_kernel_size_change_copies_the_centred_overlap():
    from helpers import dense_model  # noqa: F401
    class K(nn.Module):
        def __init__(self, k):
            super().__init__()
            self.c = nn.Conv2d(2, 3, k, padding=k // 2)

        def forward(self, x):
            return self.c(x).mean((2, 3))
    torch.manual_seed(0)
    old = torch_export(K(3), (torch.zeros(1, 2, 6, 6),), dynamo=False)
    new = torch_export(K(5), (torch.zeros(1, 2, 6, 6),), dynamo=False)
    res = S.surgery(old, new)
    wo = numpy_helper.to_array(next(t for t in old.graph.initializer if len(t.dims) == 4))
    wn = numpy_helper.to_array(next(t for t in res.model.graph.initializer if len(t.dims) == 4))
    assert np.array_equal(wn[:, :, 1:4, 1:4], wo)
    assert not wn[:, :, 0].any() and not wn[:, :, 4].any()
    assert any("kernel" in n for lp in res.plan.layers for n in lp.notes)


class Recurrent(nn.Module):
    def __init__(self, n_in, hidden, cell="LSTM", layers=1, bidirectional=False):
        super().__init__()
        self.rnn = getattr(nn, cell)(n_in, hidden, num_layers=layers, batch_first=True, bidirectional=bidirectional)
        self.head = nn.Linear(hidden * (2 if bidirectional else 1), 2)

    def forward(self, x):
        y, _ = self.rnn(x)
        return self.head(y)


@pytest.mark.parametrize("cell", ["LSTM", "GRU", "RNN"])
@pytest.mark.parametrize("dynamo", EXPORTERS)
def test_recurrent_new_inputs_and_wider_hidden_state(cell, dynamo):
    torch.manual_seed(0)
    old = set_units(torch_export(Recurrent(3, 5, cell), (torch.zeros(2, 4, 3),), dynamo=dynamo), obs=["a", "b", "c"])
    new = set_units(torch_export(Recurrent(4, 9, cell), (torch.zeros(2, 4, 4),), dynamo=dynamo), obs=["a", "x", "b", "c"])
    res = S.surgery(old, new)
    assert res.plan.expected_preserved and res.verification.preserved
    diff = compare_shared(old, res.model, old_units=["a", "b", "c"], new_units=["a", "x", "b", "c"], shape_rest=(4, 3), n=2)
    assert diff < 1e-5


def test_bidirectional_lstm_widened():
    torch.manual_seed(0)
    old = torch_export(Recurrent(3, 4, bidirectional=True), (torch.zeros(2, 4, 3),), dynamo=False)
    new = torch_export(Recurrent(3, 6, bidirectional=True), (torch.zeros(2, 4, 3),), dynamo=False)
    res = S.surgery(old, new)
    assert res.verification.preserved
    assert compare_shared(old, res.model, old_units=list("012"), new_units=list("012"), shape_rest=(4, 3)) < 1e-5


def test_direction_change_is_initialised_not_copied():
    old = torch_export(Recurrent(3, 4), (torch.zeros(2, 4, 3),), dynamo=False)
    new = torch_export(Recurrent(3, 4, bidirectional=True), (torch.zeros(2, 4, 3),), dynamo=False)
    p = S.plan(old, new)
    rnn = next(lp for lp in p.layers if lp.kind == "lstm")
    assert not rnn.copy and any("direction changed" in n for n in rnn.notes)
    assert not p.expected_preserved


def test_keras_lstm_through_tf2onnx():
    import keras
    def model(n_in, h):
        keras.utils.set_random_seed(0)
        return keras.Sequential([keras.Input((5, n_in)), keras.layers.LSTM(h, name="lstm"),
                                 keras.layers.Dense(2, name="d", bias_initializer="random_normal")])
    old = set_units(keras_export(model(3, 4), (5, 3)), obs=["a", "b", "c"])
    new = set_units(keras_export(model(4, 7), (5, 4)), obs=["a", "b", "c", "d"])
    res = S.surgery(old, new)
    assert res.plan.expected_preserved and res.verification.preserved
    assert compare_shared(old, res.model, old_units=["a", "b", "c"], new_units=list("abcd"), shape_rest=(5, 3)) < 1e-5


def test_keras_cnn_nhwc_through_tf2onnx():
    import keras
    def model(c):
        keras.utils.set_random_seed(0)
        return keras.Sequential([keras.Input((8, 8, 2)), keras.layers.Conv2D(c, 3, activation="relu", name="c1", bias_initializer="random_normal"),
                                 keras.layers.MaxPooling2D(2), keras.layers.Flatten(), keras.layers.Dense(2, name="d")])
    old = keras_export(model(3), (8, 8, 2), input_name="img")
    new = keras_export(model(5), (8, 8, 2), input_name="img")
    res = S.surgery(old, new)
    view = S.inspect(old)
    assert view["inputs"][0]["axis"] == 3  # channels last, found behind tf2onnx's Transpose
    assert res.verification.preserved
    assert compare_shared(old, res.model, old_units=["0", "1"], new_units=["0", "1"], shape_rest=(8, 8, 2), input_name="img") < 1e-5


def test_keras_gru_loop_is_refused_with_a_clear_message():
    import keras
    m = keras.Sequential([keras.Input((5, 3)), keras.layers.GRU(4, name="gru"), keras.layers.Dense(2, name="d")])
    proto = keras_export(m, (5, 3))
    with pytest.raises(S.SurgeryError, match="Loop.*not supported"):
        S.inspect(proto)


class Embed(nn.Module):
    def __init__(self, vocab, dim):
        super().__init__()
        self.emb = nn.Embedding(vocab, dim)
        self.head = nn.Linear(dim, 2)

    def forward(self, tokens):
        return self.head(self.emb(tokens).mean(1))


@pytest.mark.parametrize("dynamo", EXPORTERS)
def test_embedding_with_a_larger_vocabulary(dynamo):
    torch.manual_seed(0)
    old = torch_export(Embed(10, 4), (torch.zeros(2, 3, dtype=torch.long),), dynamo=dynamo, inputs=("tokens",))
    new = torch_export(Embed(16, 6), (torch.zeros(2, 3, dtype=torch.long),), dynamo=dynamo, inputs=("tokens",))
    res = S.surgery(old, new)
    emb = next(lp for lp in res.plan.layers if lp.kind == "embedding")
    assert emb.units["vocab"].copied == 10 and emb.units["out"].copied == 4
    assert res.verification.preserved
    tokens = np.random.default_rng(0).integers(0, 10, size=(8, 3)).astype(np.int64)
    assert np.abs(run(old, {"tokens": tokens})["q"] - run(res.model, {"tokens": tokens})["q"]).max() < 1e-5
