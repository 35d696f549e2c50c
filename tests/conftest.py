import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


import pytest  # noqa: E402

from onnx_surgery.converters.torchvision_shim import prepare  # noqa: E402

prepare()  # tests import transformers and timm directly: torchvision (a CUDA build) must import first


@pytest.fixture(scope="module")
def one_torch_thread():
    """Small nets and tiny convolutions run many times faster on one torch thread than on two
    on a 2-core machine shared with other work (SB3 tests ask for it with pytestmark)."""
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
