"""Framework converters for onnx-surgery: export with ids, load weights back.

``converters.torch``  PyTorch modules (both torch exporters)
``converters.keras``  Keras 3 models on TensorFlow (through tf2onnx)
``converters.sb3``    Stable-Baselines3 / sb3-contrib algorithms
``converters.jax``    Flax NNX modules (through jax2onnx)

Each submodule has ``export(...)``, which writes an ONNX file annotated with the
onnx-surgery contract (``onnx_surgery.layer_id`` on every trainable node, unit
ids for graph inputs and outputs, and a parameter map ``onnx_surgery.param_map``
telling which initializer holds which framework tensor and how it was
transformed), and ``load_weights(...)``, which puts the initializers of an ONNX
file (typically a surgery result) back into a framework model, undoing every
transform, all or nothing.

Importing ``converters`` imports neither torch nor tensorflow nor jax; the submodules
are imported on first attribute access (``converters.torch.export``) or
explicitly (``from converters import torch as ct``).
"""

from __future__ import annotations

import importlib
from typing import Any

from onnx_surgery.errors import SurgeryError

__all__ = ["ConversionError", "torch", "keras", "sb3", "jax"]

_SUBMODULES = ("torch", "keras", "sb3", "jax")


class ConversionError(SurgeryError, ValueError):
    """A model cannot be exported, or weights cannot be loaded back.

    The message is one line and names the offending parameter, layer or
    algorithm. A SurgeryError (the tool's own error, as the core raises it), and a
    ValueError as before.
    """


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        module = importlib.import_module(f"{__name__}.{name}")
        globals()[name] = module
        return module
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_SUBMODULES))
