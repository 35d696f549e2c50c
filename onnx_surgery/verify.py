"""Run old and new model in onnxruntime on the same samples and compare shared outputs.

Shared input ids get the same random values, new input ids get zero (so the new
model sees exactly what the old one saw); shared output ids are compared."""

from __future__ import annotations

import os
import tempfile
import time
from contextlib import suppress
from dataclasses import dataclass, field

import numpy as np
import onnx

from . import verify_blocks
from .analyse import ModelView, Port
from .errors import SurgeryError
from .init import along
from .io import LazyTensor, model_shell, tensor_header
from .io.tensors import set_external
from .progress import Progress

SEQUENCE_LEN = 5
HALF_TOL = 1e-2  # the least atol and rtol of a float16 output (its values round at about 1e-3)


@dataclass
class OutputDiff:
    name: str
    old_name: str
    compared: int
    max_abs_diff: float
    max_rel_diff: float
    ok: bool
    atol: float = 0.0  # the rule applied: ok where |a - b| <= atol + rtol * |b| (a new, b old)
    rtol: float = 0.0

    def as_dict(self) -> dict:
        return self.__dict__.copy()


@dataclass
class Verification:
    """The onnxruntime comparison of two models on shared unit ids (`Result.verification`): per output, the differences.

    Examples:
        >>> onnx_surgery.verify_models("models/cartpole_obs2.onnx", "cartpole_obs4.trained.onnx").preserved  # True"""

    samples: int
    seed: int
    atol: float
    rtol: float
    outputs: list[OutputDiff] = field(default_factory=list)
    expected_preserved: bool = False
    skipped: str | None = None  # what was not checked, when nothing was: then never preserved
    timings: dict = field(default_factory=dict)  # seconds: session, run (both models), weights, compare
    of_surgery: bool = True  # False: two models compared as they are (the verify command), no surgery
    memory: dict | None = None  # how the models ran in the memory allowed (verify_blocks.Budget); None: whole

    @property
    def max_abs_diff(self) -> float:
        return max((o.max_abs_diff for o in self.outputs), default=0.0)

    @property
    def max_rel_diff(self) -> float:
        return max((o.max_rel_diff for o in self.outputs), default=0.0)

    @property
    def preserved(self) -> bool:
        """The shared outputs agree, and at least one shared unit was compared on at least one sample:
        a check that compared nothing cannot fail, so it never passes."""
        return (
            self.skipped is None
            and self.samples >= 1
            and any(o.compared for o in self.outputs)
            and all(o.ok for o in self.outputs)
        )

    def as_dict(self) -> dict:
        d = {k: getattr(self, k) for k in AS_DICT}
        d.update(timings={k: round(v, 4) for k, v in self.timings.items()}, outputs=[o.as_dict() for o in self.outputs])
        return d if self.memory is None else {**d, "memory": self.memory}


# the report's keys of a Verification, in order (then its timings, outputs and memory)
AS_DICT = "max_abs_diff max_rel_diff preserved expected_preserved samples seed atol rtol skipped".split()


IN_MEMORY = "onnx-surgery-in-memory"  # external data location of tensors handed to onnxruntime as arrays


def headers_only(model: onnx.ModelProto, values: dict, as_inputs: bool = False) -> onnx.ModelProto:
    """The model with the initializers in `values` as external-data headers onnxruntime replaces, or
    (as_inputs) as graph inputs of the same type and shape."""
    out = model_shell(model)
    declared = {i.name for i in out.graph.input}
    for t in model.graph.initializer:
        if t.name not in values:
            out.graph.initializer.add().CopyFrom(t)
        elif as_inputs and t.name not in declared:
            out.graph.input.append(onnx.helper.make_tensor_value_info(t.name, t.data_type, list(t.dims)))
        elif not as_inputs:
            h = tensor_header(t)
            set_external(h, IN_MEMORY, 0, values[t.name].nbytes)
            out.graph.initializer.append(h)
    return out


class _Fed:
    """A session whose large weights are graph inputs, fed from their arrays on every run: onnxruntime
    neither copies them (add_external_initializers does, in onnxruntime 1.2x-1.3x) nor parses them."""

    def __init__(self, sess, weights: dict):
        self.sess, self.weights = sess, weights

    def run(self, output_names, feeds, *args, **kwargs):
        return self.sess.run(output_names, {**feeds, **self.weights}, *args, **kwargs)


def session(model: onnx.ModelProto, values: dict | None = None):
    """An onnxruntime session; for a bfloat16 model onnxruntime's CPU provider has no kernels for, a session
    of the same model computing in float32 (its bfloat16 weights and inputs are exactly representable there)."""
    try:
        return _session(model, values)
    except SurgeryError:
        if not _uses_bf16(model):  # (onnxruntime has neither bfloat16 CPU kernels nor bfloat16 OrtValues)
            raise
    up_values = {k: _f32(v) for k, v in values.items()} if values else values
    return _Upcast(_session(_bf16_as_f32(model), up_values))


_BF16 = onnx.TensorProto.BFLOAT16


def _uses_bf16(model: onnx.ModelProto) -> bool:
    g = model.graph
    return any(t.data_type == _BF16 for t in g.initializer) or any(
        vi.type.tensor_type.elem_type == _BF16 for vi in list(g.input) + list(g.output)
    )


def _f32(value):
    arr = np.asarray(value)
    return arr.astype(np.float32) if arr.dtype.name == "bfloat16" else arr


def _bf16_as_f32(model: onnx.ModelProto) -> onnx.ModelProto:
    """The model with every bfloat16 tensor, type and cast made float32."""
    from onnx import numpy_helper

    m = onnx.ModelProto()
    m.CopyFrom(model)

    def fix_graph(g):
        for t in g.initializer:
            if t.data_type == _BF16:
                fix_tensor(t)
        for vi in list(g.input) + list(g.output) + list(g.value_info):
            if vi.type.tensor_type.elem_type == _BF16:
                vi.type.tensor_type.elem_type = onnx.TensorProto.FLOAT
        for n in g.node:
            for a in n.attribute:
                if a.name == "to" and a.type == onnx.AttributeProto.INT and a.i == _BF16:
                    a.i = onnx.TensorProto.FLOAT
                if a.type == onnx.AttributeProto.TENSOR and a.t.data_type == _BF16:
                    fix_tensor(a.t)
                if a.type == onnx.AttributeProto.GRAPH:
                    fix_graph(a.g)

    def fix_tensor(t):
        if t.data_location == onnx.TensorProto.EXTERNAL or (not t.raw_data and not t.int32_data):
            t.data_type = onnx.TensorProto.FLOAT  # a header: its values come as arrays (cast by _f32)
            return
        t.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(t).astype(np.float32), t.name))

    fix_graph(m.graph)
    return m


class _Upcast:
    """Runs a float32 copy of a bfloat16 model: bfloat16 feeds are cast on the way in."""

    def __init__(self, sess):
        self.sess = sess

    def run(self, names, feeds):
        return self.sess.run(names, {k: _f32(v) for k, v in feeds.items()})


def _session(model: onnx.ModelProto, values: dict | None = None):
    """An onnxruntime session. `values`: arrays of initializers that `model` holds only the headers
    of (memory-mapped or computed); onnxruntime uses them where they are, without a copy."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 4  # fatal only: the command prints one line per error
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    opts.enable_cpu_mem_arena = False  # the arena rounds up what a run asks for: GPT-2's peak 2.07 -> 1.79 GB

    def open_session(src: str | bytes):  # with these options (read when it opens), on the CPU
        return ort.InferenceSession(src, opts, providers=["CPUExecutionProvider"])

    try:
        if values:
            arrays = {k: np.ascontiguousarray(v) for k, v in values.items()}
            # the weights as graph inputs, fed on each run: onnxruntime reads the arrays in place; where an op
            # needs a constant there, they are handed over as initializers below (a copy)
            with suppress(Exception):
                return _Fed(open_session(headers_only(model, arrays, as_inputs=True).SerializeToString()), arrays)
            names = [t.name for t in model.graph.initializer if t.name in arrays]
            ortvalues = [ort.OrtValue.ortvalue_from_numpy(arrays[n]) for n in names]
            opts.add_session_config_entry("session.disable_prepacking", "1")  # prepacking copies weights
            opts.add_external_initializers(names, ortvalues)
            sess = open_session(headers_only(model, arrays).SerializeToString())
            sess._onnx_surgery_keep = (arrays, ortvalues)  # the buffers must live as long as the session
            return sess
        if model.ByteSize() < 2**31 - 2**20:
            return open_session(model.SerializeToString())
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "model.onnx")
            onnx.save_model(model, path, save_as_external_data=True, location="model.data")
            return open_session(path)
    except Exception as exc:  # onnxruntime's own errors: the model cannot run
        raise SurgeryError(f"onnxruntime cannot load the model: {str(exc).splitlines()[0]}") from None


def _np_type(elem_type: int):
    return np.dtype(onnx.helper.tensor_dtype_to_np_dtype(elem_type))


MAX_FEED_VALUES = 1 << 26  # values in one input of the verification samples


def _feed_shape(where: str, name: str, shape, other_shape, samples: int, sizes: dict) -> list[int]:
    """The sizes of a feed (_concrete), refused when they need more than MAX_FEED_VALUES values."""
    shape = _concrete(shape, other_shape, samples, sizes)
    n = int(np.prod(shape, dtype=object)) if shape else 1
    if n > MAX_FEED_VALUES:
        raise SurgeryError(
            f"{where}: input {name!r} of shape {shape} needs {n} values for the verification samples, more "
            f"than {MAX_FEED_VALUES}; give it smaller static dims, lower --samples, or use --no-verify"
        )
    return shape


BATCH_NAMES = {"batch", "batch_size", "N", "n"}
VECTORS = 64  # input vectors each unit sees by default: batch rows x sequence steps x spatial positions
MIN_ROWS = 4  # and never fewer batch rows than this


def _is_batch_name(d) -> bool:
    return isinstance(d, str) and (d in BATCH_NAMES or d.startswith("batch"))


def _batch_axes(shape) -> set[int]:
    """The axes that get the sample count: dims named like a batch (as in a recurrent state [1, batch, H]
    or a sequence-first [seq, batch, F], whose steps are then a short sequence), else a free axis 0."""
    shape = shape or []
    named = {i for i, d in enumerate(shape) if _is_batch_name(d)}
    return named or ({0} if shape and not (isinstance(shape[0], int) and shape[0] > 0) else set())


def _concrete(shape, other_shape, samples: int, sizes: dict | None = None) -> list[int]:
    """Sizes for a feed: the batch axes get `samples`, other free dims the old model's size there or a
    short sequence; `sizes` keeps a dim name's size the same across inputs."""
    out, batch = [], _batch_axes(shape)
    sizes = {} if sizes is None else sizes
    for i, d in enumerate(shape or []):
        if isinstance(d, int) and d > 0:
            out.append(d)
        elif i in batch:
            out.append(samples)
        elif isinstance(d, str) and d in sizes:
            out.append(sizes[d])
        elif other_shape is not None and i < len(other_shape) and isinstance(other_shape[i], int):
            out.append(other_shape[i])
        else:
            out.append(SEQUENCE_LEN)
        if isinstance(d, str) and d:
            sizes.setdefault(d, out[-1])
    return out


def auto_samples(view: ModelView) -> int:
    """Batch rows enough that each unit sees VECTORS input vectors: a sample of an image or a sequence
    brings one per position or step to every layer that slides over it (at least MIN_ROWS rows)."""
    needs = []
    for port in view.inputs.values():
        if port.axis is None or not port.shape:
            continue
        batch, dims = _batch_axes(port.shape), _concrete(port.shape, None, 1)
        positions = int(np.prod([n for i, n in enumerate(dims) if i not in batch and i != port.axis], dtype=np.int64))
        needs.append(max(MIN_ROWS, -(-VECTORS // max(positions, 1))))
    return min(VECTORS, max(needs)) if needs else VECTORS


def _vocab(view: ModelView, name: str) -> int | None:
    sizes = [
        layer.kind_spec.index_rows(layer)
        for layer in view.layers
        if layer.kind_spec.reads_indices and _reaches(view, name, layer.data_input)
    ]
    return min(sizes) if sizes else None


def _reaches(view: ModelView, src: str, dst: str) -> bool:
    t, gi = dst, view.gi
    for _ in range(8):
        if t == src:
            return True
        up = gi.first_input(t)
        if not up:
            return False
        t = up
    return False


def make_feeds(old: ModelView, new: ModelView, samples: int, seed: int):
    rng = np.random.default_rng(seed)
    feeds_new: dict[str, np.ndarray] = {}
    feeds_old: dict[str, np.ndarray] = {}
    sizes_new: dict[str, int] = {}  # a dim name's size, the same across the inputs of one model
    sizes_old: dict[str, int] = {}
    for name, port in new.inputs.items():
        old_port = old.inputs.get(port.canonical)
        dtype = _np_type(port.elem_type)
        shape = _feed_shape(new.where, name, port.shape, old_port.shape if old_port else None, samples, sizes_new)
        if np.issubdtype(dtype, np.integer):
            # every token id both tables hold (2 where no embedding reads the input)
            vocab = min([v for v in (_vocab(new, name), _vocab(old, old_port.name) if old_port else None) if v] or [2])
            if dtype == np.uint8 and port.axis is not None:
                vocab = 256  # an image with a unit (channel) axis, not indices: every pixel value
            value = rng.integers(0, vocab, size=shape).astype(dtype)
        elif dtype == np.bool_:
            value = rng.random(shape) < 0.5
        else:
            value = rng.standard_normal(shape).astype(dtype)
        if old_port is None:
            feeds_new[name] = np.zeros_like(value)  # a new input starts with no influence
            continue
        if port.axis is None:
            feeds_new[name] = value
            feeds_old[old_port.name] = value
            continue
        old_shape = _feed_shape(old.where, old_port.name, old_port.shape, shape, samples, sizes_old)
        if len(old_shape) != len(shape):
            raise SurgeryError(
                f"{new.where}: input {name!r} has rank {len(shape)}, but rank {len(old_shape)} in {old.where}; "
                "the models cannot be compared on the same samples (use --no-verify)"
            )
        # a unit axis comes with unit ids (analyse), and make_plan refused ports whose axes disagree
        assert port.units is not None and old_port.units is not None and old_port.axis is not None
        pos_new = {u: i for i, u in enumerate(port.units)}
        shared_old = [i for i, u in enumerate(old_port.units) if u in pos_new]
        shared_new = [pos_new[old_port.units[i]] for i in shared_old]
        new_value = np.zeros_like(value)
        index, oindex = along(port.axis, shared_new), along(old_port.axis, shared_old)
        new_value[index] = value[index]
        old_value = np.zeros(old_shape, dtype=_np_type(old_port.elem_type))
        # the unit axis may sit elsewhere in the old model (Keras NHWC against torch NCHW)
        block = np.moveaxis(value[index], port.axis, old_port.axis)
        if block.shape != old_value[oindex].shape:
            raise SurgeryError(
                f"{new.where}: input {name!r}: shape {list(value.shape)} in the new model and {list(old_value.shape)} in "
                "the old one differ beyond the unit axis; the models cannot be compared on the same samples"
            )
        old_value[oindex] = block
        feeds_new[name] = new_value
        feeds_old[old_port.name] = old_value
    for n in [n for n in old.inputs if n not in feeds_old]:  # an input the new model dropped: zeros
        port = old.inputs[n]
        feeds_old[n] = np.zeros(
            _feed_shape(old.where, n, port.shape, None, samples, sizes_old), _np_type(port.elem_type)
        )
    return feeds_old, feeds_new


def _select(value: np.ndarray, port: Port, units: list[str]) -> np.ndarray:
    assert port.units is not None  # _compare selects only on ports with unit ids
    pos = {u: i for i, u in enumerate(port.units)}
    return np.take(value, [pos[u] for u in units], axis=port.axis)


def _mapped_values(view: ModelView) -> dict | None:
    data = view.gi.data
    return dict(data.arrays) if data is not None and data.arrays else None


def _whole(data: dict, progress: Progress) -> dict:
    """Every value as an array; computed tensors are kept, so that saving does not compute them again."""
    out = {}
    progress.start("verifying", sum(int(v.nbytes) for v in data.values()), len(data))
    try:
        for name, v in data.items():
            out[name] = v.keep() if isinstance(v, LazyTensor) else np.asarray(v)
            progress.advance(int(v.nbytes))
            progress.tensor_done(name)
    finally:
        progress.finish()
    return out


def verify(
    old: ModelView,
    new: ModelView,
    new_model: onnx.ModelProto,
    *,
    samples: int | None = None,
    seed: int = 0,
    atol: float = 1e-5,
    rtol: float = 1e-5,
    expected: bool = False,
    data: dict | None = None,
    progress: Progress | None = None,
    max_memory: int | None = None,
) -> Verification:
    """`data`: values of initializers that new_model holds only the headers of (see surgery.Result);
    memory-mapped models are run from their mapped arrays. samples None: auto_samples(new).

    The two models run one after the other, the old one's session and pages freed before the new
    one's weights are computed, so that the peak memory is about the larger model's weights. A model
    whose weights exceed `max_memory` bytes (None: the memory available) runs as a chain of blocks
    (verify_blocks), with the same outputs."""
    clock = _Clock()
    progress = progress or Progress(False)
    samples = auto_samples(new) if samples is None else samples
    result = Verification(samples, seed, atol, rtol, expected_preserved=expected, timings=clock.times)
    feeds_old, feeds_new = make_feeds(old, new, samples, seed)
    if data is None and new_model is new.model:
        data = _mapped_values(new)
    where = old.where
    clock.lap("feeds")
    memory = verify_blocks.budget(max_memory)
    try:
        chain_old = memory.plan("old", old.model, _mapped_values(old))
        where = f"{new.where} (with the transferred weights)"
        chain_new = memory.plan("new", new_model, data)
        where = old.where
        out_old = _run(chain_old, old.model, _mapped_values(old), feeds_old, memory, clock, [old], Progress(False))
        where = f"{new.where} (with the transferred weights)"
        out_new = _run(chain_new, new_model, data, feeds_new, memory, clock, [old, new], progress, compute=True)
        result.memory = memory.as_dict()
    except SurgeryError as exc:  # (nothing here raises NotPreservedError: only api's strict check does)
        raise SurgeryError(f"{where}: {exc}") from None
    except Exception as exc:
        raise SurgeryError(
            f"{where}: onnxruntime failed to run the model: {(str(exc).strip() or type(exc).__name__).splitlines()[0]}"
        ) from None
    for name, port in new.outputs.items():
        old_port = old.outputs.get(port.canonical)
        if old_port is None or name not in out_new:
            continue
        result.outputs.append(_compare(name, port, old_port, out_new[name], out_old[old_port.name], atol, rtol))
    if not result.outputs:
        result.skipped = "the models share no output to compare"
    elif not any(o.compared for o in result.outputs) and all(o.ok for o in result.outputs):
        result.skipped = (
            f"no shared output unit to compare (no unit id of the new model's "
            f"{', '.join(repr(o.name) for o in result.outputs)} is in the old model's outputs)"
        )
    clock.lap("compare")
    return result


def _run(
    run: verify_blocks.ChainRun,
    model: onnx.ModelProto,
    values: dict | None,
    feeds: dict,
    memory: verify_blocks.Budget,
    clock: _Clock,
    views: list[ModelView],
    progress: Progress,
    compute: bool = False,
) -> dict:
    """A model's outputs by name: whole in one session (compute: its lazy weights computed and kept
    first, for saving), or block by block (verify_blocks.run_chain), the pages a block read then dropped."""
    if run.blocks is not None:

        def prefetch(names: list[str]) -> None:
            for view in views:
                for name in names:
                    view.gi.prefetch(name)

        def release() -> None:
            for view in views:  # a new model's weights may be views of the old model's mapped file
                _release_pages(view)

        return verify_blocks.run_chain(
            run, model, values, feeds, make_session=session, prefetch=prefetch, release=release, lap=clock.lap,
            spill_at=memory.limit // verify_blocks.SPILL_SHARE, progress=progress,
        )  # fmt: skip
    if compute:
        values = _whole(values, progress) if values else None
        clock.lap("weights")
    if views[-1].gi.data is not None:  # the kernel reads the weights ahead in large requests
        views[-1].gi.data.prefetch()
    sess = session(model, values)
    clock.lap("session")
    out = dict(zip([o.name for o in model.graph.output], sess.run(None, feeds)))
    clock.lap("run")
    run.rss = verify_blocks.resident_bytes()
    del sess, values
    _release_pages(views[-1])
    return out


def _compare(
    name: str, port: Port, old_port: Port, a: np.ndarray, b: np.ndarray, atol: float, rtol: float
) -> OutputDiff:
    """One output of the new model (a) against the old one's (b), on their shared units."""
    if port.axis is not None and port.units and old_port.units:
        new_units = set(port.units)
        shared = [u for u in old_port.units if u in new_units]
        a, b = _select(a, port, shared), _select(b, old_port, shared)
        compared = len(shared)
    else:
        compared = 1
    tol_a, tol_r = (max(atol, HALF_TOL), max(rtol, HALF_TOL)) if a.dtype == np.float16 else (atol, rtol)
    if a.shape != b.shape:
        return OutputDiff(name, old_port.name, 0, float("inf"), float("inf"), False, tol_a, tol_r)
    if a.size == 0:  # no sample row, or no shared unit: nothing of this output was compared
        compared = 0
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    diff = np.abs(a64 - b64)
    finite = np.isfinite(a64) & np.isfinite(b64)
    same_nonfinite = ~finite & (np.isnan(a64) & np.isnan(b64) | (a64 == b64))
    ok = bool(np.all((diff <= tol_a + tol_r * np.abs(b64)) & finite | same_nonfinite))
    max_abs = float(diff[finite].max()) if finite.any() else 0.0
    rel = diff[finite] / np.maximum(np.abs(b64[finite]), 1e-12)
    max_rel = float(rel.max()) if rel.size else 0.0
    return OutputDiff(name, old_port.name, compared, max_abs, max_rel, ok, tol_a, tol_r)


class _Clock:
    """Seconds spent per step of a verification (sessions of both models, their runs, ...)."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}
        self.t = time.perf_counter()

    def lap(self, what: str):
        now = time.perf_counter()
        self.times[what] = self.times.get(what, 0.0) + now - self.t
        self.t = now


def _release_pages(view: ModelView) -> None:
    """Drop a model's mapped pages from the process (they stay in the page cache for saving)."""
    if view.gi.data is not None:
        view.gi.data.release()
