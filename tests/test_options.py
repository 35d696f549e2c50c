"""Every option of every subcommand and every keyword of the public API is checked where it is parsed
(onnx_surgery/options.py): a value out of range is one line on stderr, exit 2 and nothing written, or,
in Python, the tool's own error (SurgeryError) before anything is loaded."""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest

import onnx_surgery
from onnx_surgery import cli, options
from onnx_surgery.errors import SurgeryError

MODELS = Path(__file__).resolve().parents[1] / "models"
OLD, NEW = "cartpole_obs2.onnx", "cartpole_obs4.onnx"
SURGERY = [OLD, NEW, "-o", "out.onnx"]

# (argv, what the one line must say)
COMMAND_CASES = [
    (SURGERY + ["--samples", "0"], "--samples 0: must be at least 1"),
    (SURGERY + ["--samples", "-3"], "--samples -3: must be at least 1"),
    (SURGERY + ["--samples", "2.5"], "--samples: invalid int value"),
    (SURGERY + ["--atol=-1e-3"], "--atol -0.001: must be a finite number >= 0"),
    (SURGERY + ["--rtol", "-1"], "--rtol -1.0: must be a finite number >= 0"),
    (SURGERY + ["--atol", "nan"], "--atol nan: must be a finite number >= 0"),
    (SURGERY + ["--rtol", "inf"], "--rtol inf: must be a finite number >= 0"),
    (SURGERY + ["--seed", "-1"], "--seed -1: must be at least 0"),
    (SURGERY + ["--seed", "x"], "--seed: invalid int value"),
    (SURGERY + ["--max-bytes", "0"], "--max-bytes 0: must be at least 1"),
    (SURGERY + ["--max-bytes", "-5"], "--max-bytes -5: must be at least 1"),
    (SURGERY + ["--noise", "0.1"], "--noise 0.1: noise is for --init clone only"),
    (SURGERY + ["--init", "clone", "--noise", "-0.1"], "--noise -0.1: must be a finite number >= 0"),
    (SURGERY + ["--init", "clone", "--noise", "nan"], "--noise nan: must be a finite number >= 0"),
    (SURGERY + ["--init", "grow"], "--init: invalid choice"),
    (SURGERY + ["--pairing", "magic"], "--pairing: invalid choice"),
    (SURGERY + ["--pair", "hidden.0=hidden.0", "--pair", "hidden.0=out"], "OLD 'hidden.0' is given twice"),
    (SURGERY + ["--pair", "hidden.0=out", "--pair", "out=out"], "NEW 'out' is given twice"),
    (SURGERY + ["--pair", "hidden.0"], "write it as NAME=VALUE (OLD=NEW)"),
    (SURGERY + ["--pair", "=out"], "the name before '=' is empty"),
    (SURGERY + ["--pair", "out="], "the name after '=' is empty"),
    (SURGERY + ["--rename", "obs=obs", "--rename", "obs=q"], "NEW 'obs' is given twice"),
    (SURGERY + ["--rename", "obs=obs", "--rename", "q=obs"], "OLD 'obs' is given twice"),
    (SURGERY + ["--new-units", "bogus"], "use keep, zero, mean or copy:ID"),
    (SURGERY + ["--perturb", "small:-1"], "must be a finite number >= 0"),
    (SURGERY + ["--perturb", "wobble"], "use small[:TOL] or shrink"),
    (SURGERY + ["--report", "same.json", "--picture", "same.json"], "name the same file"),
    (SURGERY + ["--report", "out.onnx"], "name the same file"),
    ([OLD, NEW, "--dry-run", "--samples", "0"], "--samples 0"),
    ([OLD, NEW, "--dry-run", "--report", "r.json", "--pair", "a=x", "--pair", "b=x"], "NEW 'x' is given twice"),
    (["verify", OLD, NEW, "--samples", "0"], "--samples 0: must be at least 1"),
    (["verify", OLD, NEW, "--atol", "-1"], "--atol -1.0"),
    (["verify", OLD, NEW, "--rtol", "nan"], "--rtol nan"),
    (["verify", OLD, NEW, "--seed", "-2"], "--seed -2"),
    (["verify", OLD, NEW, "--rename", "obs=obs", "--rename", "x=obs"], "OLD 'obs' is given twice"),
    (["verify", OLD], "the following arguments are required"),
    (["inspect"], "the following arguments are required"),
    (["inspect", OLD, "--bogus"], "unrecognized arguments"),
    (["annotate", OLD, "-o", "a.onnx", "--axis", "obs=1", "--axis", "obs=2"], "TENSOR 'obs' is given twice"),
    (["annotate", OLD, "-o", "a.onnx", "--axis", "obs=x"], "the axis must be an integer"),
    (["annotate", OLD, "-o", "a.onnx", "--units", "obs=a,b", "--units", "obs=c,d"], "TENSOR 'obs' is given twice"),
    (["annotate", OLD, "-o", "a.onnx", "--layer", "fc=x", "--layer", "fc=y"], "NODE_OR_WEIGHT 'fc' is given twice"),
    (["annotate", OLD, "-o", "a.onnx", "--layer", "nothing"], "write it as NAME=VALUE (NODE_OR_WEIGHT=ID)"),
    (["annotate", OLD, "-o", "a.onnx"], "nothing to write"),
    (["annotate", OLD], "the following arguments are required: -o"),
]


@pytest.mark.parametrize("argv,needle", COMMAND_CASES, ids=[" ".join(a[2:] if a[0] == OLD else a[:1] + a[3:])
                                                            for a, _ in COMMAND_CASES])
def test_command_refuses_in_one_line_exit_2_nothing_written(argv, needle, tmp_path, monkeypatch, capsys):
    for n in (OLD, NEW):
        shutil.copy(MODELS / n, tmp_path / n)
    monkeypatch.chdir(tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    try:
        code = cli.main(argv)
    except SystemExit as exc:   # argparse's own errors
        code = exc.code
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert code == 2, (captured.out, captured.err)
    assert len(lines) == 1 and needle in lines[0], lines
    assert lines[0].startswith("onnx-surgery: error: ")
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def _surgery(**kw):
    return onnx_surgery.surgery(MODELS / OLD, MODELS / NEW, **kw)


def _plan(**kw):
    return onnx_surgery.plan(MODELS / OLD, MODELS / NEW, **kw)


def _verify(**kw):
    return onnx_surgery.verify_models(MODELS / OLD, MODELS / NEW, **kw)


def _annotate(**kw):
    return onnx_surgery.annotate(MODELS / OLD, **kw)


# (function, keywords, what the message must say)
API_CASES = [
    (_surgery, dict(samples=0), "samples=0: must be at least 1"),
    (_surgery, dict(samples=-1), "samples=-1"),
    (_surgery, dict(samples=2.0), "samples=2.0: must be an integer"),
    (_surgery, dict(samples=True), "samples=True: must be an integer"),
    (_surgery, dict(samples="4"), "samples='4': must be an integer"),
    (_surgery, dict(atol=-1e-3), "atol=-0.001: must be a finite number >= 0"),
    (_surgery, dict(atol=math.nan), "atol=nan"),
    (_surgery, dict(rtol=math.inf), "rtol=inf"),
    (_surgery, dict(rtol="0.1"), "rtol='0.1': must be a number"),
    (_surgery, dict(seed=-1), "seed=-1: must be at least 0"),
    (_surgery, dict(seed=1.5), "seed=1.5: must be an integer"),
    (_surgery, dict(max_bytes=0), "max_bytes=0: must be at least 1"),
    (_surgery, dict(max_bytes=1.5), "max_bytes=1.5: must be an integer"),
    (_surgery, dict(noise=0.1), "noise is for --init clone only"),
    (_surgery, dict(init="clone", noise=-1.0), "noise=-1.0: must be a finite number >= 0"),
    (_surgery, dict(init="grow"), "init='grow': choose preserve, keep or clone"),
    (_surgery, dict(pairing="magic"), "pairing='magic': choose ids, names or auto"),
    (_surgery, dict(pairs={"hidden.0": "out", "out": "out"}), "new layer 'out' is paired twice"),
    (_surgery, dict(pairs={"hidden.0": ""}), "must be a non-empty string"),
    (_surgery, dict(pairs=[("a", "b")]), "must be a mapping"),
    (_surgery, dict(rename={"obs": "obs", "x": "obs"}), "old port 'obs' is paired twice"),
    (_surgery, dict(verify="no"), "verify='no': must be True or False"),
    (_surgery, dict(strict=1), "strict=1: must be True or False"),
    (_surgery, dict(progress="yes"), "progress='yes': must be True or False"),
    (_surgery, dict(new_units="bogus"), "use keep, zero, mean or copy:ID"),
    (_surgery, dict(perturb="small:nan"), "must be a finite number >= 0"),
    (_plan, dict(init="grow"), "init='grow'"),
    (_plan, dict(noise=math.inf, init="clone"), "noise=inf"),
    (_plan, dict(max_bytes=-1), "max_bytes=-1"),
    (_plan, dict(pairs={"a": "x", "b": "x"}), "new layer 'x' is paired twice"),
    (_plan, dict(new_units="copy:"), "copy"),
    (_verify, dict(samples=0), "samples=0"),
    (_verify, dict(atol=-1.0), "atol=-1.0"),
    (_verify, dict(seed=-3), "seed=-3"),
    (_verify, dict(rename={"a": "obs", "b": "obs"}), "old port 'obs' is paired twice"),
    (_annotate, dict(units={"obs": "ab"}), "must be a list of unit ids"),
    (_annotate, dict(units=[("obs", ["a", "b"])]), "units= must be a dict"),
    (_annotate, dict(layers={"fc": ""}), "must be a non-empty string"),
    (_annotate, dict(axes={"obs": 1.5}), "must be an integer"),
    (_annotate, dict(axes={"obs": True}), "must be an integer"),
]


@pytest.mark.parametrize("fn,kw,needle", API_CASES, ids=[f"{f.__name__[1:]}-{k}" for f, k, _ in API_CASES])
def test_api_raises_the_tools_error(fn, kw, needle, monkeypatch):
    def no_load(*a, **k):
        raise AssertionError("a model was loaded before the options were checked")
    if fn is not _plan or "new_units" not in kw:
        monkeypatch.setattr("onnx_surgery.api.load", no_load)
    with pytest.raises(SurgeryError) as exc:
        fn(**kw)
    assert needle in str(exc.value) and "\n" not in str(exc.value)
    assert exc.value.exit_code == 2


def test_valid_values_pass_unchanged():
    assert options.count(3, "samples=") == 3
    assert options.non_negative(0, "atol=") == 0.0
    assert options.seed(2**40, "seed=") == 2**40
    assert options.max_bytes(None, "max_bytes=") is None
    assert options.items(["a=x", "b=y"], "--pair") == {"a": "x", "b": "y"}
    assert options.items(["a=x", "b=x"], "--layer", unique=False) == {"a": "x", "b": "x"}
    assert options.one_to_one({"a": "x"}, "pairs=", "old layer", "new layer") == {"a": "x"}


def test_verify_with_no_shared_output_unit_is_not_preserved(tmp_path):
    """A comparison of no unit cannot fail, so it never says PRESERVED: the verdict says what was not checked."""
    ann = onnx_surgery.annotate(MODELS / NEW, units={"q": ["push_a", "push_b"]})
    v = onnx_surgery.verify_models(MODELS / OLD, ann)
    assert not v.preserved and v.skipped and "no shared output unit" in v.skipped
    from onnx_surgery.report import verification_text
    text = verification_text(v)
    assert "NOT VERIFIED" in text and "PRESERVED" not in text and "AGREE" not in text


def test_a_preserving_surgery_that_compares_nothing_exits_3(tmp_path):
    import onnx
    ann = onnx_surgery.annotate(MODELS / NEW, units={"q": ["push_a", "push_b"]})
    onnx.save(ann, tmp_path / "new.onnx")
    res = onnx_surgery.surgery(MODELS / OLD, tmp_path / "new.onnx")
    if res.plan.expected_preserved:   # (a surgery whose every old output unit is gone is not expected to preserve)
        with pytest.raises(onnx_surgery.NotPreservedError) as exc:
            onnx_surgery.surgery(MODELS / OLD, tmp_path / "new.onnx", strict=True)
        assert "could not be verified" in str(exc.value)
    assert not res.verification.preserved


def test_verdict_never_contradicts_the_expectation(capsys):
    """The reversed surgery is not expected to preserve: its shared outputs agree, and the verdict says so."""
    assert cli.main([str(MODELS / NEW), str(MODELS / OLD), "--no-verify", "--dry-run", "-q"]) == 0
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        assert cli.main([str(MODELS / NEW), str(MODELS / OLD), "-o", str(Path(tmp) / "o.onnx")]) == 0
    out = capsys.readouterr().out
    assert "not expected to preserve the old function" in out
    assert "verdict: UNCHANGED ON THESE SAMPLES" in out and "PRESERVED" not in out
    assert "ok where |a - b| <= 1e-05 + 1e-05 * |b|: ok" in out


def test_verify_speaks_of_two_models(capsys):
    assert cli.main(["verify", str(MODELS / OLD), str(MODELS / NEW)]) == 1
    out = capsys.readouterr().out
    assert "verdict: DIFFER: the two models" in out and "surgery" not in out
