"""scripts/check_structure.py catches each kind of violation on small synthetic trees, passes a
clean one, and finds none in the repository itself: no import circle, no core import that climbs
the layer order, no private name imported across modules, no oversize core file, class or function.
(The core's total line budget is the lead's call; it is reported, not asserted here. Its ceiling, the
ratchet of issue 20 point 9 on the way to the budget, is asserted.)"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "check_structure.py"


def load_checker() -> ModuleType:
    spec = importlib.util.spec_from_file_location("check_structure", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module   # its dataclasses look their module up there (not a path edit)
    spec.loader.exec_module(module)
    return module


CS = load_checker()

CLEAN = {
    "onnx_surgery/__init__.py": "",
    "onnx_surgery/errors.py": "class SurgeryError(Exception):\n    pass\n",
    "onnx_surgery/contract.py": "LAYER_ID = 'onnx_surgery.layer_id'\n",
    "onnx_surgery/graph.py": "from .errors import SurgeryError\nfrom . import contract\n",
    "onnx_surgery/io/__init__.py": "from .wire import read\n",
    "onnx_surgery/io/wire.py": "def read():\n    from ..errors import SurgeryError\n    return SurgeryError\n",
    "onnx_surgery/cli.py": "import onnx_surgery.graph\nfrom .io import wire\n\ndef main():\n    from . import api\n",
    "onnx_surgery/api.py": "from .graph import SurgeryError\n",
    "converters/__init__.py": "",
    "converters/_common.py": "def _helper():\n    pass\n\ndef helper():\n    pass\n",
    # a package's own private module, read by its siblings: allowed
    "converters/torch.py": "import torch\nfrom . import _common as C\nfrom onnx_surgery.contract import LAYER_ID\n",
    "converters/keras.py": "from ._common import helper\nfrom . import torch as ct\n",
    "benchmarks/run.py": "import measure\nimport models\n",
    "benchmarks/measure.py": "import os\n",
    "benchmarks/models.py": "from onnx_surgery.contract import LAYER_ID\n",
    "tests/helpers.py": "import onnx_surgery\n",
    "tests/hostile/make_corpus.py": "import helpers\n",
    "tests/test_x.py": "from helpers import *\nimport make_corpus\n",
}


def write_tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def findings(root: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    rc = CS.main(["--root", str(root)])
    return rc, capsys.readouterr().out


def test_a_clean_tree_passes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out = findings(write_tree(tmp_path, CLEAN), capsys)
    assert rc == 0, out
    assert "found 0 circle, 0 climb, 0 private, 0 size" in out


@pytest.mark.parametrize("extra, expected", [
    # module level one way, in a function the other: a lazy import does not hide a circle
    ({"converters/a.py": "from . import b\n", "converters/b.py": "def f():\n    from . import a\n"},
     "circle: {converters.a, converters.b}"),
    ({"experiments/__init__.py": "", "experiments/cli.py": "from .report import write\n",
      "experiments/report.py": "from .study import s\n", "experiments/study.py": "def f():\n    from . import cli\n"},
     "circle: {experiments.cli, experiments.report, experiments.study}"),
    # scripts import their siblings by bare name
    ({"benchmarks/measure.py": "def f():\n    import run\n"}, "circle: {benchmarks/measure, benchmarks/run}"),
])
def test_circles_are_caught(tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: dict, expected: str) -> None:
    rc, out = findings(write_tree(tmp_path, {**CLEAN, **extra}), capsys)
    assert rc == 1 and expected in out, out


def test_a_core_import_that_climbs_is_caught(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    extra = {"onnx_surgery/graph.py": "from .errors import SurgeryError\n\ndef f():\n    from .cli import main\n"}
    rc, out = findings(write_tree(tmp_path, {**CLEAN, **extra}), capsys)
    assert rc == 1, out
    assert "climb: onnx_surgery/graph.py:4: onnx_surgery.graph (layer 1) imports onnx_surgery.cli" in out


def test_a_core_module_outside_the_layer_order_is_caught(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out = findings(write_tree(tmp_path, {**CLEAN, "onnx_surgery/misc.py": ""}), capsys)
    assert rc == 1 and "onnx_surgery.misc is not placed in the layer order" in out, out


@pytest.mark.parametrize("extra, expected", [
    ({"converters/keras.py": "from ._common import _helper\n"}, "imports _helper from converters._common"),
    ({"converters/keras.py": "from . import _common as C\nC._helper()\n"}, "reads _helper of converters._common"),
    ({"tests/test_x.py": "import onnx_surgery.graph as g\ng._hidden\n"}, "reads _hidden of onnx_surgery.graph"),
    ({"tests/test_x.py": "from converters import _common\n"}, "imports the private module converters._common"),
])
def test_private_names_across_modules_are_caught(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                 extra: dict, expected: str) -> None:
    rc, out = findings(write_tree(tmp_path, {**CLEAN, **extra}), capsys)
    assert rc == 1 and expected in out, out


def test_the_installed_name_of_a_mapped_folder_counts_as_the_folder(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    # onnx_surgery.converters.x is converters/x.py (pyproject's package-dir); the checkout's
    # stand-in for the mapping is not a core module
    extra = {"onnx_surgery/converters/__init__.py": "import importlib.util\n",
             "tests/test_x.py": "from onnx_surgery.converters import _common\n",
             "converters/a.py": "import onnx_surgery.converters.b\n",
             "converters/b.py": "def f():\n    from onnx_surgery.converters import a\n"}
    rc, out = findings(write_tree(tmp_path, {**CLEAN, **extra}), capsys)
    assert rc == 1, out
    assert "imports the private module converters._common" in out
    assert "circle: {converters.a, converters.b}" in out
    assert "onnx_surgery.converters" not in out


def test_sizes_in_the_core_are_caught(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    body = "".join(f"    x{i} = {i}\n" for i in range(85))
    big_class = "class Big:\n" + "".join(f"    a{i} = {i}\n" for i in range(260))
    extra = {"onnx_surgery/api.py": f"def long():\n{body}\n\n{big_class}" + "\n" * 300,
             # outside the core sizes are not checked
             "converters/keras.py": "\n" * 700}
    rc, out = findings(write_tree(tmp_path, {**CLEAN, **extra}), capsys)
    assert rc == 1, out
    assert "size: onnx_surgery/api.py: " in out and "lines (at most 600)" in out
    assert "function long is 86 lines (at most 80)" in out
    assert "class Big is 261 lines (at most 250)" in out
    assert "converters/keras.py" not in out


def test_the_core_budget_is_caught(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(CS, "CORE_LINE_BUDGET", 3)
    rc, out = findings(write_tree(tmp_path, CLEAN), capsys)
    assert rc == 1 and "size: onnx_surgery/: " in out and "lines in all (at most 3)" in out, out


def test_the_core_ceiling_is_caught(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(CS, "CORE_LINE_CEILING", 3)
    rc, out = findings(write_tree(tmp_path, CLEAN), capsys)
    assert rc == 1 and "size: onnx_surgery/: " in out and "above the ceiling 3" in out, out


REPO = SCRIPT.parents[1]


@pytest.fixture(scope="module")
def real_tree() -> object:
    return CS.check(REPO)


@pytest.mark.parametrize("kind", ["circle", "climb", "private"])
def test_the_repository_has_no_violation_of(real_tree: object, kind: str) -> None:
    found = real_tree.kinds()[kind]
    assert not found, "\n".join(found)


def test_the_repository_has_no_oversize_core_file_class_or_function(real_tree: object) -> None:
    budget = f"{CS.CORE}/: "   # the total against CORE_LINE_BUDGET: the lead decides it
    found = [line for line in real_tree.sizes if not line.startswith(budget)]
    assert not found, "\n".join(found)


def test_the_core_is_no_larger_than_its_ceiling(real_tree: object) -> None:
    """The ratchet: the core's code lines stay at most CORE_LINE_CEILING, which lies between the
    issue's goal (CORE_LINE_BUDGET) and the core as it was, and moves up only for a named feature."""
    assert CS.CORE_LINE_BUDGET <= CS.CORE_LINE_CEILING
    assert real_tree.core_lines <= CS.CORE_LINE_CEILING, (
        f"the core has {real_tree.core_lines} code lines, above its ceiling {CS.CORE_LINE_CEILING}: "
        "take lines out, or raise the ceiling in a commit that names the feature needing them"
    )
