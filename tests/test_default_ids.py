"""Default layer ids of fused recurrent nodes: their module's name under both torch exporters, so
that the ids survive unrelated changes elsewhere in the graph (no annotations, no converter).

Slow (about 3 minutes at load 13): the dynamo exporter traces LSTM and GRU modules, whose
decomposition into ONNX is the exporter's slowest path."""
from __future__ import annotations

import os
import re
import tempfile


import numpy as np  # noqa: E402
import onnx  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

import onnx_surgery  # noqa: E402
from helpers import quiet, run, torch_export  # noqa: E402


class Policy(nn.Module):
    def __init__(self, n_obs=2, hidden=8, pre=False, cell=nn.LSTM, name="lstm"):
        super().__init__()
        self.pre = nn.Linear(n_obs, n_obs) if pre else None   # an unrelated change in front
        self.name = name
        setattr(self, name, cell(n_obs, hidden, batch_first=True))
        self.head = nn.Linear(hidden, 2)

    def forward(self, x):
        y, _ = getattr(self, self.name)(self.pre(x) if self.pre is not None else x)
        return self.head(y[:, -1])


def export_opset17(module, example) -> onnx.ModelProto:
    """The dynamo exporter asked for opset 17 (as models/make_models.py does): it converts its graph
    down, and the conversion drops the nodes' name scopes."""
    module.eval()
    with tempfile.TemporaryDirectory() as tmp, torch.no_grad(), quiet():
        path = os.path.join(tmp, "m.onnx")
        batch = torch.export.Dim("batch", min=1, max=64)
        example = tuple(torch.zeros(2, *e.shape[1:]) for e in example)   # (a batch of 1 would be taken as static)
        torch.onnx.export(module, example, path, input_names=["obs"], output_names=["q"], dynamo=True, opset_version=17,
                          dynamic_shapes=({0: batch},))
        return onnx.load(path)


def ids(model) -> list[tuple[str, str]]:
    return [(layer.id, layer.kind) for layer in onnx_surgery.plan(model, model).old.layers]


def test_fused_recurrent_nodes_take_their_modules_name():
    x = (torch.zeros(2, 5, 2),)   # (the dynamo exporter takes a batch of 1 as static)
    for cell, kind in ((nn.LSTM, "lstm"), (nn.GRU, "gru")):
        torch.manual_seed(0)
        for dynamo in (False, True) if cell is nn.LSTM else ():   # with name scopes and node names: any module name
            m = torch_export(Policy(cell=cell, name="enc"), x, dynamo=dynamo)
            assert ids(m) == [("enc", kind), ("head", "dense")], (dynamo, ids(m))
        # without them (dynamo converting down to opset 17): the call's name, not 'node_lstm__2'
        m = export_opset17(Policy(cell=cell, name=kind), x)
        assert any(re.fullmatch(f"node_{kind}__\\d+", n.name) for n in m.graph.node), [n.name for n in m.graph.node]
        assert ids(m) == [(kind, kind), ("head", "dense")], ids(m)


def test_ids_survive_an_unrelated_layer_and_the_lstm_is_transferred():
    """Old: LSTM of 8 units; new: a Linear in front and 16 units. Under each exporter the LSTM pairs
    by its default id, its weights are copied, and the result computes the old function."""
    x = (torch.zeros(2, 5, 2),)   # (the dynamo exporter takes a batch of 1 as static)
    obs = np.random.default_rng(0).standard_normal((4, 5, 2)).astype(np.float32)
    exports = {"legacy": lambda m: torch_export(m, x, dynamo=False), "dynamo": lambda m: torch_export(m, x, dynamo=True),
               "dynamo, opset 17": lambda m: export_opset17(m, x)}
    for name, export in exports.items():
        torch.manual_seed(0)
        old, new = export(Policy(hidden=8)), export(Policy(hidden=16, pre=True))
        plan = onnx_surgery.plan(old, new)
        status = {lp.id: (lp.status, lp.old.id if lp.old is not None else None) for lp in plan.layers}
        assert status["lstm"] == ("transferred", "lstm"), (name, status)
        assert status["head"] == ("transferred", "head"), (name, status)
        result = onnx_surgery.surgery(old, new, verify=False)
        a, b = run(old, {"obs": obs})["q"], run(result.model, {"obs": obs})["q"]
        assert float(np.abs(a - b).max()) < 1e-5, name
