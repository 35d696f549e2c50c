"""Count what `auto` pairing does over many random edits of random stacks (issue 12).

    python scripts/pairing_property_run.py [N] [SEED]

Each case: a random ReLU dense or conv stack (onnx.helper), one or two random edits (insert a layer,
widen, remove, rename) and a random naming scheme (kept, nn.Sequential numbering, Keras numbering,
fresh, shuffled), no id annotation; or two parallel dense branches into a Concat and a head, a
branch widened or grown by a layer, names kept, fresh or swapped between the branches. Our own onnxruntime comparison decides:
  preserved  the result computes the old function (max abs diff < 1e-4)
  refused    the tool stopped with a one-line error
  changed    a non-preservable edit (a removal), reported as not preserved
  wrong      a preservable edit not preserved, or a false claim of preservation (must be 0)
"""
from __future__ import annotations

import collections
import random
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from test_properties_pairing import check_case, make_case  # noqa: E402


def main(n: int = 2000, seed: int = 0) -> int:
    rng = random.Random(seed)
    counts = collections.Counter()
    by_edit = collections.defaultdict(collections.Counter)
    wrong = []
    start = time.perf_counter()
    for k in range(n):
        c = make_case(rng.choice)
        got = check_case(c, k)
        if got.startswith("wrong"):
            wrong.append((c, got))
            got = "wrong"
        counts[got] += 1
        by_edit[f"{c.kind}, {'preservable' if c.preservable else 'not preservable'}"][got] += 1
    print(f"{n} cases (seed {seed}) in {time.perf_counter() - start:.1f} s")
    for key in ("preserved", "refused", "changed", "wrong"):
        print(f"  {key:10s} {counts[key]}")
    for key, cnt in sorted(by_edit.items()):
        print(f"  {key}: " + ", ".join(f"{k} {v}" for k, v in sorted(cnt.items())))
    for c, why in wrong[:10]:
        print("  WRONG:", c, why)
    return 1 if wrong else 0


if __name__ == "__main__":
    sys.exit(main(*(int(a) for a in sys.argv[1:3])))
