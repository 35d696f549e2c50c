"""The scale benchmark's --smoke mode: tiny models through every measurement, under a minute."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_benchmark_smoke(tmp_path):
    out = tmp_path / "RESULTS.md"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "run.py"), "--smoke", "--work", str(tmp_path),
                           "--out", str(out)], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    text = out.read_text()
    for heading in ("## Goals", "## The three pairs", "## Verification", "## Scaling", "## Loading: onnx_ir against protobuf"):
        assert heading in text
    data = json.loads((tmp_path / "RESULTS.json").read_text())
    assert {p["name"] for p in data["pairs"]} == {"five", "cnn", "ext"}
    for p in data["pairs"]:
        assert p["surgery"]["wall"] > 0 and p["floor"]["rss"] > 0
        assert p["timings"]["plan"] < 5
    assert data["pairs"][0]["verify"]["preserved"]
    assert {"session", "run", "compare"} <= set(data["pairs"][0]["verify"]["steps"])
    assert len(data["scaling"]) >= 3
    assert (tmp_path / "scaling.png").stat().st_size > 1000
