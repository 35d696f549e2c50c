"""Attention and transformers: surgeries on torch nn.TransformerEncoder / nn.MultiheadAttention
models under both torch exporters, checked by the tool and by our own onnxruntime comparison."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

import onnx_surgery
from helpers import compare_shared, torch_export

T, NF = 5, 4


@pytest.fixture(autouse=True)
def _no_fastpath():
    """torch's fused transformer kernels have no ONNX export; the converter turns them off the same way."""
    before = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    yield
    torch.backends.mha.set_fastpath_enabled(before)


class Encoder(nn.Module):
    """Entities as tokens: a Linear embedding, a TransformerEncoder, mean pooling, a Q head."""

    def __init__(self, nf=NF, d=8, heads=2, ff=16, layers=1, norm_first=True, actions=2, positions=None):
        super().__init__()
        self.emb = nn.Linear(nf, d)
        self.pos = nn.Embedding(positions, d) if positions else None
        block = nn.TransformerEncoderLayer(d, heads, ff, dropout=0.0, batch_first=True, norm_first=norm_first)
        self.enc = nn.TransformerEncoder(block, layers, enable_nested_tensor=False)
        self.head = nn.Linear(d, actions)

    def forward(self, obs):
        x = self.emb(obs)
        if self.pos is not None:   # learned positions, as many as the sequence has
            x = x + self.pos.weight[: obs.shape[1]]
        return self.head(self.enc(x).mean(1))


class EntityAttention(nn.Module):
    """One nn.MultiheadAttention over entity embeddings with a residual, no norm."""

    def __init__(self, nf=NF, d=8, heads=2, actions=2):
        super().__init__()
        self.emb = nn.Linear(nf, d)
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.head = nn.Linear(d, actions)

    def forward(self, obs):
        x = self.emb(obs)
        a, _ = self.attn(x, x, x, need_weights=False)
        return self.head((x + a).mean(1))


def _pair(old, new, dynamo, nf_old=NF, nf_new=NF):
    torch.manual_seed(0)
    o = torch_export(old.eval(), (torch.randn(2, T, nf_old),), dynamo=dynamo)
    n = torch_export(new.eval(), (torch.randn(2, T, nf_new),), dynamo=dynamo)
    return o, n


def _exact(old, new, dynamo, nf_old=NF, nf_new=NF, **kw):
    o, n = _pair(old, new, dynamo, nf_old, nf_new)
    res = onnx_surgery.surgery(o, n, **kw)
    assert res.plan.expected_preserved, res.plan.reasons
    assert res.verification.preserved and res.verification.max_abs_diff <= 1e-5
    units_old = [str(i) for i in range(nf_old)]
    units_new = [str(i) for i in range(nf_new)]
    diff = compare_shared(o, res.model, old_units=units_old, new_units=units_new, shape_rest=(T, nf_old))
    assert diff <= 1e-5, diff
    return res


@pytest.mark.parametrize("dynamo", [False, True])
def test_wider_feedforward(dynamo):
    torch.manual_seed(1)
    res = _exact(Encoder(ff=16), Encoder(ff=32), dynamo)
    lin1 = next(lp for lp in res.plan.layers if lp.id.endswith("linear1"))
    assert lin1.units["out"].copied == 16 and lin1.units["out"].initialised == 16


@pytest.mark.parametrize("dynamo", [False, True])
def test_more_heads_same_head_dim(dynamo):
    torch.manual_seed(2)
    res = _exact(EntityAttention(d=8, heads=2), EntityAttention(d=12, heads=3), dynamo)
    new_attn = res.plan.new.layer_by_id["attn"]
    # the packed in_proj: q, k, v blocks of heads of 4, so head 2 is new in every block
    assert new_attn.out_ids[8:12] == ["attn:0.2.0", "attn:0.2.1", "attn:0.2.2", "attn:0.2.3"]
    proj = next(lp for lp in res.plan.layers if lp.id == "attn")
    assert proj.units["out"].copied == 24 and proj.units["out"].initialised == 12


@pytest.mark.parametrize("dynamo", [False, True])
def test_one_head_to_two(dynamo):
    torch.manual_seed(3)
    _exact(EntityAttention(d=8, heads=1), EntityAttention(d=16, heads=2), dynamo)
