"""MkDocs hooks (mkdocs.yml ``hooks:``): the parts of the site that are generated, so they cannot drift.

- The landing page is README.md itself, and the results pages are the files the benchmarks and the
  experiments write (with the images they show): added to the site's files as they are on disk,
  at the same relative paths, so their own links resolve. The links README.md and docs/*.md
  write for the checkout (``docs/concepts.md``, ``../benchmarks/RESULTS.md``) become links
  between the site's pages.
- ``<!-- docs-generated: command-help -->`` in a page becomes the ``--help`` of every command,
  from the argparse parsers of ``onnx_surgery/cli.py`` (scripts/readme_outputs.py formats them).
- ``<!-- docs-generated: api-reference -->`` becomes a mkdocstrings entry for every name in
  ``onnx_surgery.__all__`` and one per converter module (API_MODULES).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import readme_outputs  # scripts/ is on sys.path while mkdocs loads a hook from it
from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parent.parent
LANDING = ("README.md", "index.md")
# the results files the site shows, each from the script that writes it (see docs/results.md)
RESULTS = ("benchmarks/RESULTS.md", "benchmarks/ZOO.md", "experiments/RESULTS.md")
IMAGE = re.compile(r"!\[[^\]]*\]\(([^)\s#]+)\)")
GENERATED = re.compile(r"^<!-- docs-generated: *(\S+) *-->$", re.M)
# The converter modules a user calls, as they are imported, and the folder their code is in
# (the build installs converters/ as onnx_surgery.converters; the reference is read from the source).
API_MODULES = ("torch", "keras", "sb3", "rllib", "jax", "torchvision_shim")


def _add(files: Files, config: Any, src_uri: str, source: Path) -> None:
    if files.get_file_from_path(src_uri) is None:
        files.append(File.generated(config, src_uri, abs_src_path=str(source)))


def on_files(files: Files, config: Any) -> Files:
    _add(files, config, LANDING[1], ROOT / LANDING[0])
    for name in RESULTS:
        path = ROOT / name
        _add(files, config, name, path)
        for image in IMAGE.findall(path.read_text()):
            if "://" not in image:
                _add(files, config, str(Path(name).parent / image), path.parent / image)
    return files


def command_help() -> str:
    """Every command's ``--help``, each under its own heading."""
    parts = []
    for prog, text in readme_outputs.command_help():
        parts.append(f"### `{prog}`\n\n```text\n{text.rstrip()}\n```\n")
    return "\n".join(parts)


def api_reference() -> str:
    """A mkdocstrings entry per public name of the core, then per converter module."""
    import onnx_surgery

    parts = ["## onnx_surgery\n"]
    named = [getattr(onnx_surgery, name) for name in onnx_surgery.__all__]
    # functions first (what a user calls), then the classes they return and raise
    for obj in sorted((o for o in named if callable(o)), key=lambda o: (isinstance(o, type), o.__name__)):
        parts.append(f"::: {obj.__module__}.{obj.__qualname__}\n")
    parts.append("## onnx_surgery.converters\n\n::: converters.ConversionError\n")
    for module in API_MODULES:
        parts.append(
            f"## onnx_surgery.converters.{module}\n\n::: converters.{module}\n"
            '    options:\n      show_root_heading: false\n      filters: ["!^_", "!^ConversionError$"]\n'
        )
    return "\n".join(parts)


GENERATORS = {"command-help": command_help, "api-reference": api_reference}


def site_links(markdown: str, src_uri: str) -> str:
    """Links written for the checkout (as GitHub shows it) made links between the site's pages."""
    if src_uri == LANDING[1]:
        return markdown.replace("](docs/", "](")
    markdown = markdown.replace(f"](../{LANDING[0]}", f"]({LANDING[1]}")
    for name in RESULTS:
        markdown = markdown.replace(f"](../{name}", f"]({name}")
    return markdown


def on_page_markdown(markdown: str, page: Any, config: Any, files: Files) -> str:
    markdown = site_links(markdown, page.file.src_uri)
    return GENERATED.sub(lambda m: GENERATORS[m.group(1)](), markdown)
