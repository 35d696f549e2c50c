"""The command, run as a user would: its own process on the shipped example models.

Most runs are forked from a server that imported the package once (helpers.forked_cli: a fresh
interpreter costs about 2 s of CPU a run); the README's examples and the exit codes of `verify`
run in a fresh `python -m onnx_surgery` (`fresh`), the entry point a user types."""
import json
import subprocess
import sys
from pathlib import Path

import onnx
import pytest

from helpers import compare_shared, forked_cli as cli

MODELS = Path(__file__).resolve().parents[1] / "models"
CARTPOLE = ["cart_position", "cart_velocity", "pole_angle", "pole_angular_velocity"]


def fresh(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "onnx_surgery", *map(str, args)], capture_output=True, text=True, cwd=cwd)


def test_readme_example(tmp_path):
    out = tmp_path / "trained.onnx"
    report = tmp_path / "report.json"
    r = fresh(MODELS / "cartpole_obs2.onnx", MODELS / "cartpole_obs4.onnx", "-o", out, "--report", report)
    assert r.returncode == 0, r.stderr
    assert "PRESERVED" in r.stdout and "2 copied, 2 new" in r.stdout
    d = json.loads(report.read_text())
    assert {lp["id"]: lp["status"] for lp in d["layers"]} == {"hidden.0": "transferred", "out": "transferred"}
    assert d["verification"]["preserved"] and d["verification"]["expected_preserved"]
    assert d["verification"]["max_abs_diff"] < 1e-5
    old = onnx.load(MODELS / "cartpole_obs2.onnx")
    assert compare_shared(old, onnx.load(out), old_units=CARTPOLE[1:3], new_units=CARTPOLE) < 1e-5


@pytest.mark.parametrize("pair", ["cartpole_hidden4 cartpole_hidden16", "cartpole_layers1 cartpole_layers2",
                                  "acrobot_actions2 acrobot_actions3", "titanic_in8 titanic_in17",
                                  "lstm_obs2_h8 lstm_obs4_h16"])
def test_shipped_pairs_preserve(pair, tmp_path):
    a, b = pair.split()
    r = cli(MODELS / f"{a}.onnx", MODELS / f"{b}.onnx", "-o", tmp_path / "o.onnx", "--quiet")
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""
    assert (tmp_path / "o.onnx").exists()


def test_mnist_only_convolutions_transfer(tmp_path):
    r = cli(MODELS / "mnist_4class.onnx", MODELS / "mnist_6class.onnx", "--dry-run", "--report", tmp_path / "r.json")
    assert r.returncode == 0, r.stderr
    d = json.loads((tmp_path / "r.json").read_text())
    status = {lp["id"]: lp["status"] for lp in d["layers"]}
    assert status == {"conv1": "transferred", "conv2": "transferred", "dense_6class": "new", "logits_6class": "new",
                      "dense": "removed", "logits": "removed"}
    assert not list(tmp_path.glob("*.onnx"))


def test_default_output_path_and_dry_run(tmp_path):
    import shutil
    for n in ("cartpole_obs2.onnx", "cartpole_obs4.onnx"):
        shutil.copy(MODELS / n, tmp_path / n)
    r = cli("cartpole_obs2.onnx", "cartpole_obs4.onnx", "--dry-run", cwd=tmp_path)
    assert r.returncode == 0 and not (tmp_path / "cartpole_obs4.surgery.onnx").exists()
    r = cli("cartpole_obs2.onnx", "cartpole_obs4.onnx", "--no-verify", cwd=tmp_path)
    assert r.returncode == 0 and (tmp_path / "cartpole_obs4.surgery.onnx").exists()
    assert "skipped" in r.stdout


def test_inspect_shows_layers_and_units():
    r = cli("inspect", MODELS / "cartpole_obs2.onnx", "--json")
    d = json.loads(r.stdout)
    assert d["inputs"][0]["units"] == ["cart_velocity", "pole_angle"]
    assert [l["id"] for l in d["layers"]] == ["hidden.0", "out"]
    text = cli("inspect", MODELS / "lstm_obs4_h16.onnx").stdout
    assert "lstm" in text and "weight [1, 64, 4]" in text


def test_annotate_then_surgery_pairs_by_the_new_ids(tmp_path):
    ann = tmp_path / "a.onnx"
    r = cli("annotate", MODELS / "acrobot_actions2.onnx", "-o", ann, "--units", "q=torque_pos,no_torque")
    assert r.returncode == 0, r.stderr
    r = cli(ann, MODELS / "acrobot_actions3.onnx", "-o", tmp_path / "o.onnx", "--report", tmp_path / "r.json")
    assert r.returncode == 0, r.stderr
    assert "PRESERVED" in r.stdout


def test_verify_command():
    r = fresh("verify", MODELS / "cartpole_obs2.onnx", MODELS / "cartpole_obs4.onnx")
    assert r.returncode == 1 and "DIFFERS" in r.stdout   # an untrained new model differs
    r = fresh("verify", MODELS / "cartpole_obs2.onnx", MODELS / "cartpole_obs2.onnx")
    assert r.returncode == 0


def test_help_and_version():
    r = cli("--help")
    assert r.returncode == 0 and "inspect MODEL" in r.stdout and "exit codes" in r.stdout
    assert cli("--version").stdout.startswith("onnx-surgery ")
    for sub in ("inspect", "annotate", "verify"):
        assert cli(sub, "--help").returncode == 0


@pytest.mark.parametrize("args,needle", [
    (["missing.onnx", "cartpole_obs4.onnx"], "no such file"),
    (["cartpole_obs2.onnx", "cartpole_obs4.onnx", "--new-units", "copy:nope"], "no output unit 'nope'"),
    (["cartpole_obs2.onnx", "cartpole_obs4.onnx", "--new-units", "bogus"], "use keep, zero, mean or copy:ID"),
    (["cartpole_obs2.onnx", "cartpole_obs4.onnx", "-o", "cartpole_obs2.onnx"], "is one of the input models"),
    (["cartpole_obs2.onnx", "cartpole_obs4.onnx", "-o", "nodir/out.onnx"], "does not exist"),
    (["annotate", "cartpole_obs2.onnx", "-o", "x.onnx", "--units", "obs=a,a"], "listed twice"),
    (["annotate", "cartpole_obs2.onnx", "-o", "x.onnx", "--units", "obs=a,b,c"], "3 ids"),
    (["annotate", "cartpole_obs2.onnx", "-o", "x.onnx", "--units", "nope=a"], "no input or output named 'nope'"),
])
def test_bad_input_is_one_line_exit_2_nothing_written(args, needle, tmp_path):
    import shutil
    for n in ("cartpole_obs2.onnx", "cartpole_obs4.onnx"):
        shutil.copy(MODELS / n, tmp_path / n)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    r = cli(*args, cwd=tmp_path)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_readme_main_command_runs_as_written(tmp_path):
    """The README's first command, minus its pip install, from the project root in a scratch copy."""
    import re
    import shlex
    import shutil
    root = Path(__file__).resolve().parents[1]
    text = (root / "README.md").read_text()
    block = re.search(r"```bash\n(pip install[^\n]*onnx-surgery [^\n]*)\n```", text).group(1)
    command = block.split("&&", 1)[1].strip()
    assert command.startswith("onnx-surgery ")
    shutil.copytree(root / "models", tmp_path / "models")
    argv = shlex.split(command)[1:]
    r = fresh(*argv, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "PRESERVED" in r.stdout and (tmp_path / argv[argv.index("-o") + 1]).exists()


def test_picture_of_the_plan(tmp_path):
    png = tmp_path / "plan.png"
    r = cli(MODELS / "cartpole_layers1.onnx", MODELS / "cartpole_layers2.onnx", "--dry-run", "--picture", png)
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from onnx_surgery import plan
    from onnx_surgery.picture import COPIED, IDENTITY, ZERO, block_map
    p = plan(MODELS / "cartpole_layers1.onnx", MODELS / "cartpole_layers2.onnx")
    grids = {lp.id: block_map(lp, p.init) for lp in p.layers}
    assert (grids["hidden.0"] == COPIED).all()
    assert (grids["hidden.1"].diagonal() == IDENTITY).all() and (grids["hidden.1"].sum() == IDENTITY * 8 + ZERO * 56)
