"""A reshape that drops the size-1 axis of a tensor's one unit (a value head's `squeeze(-1)`, as
RLlib and CleanRL write it): the tensor after it is that unit, carrying no unit axis, and the
surgery goes on (it used to crash in heads.make_tu with an IndexError)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

import onnx_surgery
from onnx_surgery.converters import torch as ct


class ValueNet(torch.nn.Module):
    def __init__(self, obs: int):
        super().__init__()
        self.fc = torch.nn.Linear(obs, 8)
        self.v = torch.nn.Linear(8, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.v(torch.relu(self.fc(x))).squeeze(-1)


@pytest.mark.parametrize("dynamo", [False, True])
def test_a_squeezed_value_head_is_carried_and_preserved(tmp_path: Path, dynamo: bool) -> None:
    torch.manual_seed(0)
    paths = []
    for n in (2, 3):
        p = tmp_path / f"v{n}.onnx"
        ct.export(ValueNet(n).eval(), (torch.zeros(2, n),), str(p), input_names=["obs"], output_names=["value"],
                  dynamo=dynamo)
        paths.append(p)
    r = onnx_surgery.surgery(str(paths[0]), str(paths[1]))
    assert r.verification.preserved and r.plan.expected_preserved
    assert any("drops the axis of its one unit" in n for n in r.plan.notes), r.plan.notes
    out = r.save(tmp_path / "out.onnx")
    x = np.random.default_rng(1).standard_normal((5, 3)).astype(np.float32)
    x[:, 2] = np.random.default_rng(2).standard_normal(5)  # the new observation: zero weight, no influence
    old = ort.InferenceSession(str(paths[0])).run(None, {"obs": x[:, :2]})[0]
    new = ort.InferenceSession(str(out)).run(None, {"obs": x})[0]
    assert old.shape == new.shape == (5,)
    np.testing.assert_allclose(new, old, atol=1e-6)
