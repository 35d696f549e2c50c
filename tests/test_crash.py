"""Crash consistency: the command is killed with SIGKILL while it writes a large output, 20 times,
for an inline output and for one with external data.

Each time the destination must be absent, the complete new output (onnx.checker accepts it, and it is
byte-identical to an uninterrupted run; with external data: the model and the data file it names hold
the tensors of an uninterrupted run), or, where one was there before, the previous output untouched
(with external data: the previous model beside the data it names). Most kills land while the output
is being written (after the temp file beside it appears); a few at any moment of the run. A killed run
may leave its `.onnx-surgery-*.tmp` files and, with external data, a data file nothing names: never a
partial output, never a model beside the wrong data.

Slow (about 3 minutes at load 13, half of it in setup): each fixture writes a 100 MB output twice
uninterrupted to learn how long writing takes, then each of the 20 runs starts the command on it."""
from __future__ import annotations

import hashlib
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import re

import onnx
import pytest
from onnx import numpy_helper

import make_corpus  # noqa: E402

# POSIX only (fork and SIGKILL), as is CI

ROOT = Path(__file__).resolve().parent.parent
HIDDEN = int(os.environ.get("ONNX_SURGERY_CRASH_HIDDEN", "5000"))   # 5000 x 5000 floats: a 100 MB layer
KILLS = 20
EXEC_RUNS = 2          # of the kills, this many hit a fresh `python -m onnx_surgery` (the rest a forked entry point)


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


class _Run:
    """The command in a child process: a fresh `python -m onnx_surgery`, or a child of the fork server."""

    def __init__(self, argv, fresh: bool):
        if fresh:
            env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
            self.popen = subprocess.Popen([sys.executable, "-m", "onnx_surgery", *argv], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            self.proc = None
        else:
            self.popen = None
            self.proc = make_corpus.start_cli(argv)

    def done(self) -> bool:
        return self.popen.poll() is not None if self.popen else not self.proc.is_alive()

    def kill(self) -> None:
        (self.popen or self.proc).kill()   # SIGKILL

    def wait(self) -> int:
        if self.popen:
            return self.popen.wait()
        self.proc.join()
        return self.proc.exitcode


def _temps(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if p.name.startswith(".onnx-surgery-")]


def _pair_digest(path: Path) -> str:
    """The model (its data file's name left out: each write has its own) and the bytes of the data file it
    names. Equal to an uninterrupted run's: the same model beside the same data; a missing file raises."""
    model = onnx.load(str(path), load_external_data=False)
    files = set()
    for t in model.graph.initializer:
        for e in t.external_data:
            if e.key == "location":
                files.add(e.value)
                e.value = "-"
    h = hashlib.sha256(model.SerializeToString())
    for name in sorted(files):
        h.update(_digest(path.parent / name).encode())
    return h.hexdigest()


def _save_external(model: onnx.ModelProto, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(model, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                    location=path.name + ".data", size_threshold=1024)
    return path


@pytest.fixture(scope="module", params=["inline", "external"])
def big(request, tmp_path_factory):
    external = request.param == "external"
    d = tmp_path_factory.mktemp(f"crash-{request.param}")
    old, new = make_corpus.big_pair(HIDDEN)
    if external:   # a new model that keeps its weights outside gets an output that does too
        o, n = _save_external(old, d / "o" / "old.onnx"), _save_external(new, d / "n" / "new.onnx")
    else:
        o, n = make_corpus.save(old, d / "old.onnx"), make_corpus.save(new, d / "new.onnx")
    del old, new
    ref = d / "reference.onnx"
    # uninterrupted runs: the output every completed kill-run must equal, and how long writing takes
    totals, writes = [], []
    for _ in range(2):
        run = _Run([str(o), str(n), "-o", str(ref), "--no-verify", "-q"], fresh=False)
        start = time.monotonic()
        seen = None
        while True:
            done = run.done()
            if seen is None and _temps(d):
                seen = time.monotonic()
            if done:
                break
            time.sleep(0.0005)
        end = time.monotonic()
        assert run.wait() == 0
        totals.append(end - start)
        writes.append(end - (seen or start))
    onnx.checker.check_model(str(ref))
    data = [p for p in d.iterdir() if p.name.startswith("reference.onnx.") and p.name.endswith(".data")]
    assert len(data) == external, data   # the second run replaced the first run's data file
    return {"dir": d, "old": o, "new": n, "external": external, "size": sum(p.stat().st_size for p in [ref, *data]),
            "digest": _pair_digest(ref) if external else _digest(ref), "total": max(totals), "write": max(max(writes), 0.05)}


def _named_data(model_path: Path) -> set[str]:
    m = onnx.load(str(model_path), load_external_data=False)
    return {e.value for t in m.graph.initializer for e in t.external_data if e.key == "location"}


def onnx_surgery_save(model: onnx.ModelProto, out: Path) -> None:
    """Write `model` as the tool writes an output with external data."""
    from onnx_surgery import io as sio
    sio.save(model, out, data={t.name: numpy_helper.to_array(t) for t in model.graph.initializer}, external=True)
    assert _named_data(out), "the previous output should keep its weights in a data file"


def test_sigkill_while_writing_leaves_no_partial_output(big):
    rng = random.Random(int(os.environ.get("ONNX_SURGERY_CRASH_SEED", "6")))
    d = big["dir"]
    external = big["external"]
    digest = _pair_digest if external else _digest
    # with external data, the previous output is one this tool wrote (a data file of its own name)
    previous = make_corpus.mlp(2, 64, 2) if external else make_corpus.example_pair()[1]
    outcomes = {"absent": 0, "complete": 0, "previous": 0}
    mid_write = 0
    for i in range(KILLS):
        run = d / f"run{i}"
        run.mkdir()
        out = run / "result.onnx"
        had_previous = i % 3 == 1
        if had_previous:   # an older output at the destination: it must survive whole or be replaced whole
            if external:
                onnx_surgery_save(previous, out)
            else:
                make_corpus.save(previous, out)
            prev_digest = digest(out)
        child = _Run([str(big["old"]), str(big["new"]), "-o", str(out), "--no-verify", "-q"], fresh=i < EXEC_RUNS)
        if i % 5 == 4:   # any moment of the run
            time.sleep(rng.uniform(0, big["total"] * 1.1))
        else:            # while writing: after the temp file appears, within the measured write time
            deadline = time.monotonic() + 120
            while not _temps(run) and not child.done() and time.monotonic() < deadline:
                time.sleep(0.0005)
            time.sleep(rng.uniform(0, big["write"] * 0.8))
        writing = bool(_temps(run))
        child.kill()
        child.wait()
        present = out.exists()
        if present:
            found = digest(out)   # with external data: fails if the data the model names is missing or short
            if had_previous and found == prev_digest:
                outcomes["previous"] += 1
            else:
                assert found == big["digest"], f"kill {i}: the destination is neither absent nor the complete output"
                onnx.checker.check_model(str(out))
                outcomes["complete"] += 1
        else:
            assert not had_previous, f"kill {i}: the previous output was removed"
            outcomes["absent"] += 1
        if writing and (not present or (had_previous and found == prev_digest)):
            mid_write += 1
        named = _named_data(out) if present else set()
        leftovers = [p for p in run.iterdir() if p != out and p.name not in named]
        orphan = re.compile(r"result\.onnx\.[0-9a-f]{16}\.data")   # renamed in, or not yet removed: nothing names it
        assert all((p.name.startswith(".onnx-surgery-") and p.name.endswith(".tmp")) or (external and orphan.fullmatch(p.name))
                   for p in leftovers), leftovers
        for p in leftovers:
            p.unlink()
        if present:
            for name in named:
                (run / name).unlink()
            out.unlink()
        run.rmdir()
    print(f"{KILLS} kills survived ({'external data' if external else 'inline'}): {outcomes}, 0 mismatched pairs, "
          f"{mid_write} of them mid-write; output {big['size'] / 1e6:.0f} MB, "
          f"written in {big['write']:.2f} s of {big['total']:.2f} s")
    assert mid_write >= 2, f"too few kills landed while writing ({mid_write}); the test did not test much"
