"""onnx-surgery: carry trained weights from an old network into a changed one, at the ONNX level.

The names below load on first use, so `onnx-surgery --help` does not wait for onnx to import."""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_MODULE_EXPORTS = {  # module -> the public names it gives the package
    "api": ("surgery", "plan", "verify_models", "inspect", "annotate", "Result"),
    "io": ("load", "save"),
    "rules": ("covered_ops",),
    "plan_value": ("Plan",),
    "verify": ("Verification",),
    "errors": ("SurgeryError", "NotPreservedError"),
    "remap": ("remap_state",),
}
_EXPORTS = {name: module for module, names in _MODULE_EXPORTS.items() for name in names}
__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'onnx_surgery' has no attribute {name!r}")


def __dir__():
    return __all__
