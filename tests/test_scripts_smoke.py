"""The long-run scripts start and finish a tiny run as a user would call them (from the checkout,
with no pytest path set up): a script that no longer imports is caught here, not in a long run."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _run(*argv: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([sys.executable, *argv], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


def test_fuzz_long_runs_a_few_option_cases():
    r = _run("scripts/fuzz_long.py", "--options", "--cases", "3", "--seed", "11")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "tried 3 cases, 0 failed" in r.stdout


def test_pairing_property_run_runs_a_few_cases():
    r = _run("scripts/pairing_property_run.py", "3", "0")
    assert r.returncode == 0, r.stderr[-2000:]
