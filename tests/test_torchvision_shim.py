"""converters.torchvision_shim: torchvision (a CUDA build beside the CPU torch) imports, and its
classification models build and run, without the compiled ops."""
from __future__ import annotations

import torch

from onnx_surgery.converters.torchvision_shim import import_torchvision


def test_import_torchvision_builds_and_runs_a_classifier() -> None:
    tv = import_torchvision()
    assert import_torchvision() is tv   # idempotent
    model = tv.models.get_model("squeezenet1_1", weights=None, num_classes=7).eval()
    with torch.no_grad():
        assert model(torch.zeros(1, 3, 64, 64)).shape == (1, 7)
