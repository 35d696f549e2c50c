#!/usr/bin/env python
"""A long fuzzing run of onnx-surgery: the mutations of tests/test_fuzz.py, drawn from a seeded RNG.

Cases run in forked children, --batch of them per child (so that a crash or a hang in native code is
counted, not fatal; the cases of a batch that died are run again one per child to find the culprit):
the API steps (load, plan, surgery without verification, save) as in the tests, or with --cli the
whole command with onnxruntime verification (`onnx-surgery OLD NEW -o OUT`), where the exit code must
be 0, 2 or 3 with a one-line message, never 70 ('internal error'), a signal or a hang.

    python scripts/fuzz_long.py --minutes 30            # prints cases tried and failed
    python scripts/fuzz_long.py --cases 5000 --cli --keep /tmp/fuzz-failures
    python scripts/fuzz_long.py --options --cases 50000   # drawn options, attention pairs

Failures are grouped by exception and place; --keep copies each failing case's folder (old.onnx,
new.onnx, what.txt) for reproduction:  onnx-surgery DIR/old.onnx DIR/new.onnx -o /tmp/x.onnx --debug
"""
from __future__ import annotations

import argparse
import json
import os
import random
import select
import shutil
import signal
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "tests" / "hostile"))  # the corpus builders the fuzz cases reuse
sys.path.insert(0, str(ROOT))

import test_fuzz as fz  # noqa: E402
import fuzz_options as fo  # noqa: E402
from onnx_surgery import cli  # noqa: E402
# every module now, in the parent: the children then run the code as it was when the run started,
# whatever is edited meanwhile (the package imports its modules lazily)
import onnx_surgery  # noqa: E402
for _name in sorted(p.stem for p in (ROOT / "onnx_surgery").glob("*.py") if p.stem != "__main__"):
    __import__(f"onnx_surgery.{_name}")


def _place(tb) -> str:
    """The innermost frame inside onnx_surgery (else the innermost)."""
    frames = traceback.extract_tb(tb)
    ours = [f for f in frames if "onnx_surgery" in f.filename]
    f = (ours or frames or [None])[-1]
    return f"{Path(f.filename).name}:{f.lineno} {f.name}" if f else "?"


def _child_api(rng_seed: int, base: Path, w) -> None:
    c = fz.RandomChooser(random.Random(rng_seed))
    folder = Path(tempfile.mkdtemp(prefix="case-", dir=base))
    old, new, what = fz.make_case(c, folder)
    (folder / "what.txt").write_text("\n".join(what) + "\n")
    report = {"folder": str(folder), "what": what}
    try:
        fz.LAST_ERROR[0] = ""
        report["reached"] = fz.run_case(old, new, folder, seconds=fz.CASE_SECONDS)
        report["ok"] = True
        report["refused"] = fz.LAST_ERROR[0]
    except BaseException as exc:  # noqa: BLE001 - everything but SurgeryError is a finding
        report.update(ok=False, error=f"{type(exc).__name__}: {str(exc)[:300]}", place=_place(exc.__traceback__),
                      kind=type(exc).__name__)
    os.write(w, json.dumps(report).encode() + b"\n")


def _child_options(rng_seed: int, base: Path, w) -> None:
    c = fz.RandomChooser(random.Random(rng_seed))
    folder = Path(tempfile.mkdtemp(prefix="case-", dir=base))
    report: dict = {"folder": str(folder), "what": []}
    try:
        with fz.guarded(folder, fz.CASE_SECONDS) as guard:
            happened, what = fo.run_options_case(c, folder, fz.SEED_BYTES)
        report.update(reached=happened, what=what, ok=not guard.bad)
        if happened.startswith("refused"):
            report["refused"] = happened
        if guard.bad:
            report.update(kind="Escape", error=f"wrote outside: {guard.bad[:3]}", place="escape")
    except BaseException as exc:  # noqa: BLE001 - everything but SurgeryError is a finding
        report.update(ok=False, error=f"{type(exc).__name__}: {str(exc)[:300]}", place=_place(exc.__traceback__),
                      kind=type(exc).__name__)
    os.write(w, json.dumps(report).encode() + b"\n")


def _child_cli(rng_seed: int, base: Path, w) -> None:
    c = fz.RandomChooser(random.Random(rng_seed))
    folder = Path(tempfile.mkdtemp(prefix="case-", dir=base))
    old, new, what = fz.make_case(c, folder)
    (folder / "what.txt").write_text("\n".join(what) + "\n")
    (folder / "out").mkdir()
    # the command's stdout and stderr at the file-descriptor level: native code (onnxruntime) writes there too
    err_path = base / f"stderr-{os.getpid()}.txt"
    err_fd = os.open(err_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    null_fd = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null_fd, 1)
    os.dup2(err_fd, 2)
    sys.stdout = open(1, "w", closefd=False)
    sys.stderr = open(2, "w", closefd=False)
    argv = [str(old), str(new), "-o", str(folder / "out" / "result.onnx"), "--samples", "4"]
    with fz.guarded(folder, fz.CASE_SECONDS) as guard:
        try:
            code = cli.main(argv)
        except SystemExit as exc:
            code = exc.code
        except BaseException as exc:  # noqa: BLE001
            code = f"{type(exc).__name__} escaped main()"
        bad = list(guard.bad)
    sys.stdout.flush()
    sys.stderr.flush()
    os.close(err_fd)
    os.close(null_fd)
    text = err_path.read_text(errors="replace").strip()
    err_path.unlink()
    report = {"folder": str(folder), "what": what, "reached": f"exit {code}"}
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if code == 2 and lines:
        report["refused"] = lines[-1].replace("onnx-surgery: error: ", "")
    if code not in (0, 2, 3):
        report.update(ok=False, kind=f"exit {code}", error=text[:300],
                      place=text.split(":")[2].strip()[:60] if text.count(":") > 2 else text[:60])
    elif (code != 0 and len(lines) != 1) or (code == 0 and lines):
        report.update(ok=False, kind="message", error=f"stderr is not one line: {text[:300]!r}", place="message")
    elif bad:
        report.update(ok=False, kind="Escape", error=f"wrote outside: {bad[:3]}", place="escape")
    else:
        report["ok"] = True
    os.write(w, json.dumps(report).encode() + b"\n")


CHILDREN = {"api": _child_api, "options": _child_options, "cli": _child_cli}


def run_batch(seeds: list[int], base: Path, mode: str, timeout: float) -> list[dict]:
    """The cases of `seeds` in one forked child, one report line each; if the child dies or stops
    answering (`timeout` seconds without a report), the cases it did not report run one per child."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        try:
            for seed in seeds:
                CHILDREN[mode](seed, base, w)
        finally:
            os._exit(0)
    os.close(w)
    reports: list[dict] = []
    buf = b""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            os.kill(pid, signal.SIGKILL)
            break
        ready, _, _ = select.select([r], [], [], left)
        if ready:
            chunk = os.read(r, 1 << 16)
            if not chunk:
                break
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                reports.append(json.loads(line))
                deadline = time.monotonic() + timeout
    os.close(r)
    os.waitpid(pid, 0)
    for seed in seeds[len(reports):]:
        reports.append(run_one(seed, base, mode, timeout))
    return reports


def run_one(rng_seed: int, base: Path, mode: str, timeout: float) -> dict:
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        try:
            CHILDREN[mode](rng_seed, base, w)
        finally:
            os._exit(0)
    os.close(w)
    data = b""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            os.close(r)
            return {"ok": False, "kind": "Hang", "error": f"no answer after {timeout} s", "place": "hang", "what": []}
        ready, _, _ = select.select([r], [], [], left)
        if ready:
            chunk = os.read(r, 1 << 16)
            if not chunk:
                break
            data += chunk
    os.close(r)
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        return {"ok": False, "kind": f"signal {os.WTERMSIG(status)}", "error": "the process died", "place": "crash", "what": []}
    try:
        return json.loads(data)
    except ValueError:
        return {"ok": False, "kind": "no report", "error": data[-300:].decode(errors="replace"), "place": "?", "what": []}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0, help="stop after this long (default 10)")
    p.add_argument("--cases", type=int, default=None, help="stop after this many cases")
    p.add_argument("--seed", type=int, default=0, help="first RNG seed (case k uses seed + k)")
    p.add_argument("--cli", action="store_true", help="run the whole command, with onnxruntime verification")
    p.add_argument("--options", action="store_true",
                   help="draw the options too (pairs, renames, init levers, noise, samples, tolerances; valid and out "
                        "of range) on the seeds and on attention pairs, through surgery() with verification "
                        "(tests/fuzz_options.py)")
    p.add_argument("--keep", metavar="DIR", help="copy failing cases here")
    p.add_argument("--why", action="store_true", help="also print the commonest refusals (SurgeryError messages)")
    p.add_argument("--timeout", type=float, default=fz.CASE_SECONDS + 10, help="seconds before a case is a hang")
    p.add_argument("--batch", type=int, default=50, help="cases per forked child (default 50; 1: a child per case)")
    args = p.parse_args(argv)
    mode = "cli" if args.cli else "options" if args.options else "api"
    if mode == "options":
        fo.attention_pairs()   # exported once, here: the forked children inherit them
    stop = time.monotonic() + args.minutes * 60
    tried = failed = 0
    reached: dict[str, int] = {}
    groups: dict[tuple, list] = {}
    refusals: dict[str, int] = {}
    keep = Path(args.keep).absolute() if args.keep else None
    with tempfile.TemporaryDirectory(prefix="onnx-surgery-fuzz-") as tmp:
        base = Path(tmp)
        (base / "cwd").mkdir()
        os.chdir(base / "cwd")   # the guard reports new files in the working folder: one nothing else writes to
        k = 0
        pending: list[tuple[int, dict]] = []
        while True:
            if not pending:
                if time.monotonic() >= stop or (args.cases is not None and tried >= args.cases):
                    break
                n = args.batch if args.cases is None else max(1, min(args.batch, args.cases - tried))
                seeds = [args.seed + k + i for i in range(n)]
                k += n
                pending = list(zip(seeds, run_batch(seeds, base, mode, args.timeout)))
            seed, rep = pending.pop(0)
            tried += 1
            reached[rep.get("reached", "-")] = reached.get(rep.get("reached", "-"), 0) + 1
            if rep.get("refused"):
                import re
                why = re.sub(r"^\S+: ", "", re.sub(r"'[^']*'|\d+", "_", rep["refused"]))[:70]
                refusals[why] = refusals.get(why, 0) + 1
            if not rep.get("ok"):
                failed += 1
                key = (rep.get("kind"), rep.get("place"))
                groups.setdefault(key, []).append((seed, rep))
                if keep is not None and rep.get("folder") and len(groups[key]) <= 3:
                    dst = keep / f"seed-{seed}"
                    shutil.copytree(rep["folder"], dst, symlinks=True, dirs_exist_ok=True)
                    (dst / "error.txt").write_text(rep.get("error", "") + "\n")
            if rep.get("folder"):
                shutil.rmtree(rep["folder"], ignore_errors=True)
            if tried % 500 == 0:
                print(f"... {tried} cases, {failed} failed", flush=True)
    what = {"cli": "command (with verification)", "api": "API (load, plan, surgery, save)",
            "options": "options and attention pairs (surgery with verification)"}[mode]
    print(f"fuzz_long: {what}: tried {tried} cases, {failed} failed ({len(groups)} distinct), seeds {args.seed}..{args.seed + tried - 1}")
    print("reached:", ", ".join(f"{k} {v}" for k, v in sorted(reached.items())))
    if args.why:
        print("commonest refusals:")
        for why, n in sorted(refusals.items(), key=lambda kv: -kv[1])[:25]:
            print(f"  {n:5d}  {why}")
    for (kind, place), items in sorted(groups.items(), key=lambda kv: -len(kv[1])):
        seed, rep = items[0]
        print(f"  {len(items):5d} x {kind} at {place}: {rep.get('error', '')[:200]}")
        print(f"          first seed {seed}: {'; '.join(rep.get('what', []))[:300]}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
