"""Measuring a command: wall time, peak RSS and exit code, and the floor it is compared with.

Shared by run.py (the scale benchmark) and gpt2_clone.py (the GPT-2 clone benchmark).
"""
from __future__ import annotations

import glob
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

TIME = "/usr/bin/time"


def run_measured(cmd: list[str], log: Path | None = None) -> dict:
    """Run a command; its wall time, peak RSS (bytes) and exit code.

    The peak RSS comes from /usr/bin/time when there is one: a child's ru_maxrss counts the
    pages it shared with this (large) process before exec, /usr/bin/time's child starts small."""
    out = open(log, "wb") if log else subprocess.DEVNULL
    rss_file = log.with_suffix(".rss") if log else None
    wrapped = [TIME, "-f", "%M", "-o", str(rss_file)] + cmd if rss_file and os.path.exists(TIME) else cmd
    start = time.perf_counter()
    proc = subprocess.Popen(wrapped, stdout=out, stderr=subprocess.STDOUT if log else subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    if log:
        out.close()
    rss = usage.ru_maxrss * (1 if sys.platform == "darwin" else 1024)
    if wrapped is not cmd:
        try:
            rss = int(rss_file.read_text().split()[-1]) * 1024
        except (OSError, ValueError, IndexError):
            pass
    return {"wall": wall, "rss": rss, "rc": proc.returncode}


def settle() -> None:
    """Write back dirty pages so that one measurement does not pay for the previous one's writes."""
    os.sync()
    time.sleep(0.2)


def remove_model(path: Path) -> None:
    # the tool names an output's data file `<out>.<16 hex>.data`; onnx's own writer `<out>.data`
    for p in (path, *path.parent.glob(glob.escape(path.name) + "*.data")):
        if p.exists():
            p.unlink()


def floor_cmd(old: Path, new: Path, out: Path, external: bool, durable: bool = False) -> list[str]:
    # run.py _floor runs floor_main there
    return ([sys.executable, str(HERE / "run.py"), "_floor", str(old), str(new), str(out)] + (["--external"] if external else [])
            + (["--fsync"] if durable else []))


