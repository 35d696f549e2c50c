"""The scale benchmark's --smoke mode: tiny models through every measurement.

Slow (about 40 s of CPU): it runs benchmarks/run.py, which runs the command
a few times on each pair, measures memory, scaling and two loaders and draws a plot. It reads no
clock: how long planning takes is the benchmark's to report (RESULTS.md, "Goals"), not a test's
to fail on a loaded machine; the test checks what the code records."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_benchmark_smoke(tmp_path):
    out = tmp_path / "RESULTS.md"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "run.py"), "--smoke", "--work", str(tmp_path),
                           "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    text = out.read_text()
    for heading in ("## Goals", "## The three pairs", "## Verification", "## Scaling", "## Loading: onnx_ir against protobuf"):
        assert heading in text
    data = json.loads((tmp_path / "RESULTS.json").read_text())
    assert {p["name"] for p in data["pairs"]} == {"five", "cnn", "ext"}
    for p in data["pairs"]:
        assert p["surgery"]["wall"] > 0 and p["floor"]["rss"] > 0
        # planning is a recorded step of the surgery, inside its wall time (no bound on the clock)
        assert {"load", "plan", "apply"} <= set(p["timings"]) and 0 <= p["timings"]["plan"] <= p["surgery"]["wall"]
    assert data["pairs"][0]["verify"]["preserved"]
    assert {"session", "run", "compare"} <= set(data["pairs"][0]["verify"]["steps"])
    assert len(data["scaling"]) >= 3
    assert (tmp_path / "scaling.png").stat().st_size > 1000


def test_chain_verify_smoke(tmp_path):
    """benchmarks/chain_verify.py --smoke: the external-data pair (256 wide) whole, chained, through the
    verify command and under a data limit; the same figures every way, and a section run.py keeps."""
    out = tmp_path / "RESULTS.md"
    out.write_text("# earlier report\n")
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "chain_verify.py"), "--smoke", "--work",
                           str(tmp_path), "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    data = json.loads((tmp_path / "chain_verify.json").read_text())
    whole, chained = data["whole"], data["chained"]
    assert whole["rc"] == chained["rc"] == data["verify"]["rc"] == data["limited"]["rc"] == 0
    assert whole["verification"]["memory"] is None
    assert chained["verification"]["memory"]["new"]["blocks"] >= 2
    assert chained["outputs"] == whole["outputs"] == data["verify"]["outputs"] and chained["verification"]["preserved"]
    text = out.read_text()
    assert text.startswith("# earlier report") and "## Verification in bounded memory" in text
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import chain_verify
    assert chain_verify.kept_section(text) in chain_verify.merge("# rewritten\n", chain_verify.kept_section(text))
