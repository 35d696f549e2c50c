"""The dueling head of value-based RL agents (issue 21): Q = V + A, with V of shape [B, 1] broadcast
over the A actions of [B, A], and the usual Q = V + A - mean(A) over the actions. Exported by both
real torch exporters and checked by our own onnxruntime run of old against result.

The value's single unit is broadcast over the actions: the sum carries the actions' units. Adding
actions to the mean-subtracted head changes the mean, so the plan says why it does not preserve and
the verification agrees; the same head made wider inside preserves."""
from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

import onnx_surgery
from onnx_surgery.converters import torch as ct


class Dueling(torch.nn.Module):
    def __init__(self, actions: int = 3, hidden: int = 16, subtract_mean: bool = True) -> None:
        super().__init__()
        self.body = torch.nn.Sequential(torch.nn.Linear(4, hidden), torch.nn.ReLU())
        self.advantage = torch.nn.Linear(hidden, actions)
        self.value = torch.nn.Linear(hidden, 1)
        self.subtract_mean = subtract_mean

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        h = self.body(obs)
        a = self.advantage(h)
        q = self.value(h) + a
        return q - a.mean(dim=1, keepdim=True) if self.subtract_mean else q


def surgery(tmp_path, old: torch.nn.Module, new: torch.nn.Module, dynamo: bool):
    """Export both, run the surgery (verification on), and compare old against result ourselves."""
    paths = {n: str(tmp_path / f"{n}.onnx") for n in ("old", "new", "result")}
    x = torch.randn(2, 4)
    for name, module, seed in (("old", old, 0), ("new", new, 1)):
        torch.manual_seed(seed)
        for p in module.parameters():
            torch.nn.init.normal_(p, 0, 0.5)
        ct.export(module.eval(), (x,), paths[name], input_names=["obs"], output_names=["q"], dynamo=dynamo)
    result = onnx_surgery.surgery(paths["old"], paths["new"], progress=False)
    result.save(paths["result"])
    probe = np.random.default_rng(7).standard_normal((16, 4)).astype(np.float32)
    a = ort.InferenceSession(paths["old"]).run(None, {"obs": probe})[0]
    b = ort.InferenceSession(paths["result"]).run(None, {"obs": probe})[0]
    return result, float(np.abs(a - b[:, : a.shape[1]]).max())


@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
def test_value_broadcast_over_more_actions_preserves(tmp_path, dynamo):
    old, new = Dueling(3, 16, subtract_mean=False), Dueling(5, 24, subtract_mean=False)
    result, diff = surgery(tmp_path, old, new, dynamo)
    assert result.plan.expected_preserved and result.verification.preserved
    assert diff <= 1e-5
    assert any("single unit is broadcast" in n for n in result.plan.notes)


@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
def test_mean_subtracted_head_made_wider_inside_preserves(tmp_path, dynamo):
    result, diff = surgery(tmp_path, Dueling(3, 16), Dueling(3, 24), dynamo)
    assert result.plan.expected_preserved and result.verification.preserved
    assert diff <= 1e-5


@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
def test_more_actions_change_the_mean_and_the_plan_says_so(tmp_path, dynamo):
    result, diff = surgery(tmp_path, Dueling(3, 16), Dueling(5, 16), dynamo)
    assert not result.plan.expected_preserved
    assert any("ReduceMean" in r and "2 new unit(s)" in r for r in result.plan.reasons)
    assert diff > 1e-3 and not result.verification.preserved
