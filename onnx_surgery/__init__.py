"""onnx-surgery: carry trained weights from an old network into a changed one, at the ONNX level.

The names below load on first use, so `onnx-surgery --help` does not wait for onnx to import."""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "surgery": "api",
    "plan": "api",
    "verify_models": "api",
    "inspect": "api",
    "annotate": "api",
    "Result": "api",
    "load": "io",
    "save": "io",
    "covered_ops": "rules",
    "Plan": "plan_value",
    "Verification": "verify",
    "SurgeryError": "errors",
    "NotPreservedError": "errors",
    "remap_state": "remap",
}
__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'onnx_surgery' has no attribute {name!r}")


def __dir__():
    return __all__
