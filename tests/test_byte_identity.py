"""The refactors of the core leave every output byte-identical (scripts/byte_identity.py).

The digests in tests/golden/byte_identity.json were recorded before the core was reorganised; a
change that is meant to alter an output re-records them with `python scripts/byte_identity.py
--write --benchmarks` and says so in its commit."""
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _script():
    spec = importlib.util.spec_from_file_location("byte_identity", ROOT / "scripts" / "byte_identity.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_example_pair_gives_the_recorded_bytes():
    bi = _script()
    got = bi.collect(benchmarks=False)
    assert len(got) == len(bi.PAIRS) * (len(bi.OPTION_SETS) + 1)
    assert bi.compare(got, __import__("json").loads(bi.GOLDEN.read_text())) == []


def test_a_changed_output_is_caught(tmp_path):
    bi = _script()
    got = {"a": {"exit": 0, "model": "x"}, "b": {"exit": 0, "model": "y"}}
    want = {"a": {"exit": 0, "model": "x"}, "b": {"exit": 0, "model": "z"}}
    assert bi.compare(got, want) == ["b: differs in model"]
    assert bi.compare({"c": {}}, want) == ["c: not recorded (run --write)"]
