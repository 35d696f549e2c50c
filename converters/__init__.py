"""Framework converters for onnx-surgery: export with ids, load weights back.

Imported as ``onnx_surgery.converters`` (the code is the repository's top-level ``converters/``
folder, which the build installs under that name):

``onnx_surgery.converters.torch``  PyTorch modules (both torch exporters)
``onnx_surgery.converters.keras``  Keras 3 models on TensorFlow (through tf2onnx)
``onnx_surgery.converters.sb3``    Stable-Baselines3 / sb3-contrib algorithms
``onnx_surgery.converters.rllib``  RLlib (Ray) RLModules and Algorithms, new API stack
``onnx_surgery.converters.jax``    Flax NNX modules (through jax2onnx)

Each submodule has ``export(...)``, which writes an ONNX file annotated with the
onnx-surgery contract (``onnx_surgery.layer_id`` on every trainable node, unit
ids for graph inputs and outputs, and a parameter map ``onnx_surgery.param_map``
telling which initializer holds which framework tensor and how it was
transformed), and ``load_weights(...)``, which puts the initializers of an ONNX
file (typically a surgery result) back into a framework model, undoing every
transform, all or nothing.

Importing ``onnx_surgery.converters`` imports neither torch nor tensorflow nor jax (and
``import onnx_surgery`` does not import it); the submodules are imported on first
attribute access (``onnx_surgery.converters.torch.export``) or explicitly
(``from onnx_surgery.converters import torch as ct``).
"""

from __future__ import annotations

import importlib
from typing import Any

from onnx_surgery.errors import SurgeryError

if __name__ != "onnx_surgery.converters":
    # the folder's own name, importable from a checkout's root: the name 0.1 installed, which
    # collides with an unrelated package on the registry; one name, so one ConversionError
    raise ImportError(
        f"the converters are imported as onnx_surgery.converters, not {__name__}: "
        "`from onnx_surgery.converters import torch as ct`"
    )

__all__ = ["ConversionError", "torch", "keras", "sb3", "rllib", "jax"]

_SUBMODULES = ("torch", "keras", "sb3", "rllib", "jax")


class ConversionError(SurgeryError, ValueError):
    """A model cannot be exported, or weights cannot be loaded back.

    The message is one line and names the offending parameter, layer or
    algorithm. A SurgeryError (the tool's own error, as the core raises it), and a
    ValueError as before.

    Examples:
        >>> from onnx_surgery.converters import ConversionError, torch as ct
        >>> try:
        ...     ct.load_weights(other_net, "old.onnx")   # a module of another architecture
        ... except ConversionError as e:
        ...     print(e)
    """


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        module = importlib.import_module(f"{__name__}.{name}")
        globals()[name] = module
        return module
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_SUBMODULES))
