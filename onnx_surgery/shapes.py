"""Concrete shapes of intermediate tensors, for rules that must line up unit axes through a
reshape whose shapes onnx shape inference leaves unknown (the head split of torch's legacy
exporter computes its target with Shape/Gather/Div).

Two samples: every symbolic dimension is 3 in the first and 5 in the second, so a dimension that
differs between them depends on the batch (or sequence) and one that agrees is static.

onnxruntime runs the model in a child process (shape_probe.py): a native abort there (onnxruntime
can abort on inputs no check here rules out) ends the child, and the command says so in one line."""

from __future__ import annotations

import ast
import faulthandler
import json
import operator
import os
import subprocess
import sys
from pathlib import Path
from typing import cast

import numpy as np
import onnx

from . import shape_probe
from .errors import SurgeryError
from .graph import GraphIndex
from .io import limits
from .io.tensors import GRAPH_BODY, model_shell, set_raw

SAMPLES = (3, 5)  # the size of every free dimension in the probe's two runs
PROBE = Path(__file__).with_name("shape_probe.py")
# running a model to learn its shapes holds the weights it is given about three times (the serialised
# copy, onnxruntime's, the parent's): allowed while that fits in a quarter of the memory available
# now; large float weights are not given (probe_model). A number here overrides the limit
MAX_RUN_BYTES: int | None = None
PROBE_MEMORY_SHARE = 4  # the weights times this must fit in the available memory
STAND_IN_BYTES = 1 << 16  # float weights this large are zeros computed in the probe, not copied (probe_model)
STAND_IN_TYPES = (onnx.TensorProto.FLOAT, onnx.TensorProto.DOUBLE, onnx.TensorProto.FLOAT16)
_OPS = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.FloorDiv: operator.floordiv,
    ast.Div: operator.floordiv,
    ast.Mod: operator.mod,
}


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
    """The shape in the two SAMPLES runs when it is known without running the model (every symbolic
    dimension an expression of the free sizes), else None."""
    if shape is None or not all(isinstance(d, (int, str)) for d in shape):
        return None
    runs = [[d if isinstance(d, int) else _eval_dim(d, v) for d in shape] for v in SAMPLES]
    if any(None in dims for dims in runs):
        return None
    return cast("tuple[list[int], list[int]]", (runs[0], runs[1]))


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
        model, size = probe_model(gi)
        limit = MAX_RUN_BYTES if MAX_RUN_BYTES is not None else limits.available_memory_bytes() // PROBE_MEMORY_SHARE
        if size > limit:
            self.error = (
                f"the model ({size / 2**30:.1f} GiB of weights) is too large to run for its shapes in the memory "
                f"available ({PROBE_MEMORY_SHARE}x its weights are needed, {limit / 2**30:.1f} GiB allowed); "
                "export it with a static sequence length (onnx_surgery.converters.torch.export without dynamic_axes) or set "
                "onnx_surgery.shapes.MAX_RUN_BYTES"
            )
            return {}
        have = {o.name for o in model.graph.output}
        wanted = [n for k in gi.order for n in gi.node(k).output if n and n not in have]
        for name in wanted:
            model.graph.output.append(onnx.helper.make_empty_tensor_value_info(name))
        try:
            data = model.SerializeToString()
        except Exception as exc:  # noqa: BLE001 - a model protobuf cannot serialise (over 2 GB, bad strings)
            self.error = f"the model cannot be handed to onnxruntime for its shapes ({type(exc).__name__})"
            return {}
        got, self.error = probe(data)
        return got


def probe_model(gi: GraphIndex) -> tuple[onnx.ModelProto, int]:
    """The model the probe runs, and the bytes of weights it holds. Shapes do not depend on the values
    of float weights, so each large one is a ConstantOfShape of zeros computed at run time (held only
    while used) instead of a copy in the message, in onnxruntime and in this process."""
    src = gi.model
    model = model_shell(src, GRAPH_BODY)
    g = model.graph
    stand_ins, size = [], 0
    for t in src.graph.initializer:
        if t.data_type in STAND_IN_TYPES and int(np.prod(t.dims)) * 4 >= STAND_IN_BYTES:
            dims = onnx.numpy_helper.from_array(np.array(t.dims, dtype=np.int64), f"{t.name}::probe_shape")
            g.initializer.append(dims)
            zero = onnx.helper.make_tensor("zero", t.data_type, [1], [0])
            stand_ins.append(onnx.helper.make_node("ConstantOfShape", [dims.name], [t.name], value=zero))
            continue
        c = g.initializer.add()
        c.CopyFrom(t)
        if gi.data is not None and t.name in gi.data:  # memory-mapped from the model's file: headers only here
            set_raw(c, np.ascontiguousarray(gi.array(t.name)).tobytes())
        size += c.ByteSize()
    made = {n.output[0] for n in stand_ins}
    g.input.extend(i for i in src.graph.input if i.name not in made)  # (an old IR lists initializers as inputs)
    g.node.extend(stand_ins)
    g.node.extend(src.graph.node)
    g.output.extend(src.graph.output)
    g.value_info.extend(src.graph.value_info)
    return model, size


def probe(model: bytes) -> tuple[dict, str | None]:
    """Shapes of every output of `model` on the SAMPLES, from onnxruntime in a child process (see
    shape_probe.py): a native abort there ends the child, not the command. (shapes, None) or ({}, why)."""
    try:
        code, answer = run_forked(model) if _fork_is_safe() else run_spawned(model)
    except OSError as exc:  # no process can be started (a sandbox, a limit)
        return {}, f"the shape probe could not start ({type(exc).__name__})"
    if code != 0:
        how = f"signal {-code}" if code < 0 else f"exit {code}"
        return {}, f"onnxruntime stopped while running the model for its shapes ({how})"
    try:
        out = json.loads(answer)
    except ValueError:
        return {}, "the shape probe gave no answer"
    if "error" in out:
        return {}, f"running the model for its shapes failed ({out['error']})"
    return {n: (list(a), list(b)) for n, (a, b) in zip(out["names"], out["shapes"])}, None


# Runtimes whose own threads make a fork of this process unsafe (JAX warns at every fork that the
# child may deadlock): with one of them loaded, the probe starts a fresh interpreter instead.
FORK_UNSAFE = ("jax",)


def _fork_is_safe() -> bool:
    return sys.platform.startswith("linux") and not any(name in sys.modules for name in FORK_UNSAFE)


def run_forked(model: bytes) -> tuple[int, bytes]:
    """(exit code or -signal, answer) of shape_probe.run in a fork of this process."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: answer, and leave without running the parent's exit handlers
        code = 1
        try:
            faulthandler.disable()  # a native abort is the parent's one-line error, not a dump of this stack
            os.close(r)
            data = json.dumps(shape_probe.run(model, list(SAMPLES))).encode()
            while data:
                data = data[os.write(w, data) :]
            code = 0
        finally:
            os._exit(code)
    os.close(w)
    chunks = []
    with os.fdopen(r, "rb") as fh:
        while chunk := fh.read(1 << 16):
            chunks.append(chunk)
    _, status = os.waitpid(pid, 0)
    return (-os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)), b"".join(chunks)


def run_spawned(model: bytes) -> tuple[int, bytes]:
    """(exit code or -signal, answer) of shape_probe.py run as a script (where forking is unsafe)."""
    proc = subprocess.run(
        [sys.executable, str(PROBE), *map(str, SAMPLES)], input=model, capture_output=True, check=False
    )
    return proc.returncode, proc.stdout


def need(shapes: RuntimeShapes, name: str, where: str) -> tuple[list[int], list[int]]:
    got = shapes.get(name)
    if got is None:
        why = f" ({shapes.error})" if shapes.error else ""
        raise SurgeryError(f"{where}: cannot tell the shape of {name!r}{why}")
    return got
