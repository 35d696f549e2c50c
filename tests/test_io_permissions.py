"""Outputs get the permissions any tool's output gets, 0666 less the umask, though they are written
under a temporary name and renamed into place (issue 26, item 4)."""
from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import onnx
import pytest
from onnx import numpy_helper

from onnx_surgery import io as sio

MODELS = Path(__file__).resolve().parents[1] / "models"


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize("umask", [0o022, 0o027], ids=["umask022", "umask027"])
def test_model_and_report_modes_follow_the_umask(tmp_path: Path, umask: int) -> None:
    out, report = tmp_path / "trained.onnx", tmp_path / "report.json"
    r = subprocess.run([sys.executable, "-m", "onnx_surgery", MODELS / "cartpole_obs2.onnx", MODELS / "cartpole_obs4.onnx",
                        "-o", out, "--report", report, "--quiet"], capture_output=True, text=True, umask=umask, check=False)
    assert r.returncode == 0, r.stderr
    assert json.loads(report.read_text())["verification"]["preserved"]
    assert mode(out) == 0o666 & ~umask, oct(mode(out))
    assert mode(report) == 0o666 & ~umask, oct(mode(report))
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".onnx-surgery-")]


def test_streamed_model_and_its_external_data_follow_the_umask(tmp_path: Path) -> None:
    model = onnx.load(MODELS / "cartpole_obs4.onnx")
    old = os.umask(0o002)
    try:
        out = sio.save(model, tmp_path / "m.onnx", data={t.name: numpy_helper.to_array(t) for t in model.graph.initializer},
                       external=True)
        sio.atomic_write_text(tmp_path / "r.json", "{}\n")
    finally:
        os.umask(old)
    data = [p for p in tmp_path.iterdir() if p.name.endswith(".data")]
    assert len(data) == 1, list(tmp_path.iterdir())
    for path in (out, data[0], tmp_path / "r.json"):
        assert mode(path) == 0o664, (path.name, oct(mode(path)))
