"""Every public name has a docstring the API reference can show (issue 25, point 2).

The public names: ``onnx_surgery.__all__`` and the public functions and classes of each module of
``onnx_surgery.converters`` (the checkout's ``converters/`` folder). Each docstring is read the way
the site's mkdocstrings reads it (griffe, Google style, mkdocs.yml): a summary, an ``Args:`` entry
for every parameter a function takes, a ``Returns:`` (or ``Yields:``) section when it returns a
value, and an ``Examples:`` section. Read from the source, so no framework is imported."""

from __future__ import annotations

from pathlib import Path

import griffe  # the docs extra: mkdocstrings reads docstrings with it
import pytest

ROOT = Path(__file__).resolve().parents[1]
CONVERTERS = sorted(p.stem for p in (ROOT / "converters").glob("*.py") if not p.stem.startswith("_"))
NO_VALUE = {"None", "NoReturn", "Iterator[None]"}  # a context manager yields nothing


def _loader() -> griffe.GriffeLoader:
    loader = griffe.GriffeLoader(search_paths=[str(ROOT)], docstring_parser=griffe.Parser.google)
    loader.load("onnx_surgery")
    loader.load("converters")
    loader.resolve_aliases(implicit=False, external=False)
    return loader


LOADER = _loader()


def _core_paths() -> list[str]:
    import onnx_surgery

    found = []
    for name in onnx_surgery.__all__:
        obj = getattr(onnx_surgery, name)
        if callable(obj):  # __version__ is a string
            found.append(f"{obj.__module__}.{obj.__qualname__}")
    return found


def _converter_paths() -> list[str]:
    found = ["converters.ConversionError"]
    for stem in CONVERTERS:
        module = LOADER.modules_collection[f"converters.{stem}"]
        for name, member in module.members.items():
            if not name.startswith("_") and not member.is_alias and (member.is_function or member.is_class):
                found.append(member.path)
    return found


PATHS = _core_paths() + _converter_paths()


def _parameters(obj: griffe.Object) -> list[str]:
    """The names of the parameters a caller passes (``*args`` and ``**kwargs`` without their stars)."""
    if not obj.is_function:
        return []
    return [p.name for p in obj.parameters if p.name not in ("self", "cls")]


def problems(path: str) -> list[str]:
    """What the docstring of the object at ``path`` lacks."""
    obj = LOADER.modules_collection[path]
    if obj.is_alias:
        obj = obj.final_target
    if obj.docstring is None:
        return ["no docstring"]
    sections = {s.kind.value: s for s in obj.docstring.parse(griffe.Parser.google)}
    missing = []
    if "text" not in sections:
        missing.append("no summary")
    wanted = _parameters(obj)
    documented = {p.name.lstrip("*") for p in sections["parameters"].value} if "parameters" in sections else set()
    undocumented = [p for p in wanted if p not in documented]
    if undocumented:
        missing.append(f"Args: lacks {', '.join(undocumented)}")
    returns = obj.is_function and obj.returns is not None and str(obj.returns) not in NO_VALUE
    if returns and "returns" not in sections and "yields" not in sections:
        missing.append("no Returns:")
    if "examples" not in sections:
        missing.append("no Examples:")
    return missing


def test_the_public_names_are_found():
    assert len(_core_paths()) == 14
    for module in ("torch", "keras", "sb3", "jax"):
        assert {f"converters.{module}.export", f"converters.{module}.load_weights"} <= set(PATHS)


@pytest.mark.parametrize("path", PATHS)
def test_public_name_has_a_full_docstring(path):
    assert problems(path) == [], f"{path}: {'; '.join(problems(path))}"
