"""Phi-3's MLP (issue 21): one projection packs gate and up, `gate, up = proj(x).chunk(2, -1)`, and
`up * silu(gate)` makes unit i of one half and unit i of the other one unit. The layer's out axis
then holds each id twice; the plan paired every copy with the old model's last one and said the
layer drops half its units (tokens +8 on Phi-3 was "not expected to preserve"). The k-th copy of an
id pairs with the old k-th. A small packed MLP through both torch exporters (the legacy one writes
the chunk as Slices with bounds computed from the shape), our own onnxruntime comparison.

Slow (about 10 s of CPU): four exports."""
from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

import onnx_surgery
from onnx_surgery.converters import torch as ct


class PackedMLP(torch.nn.Module):
    def __init__(self, hidden: int = 6, classes: int = 5, width: int = 4) -> None:
        super().__init__()
        self.gate_up = torch.nn.Linear(width, 2 * hidden)
        self.down = torch.nn.Linear(hidden, width)
        self.head = torch.nn.Linear(width, classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate, up = self.gate_up(x).chunk(2, dim=-1)
        return self.head(x + self.down(up * torch.nn.functional.silu(gate)))


@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
@pytest.mark.parametrize("change", [{"classes": 8}, {"hidden": 9}], ids=["classes", "wider"])
def test_packed_halves_pair_copy_by_copy(tmp_path, dynamo, change):
    paths = {n: str(tmp_path / f"{n}.onnx") for n in ("old", "new", "result")}
    x = torch.randn(2, 3, 4)
    for name, kw in (("old", {}), ("new", change)):
        torch.manual_seed(0)
        ct.export(PackedMLP(**kw).eval(), (x,), paths[name], input_names=["x"], output_names=["out"], dynamo=dynamo)
    result = onnx_surgery.surgery(paths["old"], paths["new"], progress=False)
    result.save(paths["result"])
    assert not any("drops" in r for r in result.plan.reasons), result.plan.reasons
    assert result.plan.expected_preserved and result.verification.preserved
    probe = np.random.default_rng(5).standard_normal((3, 3, 4)).astype(np.float32)
    a = ort.InferenceSession(paths["old"]).run(None, {"x": probe})[0]
    b = ort.InferenceSession(paths["result"]).run(None, {"x": probe})[0]
    assert float(np.abs(a - b[..., : a.shape[-1]]).max()) <= 1e-5
