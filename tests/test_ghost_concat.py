"""GhostNet's ghost module (issue 21): `cat([y, depthwise(y)])` with y = primary(x). A depthwise conv's
output channels carry its input's unit ids (channel c from channel c), so the two halves of the
Concat came with the same ids; added to a residual, that made channel c and c + n one unit and the
plan dropped half of them. The second occurrence of an id in a Concat is another unit. A small
ghost block through both real torch exporters, checked by our own onnxruntime comparison.

Slow (about 10 s of CPU)."""
from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

import onnx_surgery
from onnx_surgery.converters import torch as ct


class Ghost(torch.nn.Module):
    def __init__(self, half: int = 4, classes: int = 5) -> None:
        super().__init__()
        self.stem = torch.nn.Conv2d(3, 2 * half, 3, padding=1)
        self.primary = torch.nn.Conv2d(2 * half, half, 1)
        self.cheap = torch.nn.Conv2d(half, half, 3, padding=1, groups=half)
        self.head = torch.nn.Linear(2 * half, classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.stem(x))
        y = self.primary(h)
        h = h + torch.cat([y, self.cheap(y)], dim=1)
        return self.head(h.mean((2, 3)))


@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
def test_ghost_halves_are_distinct_units(tmp_path, dynamo):
    paths = {n: str(tmp_path / f"{n}.onnx") for n in ("old", "new", "result")}
    x = torch.randn(2, 3, 8, 8)
    for name, module in (("old", Ghost()), ("new", Ghost(classes=7))):
        ct.export(module.eval(), (x,), paths[name], input_names=["image"], output_names=["out"], dynamo=dynamo)
    result = onnx_surgery.surgery(paths["old"], paths["new"], progress=False)
    result.save(paths["result"])
    assert result.plan.expected_preserved and result.verification.preserved
    assert not any("drops" in r for r in result.plan.reasons)
    probe = np.random.default_rng(3).standard_normal((3, 3, 8, 8)).astype(np.float32)
    a = ort.InferenceSession(paths["old"]).run(None, {"image": probe})[0]
    b = ort.InferenceSession(paths["result"]).run(None, {"image": probe})[0]
    assert float(np.abs(a - b[:, : a.shape[1]]).max()) <= 1e-5
