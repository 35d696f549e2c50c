"""Grouped convolutions (issue 21): RegNet's and ResNeXt's 3x3 convs read their inputs in groups,
weight [out, in/group, k, k]. They copy group by group: output channel o of a new group that is an
old group reads that old group's inputs at the same places, and whole new groups are initialised.
A reduced torchvision RegNet (two stages of one block) through the real torch exporters, checked by
our own onnxruntime run of old against result.

Slow (about 20 s of CPU)."""
from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

import onnx_surgery
from onnx_surgery.converters import torch as ct
from onnx_surgery.converters.torchvision_shim import import_torchvision


def regnet(seed: int, classes: int = 10, widths: tuple[int, int] = (16, 32), group_width: int = 8) -> torch.nn.Module:
    import_torchvision()
    from torchvision.models.regnet import BlockParams, RegNet

    torch.manual_seed(seed)
    params = BlockParams(depths=[1, 1], widths=list(widths), group_widths=[group_width] * 2,
                         bottleneck_multipliers=[1.0, 1.0], strides=[2, 2])
    m = RegNet(params, num_classes=classes)
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0, 0.3)
    return m.eval()


def surgery(tmp_path, old: torch.nn.Module, new: torch.nn.Module, dynamo: bool = False, init: str = "preserve"):
    paths = {n: str(tmp_path / f"{n}.onnx") for n in ("old", "new", "result")}
    x = torch.randn(2, 3, 32, 32)
    ct.export(old, (x,), paths["old"], input_names=["image"], output_names=["out"], dynamo=dynamo)
    ct.export(new, (x,), paths["new"], input_names=["image"], output_names=["out"], dynamo=dynamo)
    result = onnx_surgery.surgery(paths["old"], paths["new"], init=init, progress=False)
    result.save(paths["result"])
    probe = np.random.default_rng(3).standard_normal((3, 3, 32, 32)).astype(np.float32)
    a = ort.InferenceSession(paths["old"]).run(None, {"image": probe})[0]
    b = ort.InferenceSession(paths["result"]).run(None, {"image": probe})[0]
    return result, float(np.abs(a - b[:, : a.shape[1]]).max())


@pytest.mark.parametrize("dynamo", [True, False], ids=["dynamo", "legacy"])
def test_unchanged_grouped_convs_copy_as_they_are(tmp_path, dynamo):
    result, diff = surgery(tmp_path, regnet(0), regnet(1, classes=12), dynamo)
    assert result.plan.expected_preserved and result.verification.preserved
    assert diff <= 1e-5


def test_whole_new_groups_are_new_and_the_old_ones_copy(tmp_path):
    """RegNet's way to widen: the group width stays, the number of groups grows (2 -> 3, 4 -> 6)."""
    result, diff = surgery(tmp_path, regnet(0), regnet(1, widths=(24, 48)))
    assert result.plan.expected_preserved and result.verification.preserved
    assert diff <= 1e-5
    assert all(lp.copy for lp in result.plan.layers if lp.id.endswith("f.b.0"))


def test_groups_that_cannot_be_told_apart_are_a_reason(tmp_path):
    """Wider groups with new channels appended after the last one: old group 1's inputs land in new
    group 0, so no copy is exact; the plan says so and verification agrees."""
    result, diff = surgery(tmp_path, regnet(0), regnet(1, widths=(24, 48), group_width=12))
    assert not result.plan.expected_preserved
    assert any("grouped convolution (group 2 -> 2)" in r and "not remapped" in r for r in result.plan.reasons)
    assert diff > 1e-3 and not result.verification.preserved


def test_clone_does_not_remap_groups(tmp_path):
    result, _ = surgery(tmp_path, regnet(0), regnet(1, widths=(32, 64)), init="clone")
    assert not result.plan.expected_preserved
    assert any("--init clone does not remap its groups" in r for r in result.plan.reasons)
    assert not result.verification.preserved
