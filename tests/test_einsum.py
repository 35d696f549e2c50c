"""Einsum as a batched matrix product (issue 21: MaxViT's relative attention writes Q K^T and
weights times V as `torch.einsum`): a small attention written with `torch.einsum`, and a reduced
torchvision MaxViT (one stage of one block, 16 wide, 32x32 input), each through the dynamo exporter,
the surgery and our own onnxruntime comparison. An equation that is no matrix product, or that
contracts units with a weight, stays a refusal.

Slow (about 40 s of CPU): the MaxViT's two dynamo exports."""
from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

import onnx_surgery
from onnx_surgery.converters import torch as ct
from onnx_surgery.converters.torchvision_shim import import_torchvision


class EinsumAttention(torch.nn.Module):
    """Two heads of attention over a sequence, both products written as einsum, and a head."""

    def __init__(self, classes: int = 5, width: int = 8, heads: int = 2) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = torch.nn.Linear(width, 3 * width)
        self.proj = torch.nn.Linear(width, width)
        self.head = torch.nn.Linear(width, classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c = x.shape
        q, k, v = self.qkv(x).reshape(b, t, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        scores = torch.einsum("bhid,bhjd->bhij", q, k) / (c // self.heads) ** 0.5
        y = torch.einsum("bhij,bhjd->bhid", scores.softmax(-1), v)
        return self.head((x + self.proj(y.transpose(1, 2).reshape(b, t, c))).mean(1))


class Odd(torch.nn.Module):
    """An einsum the rule does not cover: `equation` over the units of a linear layer (and a weight)."""

    def __init__(self, equation: str, classes: int = 5) -> None:
        super().__init__()
        self.equation, self.with_weight = equation, equation.startswith("bi,ij")
        self.lin = torch.nn.Linear(4, 4)
        self.w = torch.nn.Parameter(torch.randn(4, 4))
        self.head = torch.nn.Linear(4, classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.lin(x)
        y = torch.einsum(self.equation, h, self.w if self.with_weight else h)
        return self.head(y.reshape(x.shape[0], -1)[:, :4])


def surgery(tmp_path, old: torch.nn.Module, new: torch.nn.Module, x: torch.Tensor) -> tuple:
    paths = {n: str(tmp_path / f"{n}.onnx") for n in ("old", "new", "result")}
    for name, module in (("old", old), ("new", new)):
        ct.export(module.eval(), (x,), paths[name], input_names=["x"], output_names=["out"], dynamo=True)
    result = onnx_surgery.surgery(paths["old"], paths["new"], progress=False)
    result.save(paths["result"])
    return result, paths


def own_diff(paths: dict, probe: np.ndarray) -> float:
    a = ort.InferenceSession(paths["old"]).run(None, {"x": probe})[0]
    b = ort.InferenceSession(paths["result"]).run(None, {"x": probe})[0]
    return float(np.abs(a - b[:, : a.shape[1]]).max())


def test_einsum_attention_keeps_every_old_logit(tmp_path):
    torch.manual_seed(0)
    old = EinsumAttention()
    torch.manual_seed(1)
    result, paths = surgery(tmp_path, old, EinsumAttention(classes=8), torch.randn(2, 6, 8))
    assert result.plan.expected_preserved and result.verification.preserved
    probe = np.random.default_rng(3).standard_normal((3, 6, 8)).astype(np.float32)
    assert own_diff(paths, probe) <= 1e-5


def test_reduced_maxvit_keeps_every_old_logit(tmp_path):
    tv = import_torchvision()

    def maxvit(classes: int) -> torch.nn.Module:
        torch.manual_seed(classes)  # other seeds: the relative position tables differ, and are copied
        return tv.models.MaxVit(input_size=(32, 32), stem_channels=16, partition_size=4, block_channels=[16],
                                block_layers=[1], head_dim=8, stochastic_depth_prob=0.0, num_classes=classes)

    result, paths = surgery(tmp_path, maxvit(10), maxvit(13), torch.randn(2, 3, 32, 32))
    assert result.plan.expected_preserved and result.verification.preserved
    probe = np.random.default_rng(4).standard_normal((2, 3, 32, 32)).astype(np.float32)
    assert own_diff(paths, probe) <= 1e-5


@pytest.mark.parametrize(("equation", "message"), [
    ("bi,ij->bj", "contracts units with the weight"),      # the weight's rows meet the linear layer's units
    ("bi,bi->bi", "no rule for this op"),                  # a product position by position contracts nothing
], ids=["weight", "outer"])
def test_other_einsums_are_refused(tmp_path, equation, message):
    with pytest.raises(onnx_surgery.SurgeryError, match=message):
        surgery(tmp_path, Odd(equation), Odd(equation, classes=7), torch.randn(2, 4))
