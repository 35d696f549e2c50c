"""``onnx_surgery.converters`` in a checkout: a stand-in, not installed.

The converters' code is the top-level ``converters/`` folder, beside the framework-free core.
The wheel maps the package onto that folder (``package-dir`` in pyproject.toml), so this file
is not in it; in a checkout it loads that folder's ``__init__.py`` as this package, with the
folder as its path, so the names, modules and files are the ones the wheel installs.
"""

import importlib.util
import sys
from pathlib import Path

FOLDER = Path(__file__).resolve().parents[2] / "converters"
spec = importlib.util.spec_from_file_location(
    __name__, FOLDER / "__init__.py", submodule_search_locations=[str(FOLDER)]
)
if spec is None or spec.loader is None:  # pragma: no cover - a .py path always has a loader
    raise ImportError(f"onnx_surgery.converters: cannot load {FOLDER}")
package = importlib.util.module_from_spec(spec)
# the import system hands out what sys.modules holds once this file has run: the real package
sys.modules[__name__] = package
spec.loader.exec_module(package)
