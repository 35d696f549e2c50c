"""Concrete shapes of intermediate tensors, for rules that must line up unit axes through a
reshape whose shapes onnx shape inference leaves unknown (the head split of torch's legacy
exporter computes its target with Shape/Gather/Div).

Two samples: every symbolic dimension is 3 in the first and 5 in the second, so a dimension that
differs between them depends on the batch (or sequence) and one that agrees is static."""
from __future__ import annotations

import ast
import operator

import numpy as np
import onnx

from .errors import SurgeryError
from .graph import GraphIndex

SAMPLES = (3, 5)
MAX_RUN_BYTES = 1 << 29   # running a model to learn its shapes: only small models
_OPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.FloorDiv: operator.floordiv,
        ast.Div: operator.floordiv, ast.Mod: operator.mod}


def _eval_dim(text: str, value: int) -> int | None:
    """'2*batch', 's0 + 1', 'batch': the dimension with every symbol set to `value`."""
    try:
        tree = ast.parse(text.replace("//", "/"), mode="eval").body
    except SyntaxError:
        return None

    def ev(n):
        if isinstance(n, ast.Constant) and isinstance(n.value, int):
            return n.value
        if isinstance(n, ast.Name):
            return None if n.id.startswith("unk__") else value
        if isinstance(n, ast.BinOp) and type(n.op) in _OPS:
            a, b = ev(n.left), ev(n.right)
            if a is None or b is None or (isinstance(n.op, (ast.Div, ast.FloorDiv, ast.Mod)) and b == 0):
                return None
            return _OPS[type(n.op)](a, b)
        return None
    out = ev(tree)
    return out if isinstance(out, int) and out >= 0 else None


def static_samples(shape) -> tuple[list[int], list[int]] | None:
    if shape is None:
        return None
    runs = []
    for v in SAMPLES:
        dims = []
        for d in shape:
            if isinstance(d, int):
                dims.append(d)
            elif isinstance(d, str):
                e = _eval_dim(d, v)
                if e is None:
                    return None
                dims.append(e)
            else:
                return None
        runs.append(dims)
    return runs[0], runs[1]


class RuntimeShapes:
    """Shapes of every tensor from two onnxruntime runs, computed on first use."""

    def __init__(self, gi: GraphIndex):
        self.gi = gi
        self._shapes: dict[str, tuple[list[int], list[int]]] | None = None
        self.error: str | None = None

    def get(self, name: str) -> tuple[list[int], list[int]] | None:
        got = static_samples(self.gi.shape(name))
        if got is not None:
            return got
        if self._shapes is None:
            self._shapes = self._run()
        return self._shapes.get(name)

    def _run(self) -> dict:
        gi = self.gi
        size = sum(int(np.prod(t.dims)) * 4 for t in gi.inits.values())
        if size > MAX_RUN_BYTES:
            self.error = "the model is too large to run for its shapes; export it with static shapes (torch: dynamo=True)"
            return {}
        try:
            import onnxruntime as ort
            model = onnx.ModelProto()
            model.CopyFrom(gi.model)
            for t in model.graph.initializer:   # tensors memory-mapped from the model's file hold only headers here
                if gi.data is not None and t.name in gi.data:
                    arr = np.ascontiguousarray(gi.array(t.name))
                    del t.external_data[:]
                    t.data_location = onnx.TensorProto.DEFAULT
                    t.raw_data = arr.tobytes()
            have = {o.name for o in model.graph.output}
            wanted = [n for k in gi.order for n in gi.node(k).output if n and n not in have]
            for name in wanted:
                model.graph.output.append(onnx.helper.make_empty_tensor_value_info(name))
            opts = ort.SessionOptions()
            opts.log_severity_level = 4
            opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
            sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
            names = [o.name for o in sess.get_outputs()]
            runs = []
            for v in SAMPLES:
                feeds = {}
                for i in sess.get_inputs():
                    # (a declared 0, or less, is free as in verify.py: onnxruntime's LSTM aborts the process on an empty batch)
                    dims = [d if isinstance(d, int) and d > 0 else v for d in i.shape]
                    if "int" in i.type:
                        feeds[i.name] = np.zeros(dims, dtype=np.int64 if "64" in i.type else np.int32)
                    elif "bool" in i.type:
                        feeds[i.name] = np.zeros(dims, dtype=bool)
                    else:
                        feeds[i.name] = np.random.default_rng(0).standard_normal(dims).astype(
                            np.float64 if "double" in i.type else np.float32)
                runs.append(sess.run(names, feeds))
        except Exception as exc:  # a model that does not run: the rule asking says what it needed
            self.error = f"running the model for its shapes failed ({type(exc).__name__})"
            return {}
        return {n: (list(np.shape(a)), list(np.shape(b))) for n, a, b in zip(names, runs[0], runs[1])}


def need(shapes: RuntimeShapes, name: str, where: str) -> tuple[list[int], list[int]]:
    got = shapes.get(name)
    if got is None:
        why = f" ({shapes.error})" if shapes.error else ""
        raise SurgeryError(f"{where}: cannot tell the shape of {name!r}{why}")
    return got
