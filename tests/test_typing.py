"""The public API is typed (issue 20, point 8): every callable in `onnx_surgery.__all__` and every
public function of the converters annotates all its parameters and its return, and the package
ships `py.typed`; so a new public name cannot arrive untyped."""
from __future__ import annotations

import importlib
import inspect
from pathlib import Path
from typing import Any

import pytest

import onnx_surgery

CONVERTERS = ("onnx_surgery.converters.torch", "onnx_surgery.converters.keras", "onnx_surgery.converters.sb3",
              "onnx_surgery.converters.jax")


def _missing(fn: Any) -> list[str]:
    """The parameters (and 'return') of `fn` that carry no annotation."""
    sig = inspect.signature(fn)
    out = [name for name, p in sig.parameters.items()
           if name not in ("self", "cls") and p.annotation is inspect.Parameter.empty]
    if sig.return_annotation is inspect.Signature.empty:
        out.append("return")
    return out


def _callables_of(obj: Any, prefix: str) -> dict[str, Any]:
    """`obj` itself if it is a function, or a class's constructor and public methods."""
    if inspect.isclass(obj):
        if issubclass(obj, BaseException):
            return {}   # exceptions: constructed with a message, typed by BaseException
        found = {f"{prefix}.{name}": member for name, member in vars(obj).items()
                 if inspect.isfunction(member) and (not name.startswith("_") or name == "__init__")}
        return found
    if callable(obj):
        return {prefix: obj}
    return {}


def _public_api() -> dict[str, Any]:
    found: dict[str, Any] = {}
    for name in onnx_surgery.__all__:
        if name != "__version__":
            found.update(_callables_of(getattr(onnx_surgery, name), f"onnx_surgery.{name}"))
    return found


def _converter_api(module_name: str) -> dict[str, Any]:
    module = importlib.import_module(module_name)
    return {f"{module_name}.{name}": fn for name, fn in vars(module).items()
            if inspect.isfunction(fn) and not name.startswith("_") and fn.__module__ == module_name}


@pytest.mark.parametrize("qualname,fn", sorted(_public_api().items()))
def test_public_api_is_annotated(qualname: str, fn: Any) -> None:
    assert not _missing(fn), f"{qualname} lacks annotations for {_missing(fn)}"


@pytest.mark.parametrize("module_name", CONVERTERS)
def test_converters_are_annotated(module_name: str) -> None:
    functions = _converter_api(module_name)
    assert functions, module_name
    untyped = {q: _missing(fn) for q, fn in functions.items() if _missing(fn)}
    assert not untyped, f"untyped public converter functions: {untyped}"


def test_py_typed_ships() -> None:
    package = Path(onnx_surgery.__file__).parent
    assert (package / "py.typed").is_file()
