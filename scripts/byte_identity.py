"""Byte identity of the command's outputs: run a fixed matrix of surgeries and record digests.

A refactor of the core must leave every output byte-identical. This script runs the command on
every example pair in models/ (both directions, each --init, the init levers) and on small
versions of the benchmark pairs, and records for each case the SHA-256 of the written model, of
the --report JSON (timings removed) and of the printed plan (timings removed).

    python scripts/byte_identity.py --write       # record tests/golden/byte_identity.json
    python scripts/byte_identity.py               # compare against it; exit 1 on any difference
    python scripts/byte_identity.py --benchmarks  # also the benchmark pairs (larger, not in CI)

tests/test_byte_identity.py runs the comparison on the models/ pairs in CI.
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT / "models"
GOLDEN = ROOT / "tests" / "golden" / "byte_identity.json"

PAIRS = [
    ("cartpole_obs2", "cartpole_obs4"),
    ("cartpole_hidden4", "cartpole_hidden16"),
    ("cartpole_layers1", "cartpole_layers2"),
    ("acrobot_actions2", "acrobot_actions3"),
    ("lstm_obs2_h8", "lstm_obs4_h16"),
    ("mnist_4class", "mnist_6class"),
    ("titanic_in8", "titanic_in17"),
    ("entity_attn_old", "entity_attn_new"),
    ("gpt2_tiny", "gpt2_tiny_wide"),
]

# option sets run on every pair in the forward direction; the reverse direction runs the default only
OPTION_SETS = {
    "preserve": [],
    "keep": ["--init", "keep"],
    "clone": ["--init", "clone"],
    "clone_noise": ["--init", "clone", "--noise", "0.01"],
    "zero_new": ["--new-units", "zero"],
    "mean_new": ["--new-units", "mean"],
    "small": ["--perturb", "small:0.001"],
    "shrink": ["--perturb", "shrink:0.8:0.2"],
}

_TIMING = re.compile(r"\d+(\.\d+)?\s*(s|ms)\b")


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:32]


def _clean_report(path: Path) -> bytes:
    d = json.loads(path.read_text().replace(str(ROOT), "<root>"))
    return json.dumps(_untimed(d), sort_keys=True).encode()


def _untimed(d):
    """The report without its timings (at any depth): they differ from run to run."""
    if isinstance(d, dict):
        return {k: _untimed(v) for k, v in d.items() if k != "timings"}
    if isinstance(d, list):
        return [_untimed(v) for v in d]
    return d


def _model_bytes(path: Path) -> bytes:
    """A model with external data: its bytes with the data file's name (random per write) blanked."""
    import onnx
    m = onnx.load(str(path), load_external_data=False)
    for t in m.graph.initializer:
        for e in t.external_data:
            if e.key == "location":
                e.value = "<data>"
    return m.SerializeToString(deterministic=True)


def run_case(old: Path, new: Path, opts: list[str], work: Path) -> dict:
    """One command run in this process: the exit code and the digests of what it wrote and printed."""
    from onnx_surgery.cli import main
    out, report = work / "out.onnx", work / "report.json"
    for p in (out, report):
        p.unlink(missing_ok=True)
    buf, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(err):
        code = main([str(old), str(new), "-o", str(out), "--report", str(report), "--force", "--samples", "8", *opts])
    text = _TIMING.sub("<t>", buf.getvalue().replace(str(work), "<work>").replace(str(ROOT), "<root>"))
    case = {"exit": code, "stdout": _digest(text.encode()), "stderr": err.getvalue().strip()[:200]}
    if out.exists():
        data = sorted(work.glob(out.name + ".*data"))
        case["model"] = _digest(_model_bytes(out) if data else out.read_bytes())
        if data:
            case["data"] = _digest(b"".join(p.read_bytes() for p in data))
            for p in data:
                p.unlink()
    if report.exists():
        case["report"] = _digest(_clean_report(report))
    return case


def cases(benchmarks: bool, work: Path):
    for a, b in PAIRS:
        old, new = MODELS / f"{a}.onnx", MODELS / f"{b}.onnx"
        for name, opts in OPTION_SETS.items():
            yield f"{a}->{b}:{name}", old, new, opts
        yield f"{b}->{a}:preserve", new, old, []
    if benchmarks:
        sys.path.insert(0, str(ROOT))
        from benchmarks import models as bm
        folder = work / "bench"
        folder.mkdir(exist_ok=True)
        pairs = {"five_small": bm.five_pair(folder, scale=1 / 32), "cnn_small": bm.cnn_pair(folder, small=True),
                 "mlp_small": bm.mlp_pair(folder, 256),
                 "mlp_external": bm.mlp_pair(folder, 256, external=True, name="mlpx")}
        for name, (old, new) in pairs.items():
            for opt, extra in (("preserve", []), ("clone", ["--init", "clone"])):
                yield f"bench:{name}:{opt}", old, new, extra


def collect(benchmarks: bool) -> dict:
    got = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for key, old, new, opts in cases(benchmarks, work):
            got[key] = run_case(old, new, opts, work)
            print(f"{key}: exit {got[key]['exit']}", file=sys.stderr)
    return got


def compare(got: dict, want: dict) -> list[str]:
    diffs = []
    for key, case in got.items():
        if key not in want:
            diffs.append(f"{key}: not recorded (run --write)")
        elif case != want[key]:
            fields = sorted(k for k in set(case) | set(want[key]) if case.get(k) != want[key].get(k))
            diffs.append(f"{key}: differs in {', '.join(fields)}")
    return diffs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true", help="record the digests instead of comparing")
    ap.add_argument("--benchmarks", action="store_true", help="also the small benchmark pairs")
    args = ap.parse_args(argv)
    got = collect(args.benchmarks)
    if args.write:
        old = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}
        old.update(got)
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        GOLDEN.write_text(json.dumps(old, indent=1, sort_keys=True) + "\n")
        print(f"recorded {len(got)} cases in {GOLDEN.relative_to(ROOT)}")
        return 0
    diffs = compare(got, json.loads(GOLDEN.read_text()))
    for d in diffs:
        print(d)
    print(f"{len(got) - len(diffs)} of {len(got)} cases byte-identical")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
