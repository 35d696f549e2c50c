"""The shape probe's child process: run a model in onnxruntime on two samples, print every output's shape.

onnxruntime can abort natively on inputs the tool cannot rule out beforehand (an LSTM on an odd
batch, a kernel's failed internal check); in this process such an abort takes down only the probe,
and the tool says in one line that the shapes could not be learned (shapes.RuntimeShapes).

On Linux the child is a fork of the command (a few milliseconds: numpy and onnxruntime are already
imported); elsewhere, where forking a process that has threads is unsafe, it is this file run as a
script (`python shape_probe.py 3 5 < model.onnx`: every free dimension 3 in the first run, 5 in the
second; about a second, onnxruntime's import), which needs only numpy and onnxruntime and imports
nothing of the package. Either way the answer is JSON: {"names": [...], "shapes": [[dims per
sample], ...]} or {"error": ...}."""

from __future__ import annotations

import json
import sys


def _feeds(sess, v: int, np) -> dict:
    feeds = {}
    for i in sess.get_inputs():
        # (a declared 0, or less, is free as in verify.py: onnxruntime's LSTM aborts the process on an empty batch)
        dims = [d if isinstance(d, int) and d > 0 else v for d in i.shape]
        if "int" in i.type:
            feeds[i.name] = np.zeros(dims, dtype=np.int64 if "64" in i.type else np.int32)
        elif "bool" in i.type:
            feeds[i.name] = np.zeros(dims, dtype=bool)
        else:
            feeds[i.name] = (
                np.random.default_rng(0).standard_normal(dims).astype(np.float64 if "double" in i.type else np.float32)
            )
    return feeds


def run(model: bytes, samples: list[int]) -> dict:
    """{"names": [...], "shapes": [[dims per sample], ...]} or {"error": the exception's type}."""
    import numpy as np
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 4
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    opts.intra_op_num_threads = 1  # a probe of a small model: threads cost more than they bring
    try:
        sess = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
        names = [o.name for o in sess.get_outputs()]
        runs = [sess.run(names, _feeds(sess, v, np)) for v in samples]
    except Exception as exc:  # noqa: BLE001 - a model that does not run: the parent says what it needed
        return {"error": type(exc).__name__}
    return {"names": names, "shapes": [[list(np.shape(r[k])) for r in runs] for k in range(len(names))]}


def main() -> int:
    print(json.dumps(run(sys.stdin.buffer.read(), [int(v) for v in sys.argv[1:]])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
