"""Import torchvision beside a CPU torch whose compiled torchvision ops do not load.

The torchvision wheel on the registry is a CUDA build: next to the CPU torch its ``_C`` extension
does not load, and ``import torchvision`` then fails at ``register_fake("torchvision::nms")``
(``operator torchvision::nms does not exist``); ``transformers`` and ``timm`` import torchvision
and fail with it. Classification models use none of those ops, so declaring the two schemas that
torchvision registers fake kernels for at import is enough. Detection models that call ``nms``
get torch's "no kernel" error at run time, which is honest.
"""

from __future__ import annotations

import types

__all__ = ["import_torchvision", "prepare"]

# the ops torchvision's _meta_registrations registers with torch.library.register_fake at import
_SCHEMAS = (
    "nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
    "qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
)
_LIBRARIES: list = []  # a Library's definitions last as long as the object does


def _declare_missing_ops() -> None:
    """Declare the op schemas torchvision registers fake kernels for, where torch lacks them."""
    import torch

    missing = [s for s in _SCHEMAS if not _has_op(torch, s.split("(", 1)[0])]
    if not missing:
        return
    lib = torch.library.Library("torchvision", "FRAGMENT")
    for schema in missing:
        lib.define(schema)
    _LIBRARIES.append(lib)


def _has_op(torch: types.ModuleType, name: str) -> bool:
    try:
        torch._C._dispatch_find_schema_or_throw(f"torchvision::{name}", "")
    except RuntimeError:
        return False
    return True


def prepare() -> None:
    """Make a later ``import torchvision`` (and so ``import transformers``, ``import timm``) work beside
    the CPU torch: declare the missing schemas if torchvision is installed and not yet imported.
    converters.torch calls it on import; a script that imports transformers first calls it itself.

    Examples:
        >>> from onnx_surgery.converters import torchvision_shim
        >>> torchvision_shim.prepare()
        >>> import transformers
    """
    import importlib.util
    import sys

    if "torchvision" not in sys.modules and importlib.util.find_spec("torchvision") is not None:
        _declare_missing_ops()


def import_torchvision() -> types.ModuleType:
    """``import torchvision``, declaring first the op schemas a CPU torch lacks (idempotent).

    Returns:
        The torchvision module.

    Examples:
        >>> torchvision = import_torchvision()
        >>> net = torchvision.models.resnet18()
    """
    import sys

    if "torchvision" in sys.modules:
        return sys.modules["torchvision"]
    _declare_missing_ops()
    import torchvision

    return torchvision
