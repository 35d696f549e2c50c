"""Relative position bias tables (issue 21, Deliver 1): Swin's and MaxViT's `table[index]` added to
the attention scores, a learned [positions, heads] tensor in no layer. A trained old model's tables
were kept at the new model's values and the plan said not preserved; the sweep hid it (one seed for
both models). They are a layer of their own (kinds/relpos.py), copied by the scores' head units. A
reduced torchvision Swin through the dynamo exporter, old and new from different seeds, our own
onnxruntime comparison (MaxViT's: tests/test_einsum.py).

Slow (about 30 s of CPU): two dynamo exports."""
from __future__ import annotations

import numpy as np
import onnxruntime as ort
import torch

import onnx_surgery
from onnx_surgery.converters import torch as ct
from onnx_surgery.converters.torchvision_shim import import_torchvision


def swin(classes: int) -> torch.nn.Module:
    import_torchvision()
    from torchvision.models.swin_transformer import SwinTransformer

    torch.manual_seed(classes)
    module = SwinTransformer(patch_size=[4, 4], embed_dim=24, depths=[2, 2], num_heads=[2, 2], window_size=[4, 4],
                             num_classes=classes).eval()
    with torch.no_grad():
        for name, p in module.named_parameters():
            if "relative_position_bias_table" in name:
                p.normal_(0, 1.0)  # torchvision starts it near zero: make it count
    return module


def test_swin_relative_position_tables_are_copied(tmp_path):
    paths = {n: str(tmp_path / f"{n}.onnx") for n in ("old", "new", "result")}
    x = torch.randn(2, 3, 64, 64)
    for name, classes in (("old", 10), ("new", 13)):
        ct.export(swin(classes), (x,), paths[name], input_names=["image"], output_names=["out"], dynamo=True)
    result = onnx_surgery.surgery(paths["old"], paths["new"], progress=False)
    result.save(paths["result"])
    assert not result.plan.reasons and result.verification.preserved
    assert sum(lp.kind == "relpos" for lp in result.plan.layers) == 4   # one table per block
    probe = np.random.default_rng(7).standard_normal((2, 3, 64, 64)).astype(np.float32)
    a = ort.InferenceSession(paths["old"]).run(None, {"image": probe})[0]
    b = ort.InferenceSession(paths["result"]).run(None, {"image": probe})[0]
    assert float(np.abs(a - b[:, : a.shape[1]]).max()) <= 1e-5
