"""The zoo sweep's smoke run (scripts/zoo.py --smoke): a reduced ResNet-18, MobileNetV3-small, a timm
ResNet and a one-layer GPT-2, each in its child process. Every row has an export status, a verdict and
the sweep's own comparison, and no row says PRESERVED where that comparison differs.

Slow (about 90 s of CPU): scripts/zoo.py exports four real-size models and runs its surgeries in
child processes; the sweep runs once, on one worker (tests/conftest.py's ONE_WORKER)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from onnx_surgery.converters.torchvision_shim import import_torchvision

ROOT = Path(__file__).resolve().parents[1]

import_torchvision()   # the zoo extra is part of `all`: .ci/run installs it


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("zoo")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    # the legacy exporter first: several times faster than dynamo on the vision models; GPT-2 falls back to dynamo
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "zoo.py"), "--smoke", "--exporter", "legacy",
                           "--timeout", "600", "--out", str(out)], capture_output=True, text=True, env=env,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "ZOO.md").read_text().startswith("# The zoo sweep")
    return json.loads((out / "zoo.json").read_text())


def test_every_model_ran_every_surgery(sweep: dict) -> None:
    models = {(r["zoo"], r["model"]) for r in sweep["results"]}
    assert {("torchvision", "resnet18"), ("torchvision", "mobilenet_v3_small"), ("timm", "resnet18"),
            ("hf", "gpt2")} <= models
    for r in sweep["results"]:
        assert r["status"] == "ran", r
        assert r["peak_rss_mb"] > 0
        assert len(r["rows"]) >= 2, r
        for row in r["rows"]:
            assert row["export"] == "ok", row
            assert row["verdict"], row
            assert "max_abs_diff" in row["own"], row


def test_no_preserved_verdict_where_the_own_comparison_differs(sweep: dict) -> None:
    for r in sweep["results"]:
        for row in r["rows"]:
            if row.get("verdict") == "PRESERVED":
                assert row["own"]["agrees"], (r["model"], row)
            assert not row["outcome"].startswith("SILENT WRONG"), (r["model"], row)


def test_the_smoke_models_are_preserved(sweep: dict) -> None:
    """Each smoke surgery is one the tool is known to do exactly (issue 21): a change here is a regression."""
    for r in sweep["results"]:
        for row in r["rows"]:
            assert row["outcome"] == "preserved", (r["model"], row)
