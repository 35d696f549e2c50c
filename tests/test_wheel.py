"""The package as a user installs it (issue 25, point 1): `python -m build` makes the sdist and,
from it, the wheel; the wheel holds `onnx_surgery/` (with `onnx_surgery/converters/` mapped from
the top-level `converters/` folder) and nothing else at the top; installed into a fresh venv
outside the checkout, the command and a converter run from a folder outside it. Also the import
names in the checkout: `onnx_surgery.converters` is the folder, the old `converters` is refused.

The venv reads the running environment's site-packages (torch is not reinstalled) but gets its
own copy of onnx-surgery, and the test asserts that the copy, not the checkout, is what ran."""
from __future__ import annotations

import email
import json
import os
import shutil
import site
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STAND_IN = "onnx_surgery/converters/__init__.py"   # the checkout's stand-in for the mapping
# what the build reads; setuptools adds PKG-INFO, setup.cfg and the egg-info
SDIST_TOP = {"PKG-INFO", "setup.cfg", "onnx_surgery.egg-info", "pyproject.toml", "README.md", "MANIFEST.in",
             "onnx_surgery", "converters"}
CORE_DEPENDENCIES = {"onnx", "numpy", "onnxruntime"}


def clean_env() -> dict[str, str]:
    """The environment without the suite's PYTHONPATH, which would put the checkout first."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}


def run(cmd: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(cmd, cwd=cwd, env=clean_env(), capture_output=True, text=True, timeout=timeout, check=False)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    return r


def checkout_files() -> list[str]:
    """The checkout's files as a fresh clone would have them (tracked, and new ones not ignored)."""
    r = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                       capture_output=True, text=True, check=True)
    return sorted(f for f in r.stdout.split("\0") if f and (ROOT / f).is_file())


@pytest.fixture(scope="module")
def dist(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The sdist and the wheel built from it, from a copy of the checkout (the build writes an
    egg-info into the tree it builds; the checkout stays untouched)."""
    tree = tmp_path_factory.mktemp("tree")
    for rel in checkout_files():
        if rel.startswith("experiments/results/"):
            continue   # 11 MB of data the build does not read (the experiments' code is copied)
        (tree / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, tree / rel)
    out = tmp_path_factory.mktemp("dist")
    # no isolation: the build backend is the environment's setuptools (nothing downloads)
    run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(out), str(tree)], cwd=tree)
    (sdist,), (wheel,) = sorted(out.glob("*.tar.gz")), sorted(out.glob("*.whl"))
    return {"sdist": sdist, "wheel": wheel, "tree": tree}


def test_the_wheel_holds_the_package_and_nothing_else(dist: dict[str, Path]) -> None:
    with zipfile.ZipFile(dist["wheel"]) as whl:
        names = set(whl.namelist())
        converters_init = whl.read("onnx_surgery/converters/__init__.py")
        info = next(n for n in names if n.endswith(".dist-info/METADATA"))
        metadata = email.message_from_bytes(whl.read(info))
        entry_points = whl.read(info.replace("METADATA", "entry_points.txt")).decode()
    top = {n.split("/")[0] for n in names}
    assert top == {"onnx_surgery", info.split("/")[0]}, top   # no converters, experiments, benchmarks, tests
    assert "onnx_surgery/py.typed" in names
    # every module of the checkout, under its installed name: the package list in pyproject is complete
    files = checkout_files()
    expected = {f for f in files if f.startswith("onnx_surgery/") and f.endswith(".py") and f != STAND_IN}
    expected |= {"onnx_surgery/" + f for f in files if f.startswith("converters/") and f.endswith(".py")}
    assert {n for n in names if n.endswith(".py")} == expected
    assert converters_init == (ROOT / "converters" / "__init__.py").read_bytes()   # the folder's, not the stand-in
    assert "onnx-surgery = onnx_surgery.cli:main" in entry_points
    plain = {r.split(";")[0].split(">")[0].split("=")[0].strip() for r in metadata.get_all("Requires-Dist")
             if "extra ==" not in r}
    assert plain == CORE_DEPENDENCIES


def test_the_sdist_holds_what_the_build_reads(dist: dict[str, Path]) -> None:
    with tarfile.open(dist["sdist"]) as sdist:
        names = [m.name.split("/", 1)[1] for m in sdist.getmembers() if "/" in m.name]
    assert {n.split("/")[0] for n in names} == SDIST_TOP
    assert "converters/torch.py" in names and "onnx_surgery/py.typed" in names
    # the wheel above was built from this sdist (`python -m build`'s default), so it holds enough


# what runs in the venv: the installed copy, a small torch surgery, its weights back in torch
CONVERTER_SCRIPT = """
import importlib.util, json
import torch
import onnx_surgery
from onnx_surgery.converters import torch as ot

class Net(torch.nn.Module):
    def __init__(self, n_obs, hidden):
        super().__init__()
        self.fc1 = torch.nn.Linear(n_obs, hidden)
        self.q = torch.nn.Linear(hidden, 2)

    def forward(self, obs):
        return self.q(torch.relu(self.fc1(obs)))

torch.manual_seed(0)
old, new = Net(2, 4), Net(3, 8)
ot.export(old, torch.zeros(1, 2), "old.onnx", output_names=["q"], units={"obs": ["a", "b"]}, dynamo=False)
ot.export(new, torch.zeros(1, 3), "new.onnx", output_names=["q"], units={"obs": ["a", "b", "c"]}, dynamo=False)
result = onnx_surgery.surgery("old.onnx", "new.onnx")
loaded = ot.load_weights(new, result)
x = torch.randn(16, 2)
with torch.no_grad():
    diff = (new(torch.cat([x, torch.zeros(16, 1)], 1)) - old(x)).abs().max().item()
old_name = importlib.util.find_spec("converters")
print(json.dumps({"core": onnx_surgery.__file__, "converter": ot.__file__, "loaded": loaded, "diff": diff,
                  "old_name": old_name and old_name.origin}))
"""


def test_the_wheel_runs_from_a_fresh_venv_outside_the_checkout(dist: dict[str, Path], tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp_path)
    python = venv / "bin" / "python"
    # torch, the core's dependencies and pip come from this interpreter's site-packages, listed in a
    # .pth after the venv's own (not --system-site-packages: from a venv that is the base
    # interpreter's, without torch); the .pth files in them, such as an editable install's
    # import hook, are not run
    purelib = run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp_path)
    (Path(purelib.stdout.strip()) / "shared_env.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    # --ignore-installed: the shared environment's own onnx-surgery (an editable checkout) stays
    # where it is and this copy goes into the venv; --no-index: nothing downloads
    run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--ignore-installed",
         "--disable-pip-version-check", str(dist["wheel"])], cwd=tmp_path)
    work = tmp_path / "work"
    work.mkdir()
    for name in ("cartpole_obs2.onnx", "cartpole_obs4.onnx"):
        shutil.copy2(ROOT / "models" / name, work / name)

    r = run([str(venv / "bin" / "onnx-surgery"), "cartpole_obs2.onnx", "cartpole_obs4.onnx", "-o", "out.onnx"],
            cwd=work)
    assert "PRESERVED" in r.stdout and (work / "out.onnx").stat().st_size > 0

    # -I: neither the environment's PYTHON* variables nor the script's folder on sys.path
    (work / "convert.py").write_text(CONVERTER_SCRIPT)
    r = run([str(python), "-I", "convert.py"], cwd=work)
    found = json.loads(r.stdout.strip().splitlines()[-1])
    for key in ("core", "converter"):
        path = Path(found[key]).resolve()
        assert path.is_relative_to(venv.resolve()) and not path.is_relative_to(ROOT), (key, path)
    assert found["converter"].endswith("onnx_surgery/converters/torch.py")
    assert set(found["loaded"]) == {"fc1.weight", "fc1.bias", "q.weight", "q.bias"}
    assert found["diff"] < 1e-5
    # no top-level converters was installed (one elsewhere in the shared site is not the wheel's)
    assert found["old_name"] is None or not Path(found["old_name"]).resolve().is_relative_to(venv.resolve())


# -- the import names in the checkout ------------------------------------------------------------

def test_the_checkout_imports_the_converters_folder_under_the_new_name() -> None:
    import onnx_surgery.converters as converters
    from onnx_surgery.converters import sb3

    assert Path(converters.__file__) == ROOT / "converters" / "__init__.py"
    assert converters.__path__ == [str(ROOT / "converters")]
    assert sb3.ConversionError is converters.ConversionError


def test_the_core_does_not_import_the_converters() -> None:
    code = "import sys, onnx_surgery; assert 'onnx_surgery.converters' not in sys.modules, 'imported'"
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ})


def test_the_old_name_says_the_new_one() -> None:
    r = subprocess.run([sys.executable, "-c", "import converters.torch"], cwd=ROOT, env={**os.environ},
                       capture_output=True, text=True, check=False)
    assert r.returncode == 1
    assert ("ImportError: the converters are imported as onnx_surgery.converters, not converters: "
            "`from onnx_surgery.converters import torch as ct`") in r.stderr
