"""Verification in bounded memory: a model run as a chain of its own sub-graphs.

When a model's weights (plus a margin for activations, cuts.MARGIN_SHARE) do not fit the memory
allowed, it runs block by block (cuts.plan_chain): each block is a sub-model of the nodes between
two cuts with only the initializers they read, its session is built, run on the samples and
dropped before the next one, and the activations that cross a cut are handed on (in memory, or in
a temporary .npy file once those held exceed a share of the budget). The same kernels run on the
same values, so the outputs are the whole model's to the last bit on onnxruntime's CPU provider.

The memory allowed: `max_memory` bytes, else what the machine has available (/proc/meminfo
MemAvailable). Beyond an explicit budget a model that cannot be cut to fit is refused (exit 2);
under the default one it runs whole, as it always did."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import suppress
from dataclasses import dataclass, field

import numpy as np
import onnx

from . import cuts
from .errors import SurgeryError
from .graph import tensor_array
from .io import LazyTensor, model_shell, tensor_nbytes
from .io.limits import available_memory_bytes, proc_bytes
from .io.tensors import GRAPH_BODY, np_dtype
from .progress import Progress

SPILL_SHARE = 8  # activations held between blocks beyond 1/8 of the budget go to disk
PIECE_BYTES = 1 << 22  # a computed weight is assembled from pieces this large (a remap's temporaries scale with it)


def available_memory() -> int:
    """Bytes this process can get without swapping: the machine's MemAvailable (else half its memory),
    and no more than its data limit leaves (RLIMIT_DATA, as `prlimit --data` sets it)."""
    avail = available_memory_bytes()
    with suppress(ImportError, ValueError, OSError):  # (non-POSIX: no limit to read)
        import resource

        soft = resource.getrlimit(resource.RLIMIT_DATA)[0]
        if soft != resource.RLIM_INFINITY:
            avail = min(avail, soft - (proc_bytes("/proc/self/status", "VmData:") or 0))
    return max(1, avail)


def resident_bytes() -> int | None:
    """This process's resident memory now (/proc/self/statm), None where there is none."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


@dataclass
class ChainRun:
    """How one model ran: whole (one session, blocks None) or as a chain of blocks."""

    weight_bytes: int
    margin: int = 0  # bytes kept for activations (cuts.MARGIN_SHARE of the budget)
    graph: cuts.Graph | None = None
    blocks: list[cuts.Block] | None = None
    handed_on: int = 0  # the most bytes of activations held between two blocks
    spilled: int = 0  # bytes of activations written to temporary files
    rss: int | None = None  # the most resident memory measured after a session ran

    def as_dict(self) -> dict:
        if self.blocks is None or self.graph is None:
            return {"blocks": 1, "weight_bytes": self.weight_bytes, "rss_peak": self.rss}
        graph = self.graph
        largest = max(self.blocks, key=graph.held_bytes)
        return {
            "blocks": len(self.blocks),
            "sliced": sum(1 for b in self.blocks if b.rows),  # Gemms run in slabs of their weight rows
            "weight_bytes": self.weight_bytes,
            "largest_block": graph.describe(largest) + (f" in slabs of {largest.rows} rows" if largest.rows else ""),
            "largest_block_bytes": graph.held_bytes(largest) + self.margin,  # estimated: weights held and the margin
            "handed_on_bytes": self.handed_on,
            "spilled_bytes": self.spilled,
            "rss_peak": self.rss,
        }


@dataclass
class Budget:
    """The memory a verification may use and how each model runs in it."""

    limit: int
    explicit: bool  # given by the caller (reported, and refused beyond), not the machine's default
    runs: dict[str, ChainRun] = field(default_factory=dict)

    @property
    def chained(self) -> bool:
        return any(r.blocks is not None for r in self.runs.values())

    def as_dict(self) -> dict | None:
        """What the report says; None when nothing was asked and everything ran whole (as before)."""
        if not self.explicit and not self.chained:
            return None
        return {
            "max_memory": self.limit,
            "default": not self.explicit,
            **{k: r.as_dict() for k, r in self.runs.items()},
        }

    def plan(self, which: str, model: onnx.ModelProto, values: dict | None) -> ChainRun:
        """Whole when the model's weights fit, else the chain of blocks (cuts.plan_chain)."""
        sizes = {k: int(v.nbytes) for k, v in (values or {}).items()}
        total = sum(sizes.get(t.name, tensor_nbytes(t)) for t in model.graph.initializer)
        run = ChainRun(total, self.limit - cuts.capacity(self.limit))
        self.runs[which] = run
        if run.weight_bytes <= cuts.capacity(self.limit):
            return run
        graph = cuts.Graph(model, sizes)
        try:
            blocks = cuts.plan_chain(graph, self.limit)
        except cuts.NoCutError:
            if self.explicit:
                raise
            return run  # the machine's own estimate: run whole, as before
        if len(blocks) > 1:
            run.graph, run.blocks = graph, blocks
        return run


def budget(max_memory: int | None) -> Budget:
    return Budget(available_memory(), False) if max_memory is None else Budget(max_memory, True)


class Handoff:
    """The activations between blocks, by name: in memory, or in .npy files once the bytes held
    in memory would exceed `limit` (read back memory-mapped)."""

    def __init__(self, limit: int):
        self.limit, self.held, self.spilled, self.most, self.files = limit, 0, 0, 0, 0
        self.values: dict[str, np.ndarray] = {}
        self.paths: dict[str, str] = {}  # the files of the spilled ones
        self.tmp: tempfile.TemporaryDirectory | None = None

    def put(self, name: str, value: object, spill: bool = True) -> None:
        if not isinstance(value, np.ndarray):
            raise SurgeryError(
                f"verification in bounded memory: {name!r} crosses a cut but is not a tensor "
                f"({type(value).__name__}); run it whole (a larger --max-memory)"
            )
        arr: np.ndarray = value
        if spill and arr.dtype != object and self.held + arr.nbytes > self.limit:
            if self.tmp is None:
                self.tmp = tempfile.TemporaryDirectory(prefix="onnx-surgery-chain-")
            path = os.path.join(self.tmp.name, f"{self.files}.npy")
            np.save(path, arr)
            self.files += 1
            self.spilled += arr.nbytes
            arr = np.load(path, mmap_mode="r")
            self.paths[name] = path
        else:
            self.held += arr.nbytes
        self.values[name] = arr
        self.most = max(self.most, self.held)

    def keep_only(self, last: dict[str, int], stop: int) -> None:
        """Forget the activations no node at or after `stop` reads (last: cuts.Graph.last)."""
        for name in [n for n in self.values if last.get(n, -1) < stop]:
            v = self.values.pop(name)
            if name in self.paths:
                os.unlink(self.paths.pop(name))  # its pages stay readable while mapped
            else:
                self.held -= v.nbytes

    def close(self) -> None:
        self.values.clear()
        if self.tmp is not None:
            self.tmp.cleanup()


def block_model(model: onnx.ModelProto, graph: cuts.Graph, b: cuts.Block, feeds: dict) -> onnx.ModelProto:
    """The sub-model of one block: its nodes (and the Constant nodes it reads), the initializers
    they read (headers stay headers), its inputs typed like the arrays fed, its outputs untyped."""
    out = model_shell(model, GRAPH_BODY)
    g = out.graph
    g.node.extend(graph.nodes[k] for k in b.consts)
    g.node.extend(graph.nodes[b.start : b.stop])
    wanted = set(b.weights)
    g.initializer.extend(t for t in model.graph.initializer if t.name in wanted)
    g.sparse_initializer.extend(t for t in model.graph.sparse_initializer if t.values.name in wanted)
    for name in b.inputs:
        arr = feeds[name]
        elem = onnx.TensorProto.STRING if arr.dtype == object else onnx.helper.np_dtype_to_tensor_dtype(arr.dtype)
        g.input.append(onnx.helper.make_tensor_value_info(name, elem, list(arr.shape)))
    for name in b.outputs:
        g.output.add().name = name
    return out


def whole_value(value: object, header: onnx.TensorProto) -> np.ndarray:
    """A weight whole for one block: a mapped view as it is; a computed tensor (a remap) assembled
    from its chunks, which release the pages they read as they go, and not kept (saving computes
    it again), so that only this block's weights are in memory."""
    if not isinstance(value, LazyTensor):
        return np.asarray(value)
    if value.file_range() is not None:
        return value.array()
    out = np.empty(tuple(int(d) for d in header.dims), dtype=np_dtype(header.data_type))
    flat, at = out.reshape(-1), 0
    for chunk in value.iter_chunks(PIECE_BYTES):
        flat[at : at + chunk.size] = chunk
        at += chunk.size
    return out


def run_chain(
    run: ChainRun,
    model: onnx.ModelProto,
    values: dict | None,
    feeds: dict,
    *,
    make_session: Callable,
    prefetch: Callable[[list[str]], None],
    release: Callable[[], None],
    lap: Callable[[str], None],
    spill_at: int,
    progress: Progress,
) -> dict:
    """The model's outputs by name, run block by block. make_session(model, values) is verify.session;
    prefetch(names) reads a block's mapped weights ahead, release() drops the pages a block read;
    lap(step) times the steps as verify does."""
    graph, blocks = run.graph, run.blocks
    assert graph is not None and blocks is not None
    values = values or {}
    headers = {t.name: t for t in model.graph.initializer}
    hand = Handoff(spill_at)
    lazy = [x for b in blocks for x in b.weights if isinstance(values.get(x), LazyTensor)]
    if lazy:
        progress.start("verifying", sum(int(values[x].nbytes) for x in lazy), len(lazy))
    try:
        for name, value in feeds.items():
            hand.put(name, value, spill=False)  # the samples themselves: in memory already
        for b in blocks:
            prefetch(b.weights)
            weights = {x: whole_value(values[x], headers[x]) for x in b.weights if x in values and not b.rows}
            _advance(progress, b.weights, values)
            lap("weights")
            if b.rows:
                outs = sliced_run(graph, b, model, values, hand, make_session, release, lap)
                run.rss = _most(run.rss, resident_bytes())
            else:
                sess = make_session(block_model(model, graph, b, hand.values), weights or None)
                lap("session")
                outs = sess.run(b.outputs, {x: hand.values[x] for x in b.inputs}) if b.outputs else []
                lap("run")
                run.rss = _most(run.rss, resident_bytes())
                del sess
            for name, value in zip(b.outputs, outs):
                hand.put(name, value)
            del weights, outs
            release()
            hand.keep_only(graph.last, b.stop)
        out = {o: _output(hand, o, model, values) for o in graph.outputs}
        run.handed_on, run.spilled = hand.most, hand.spilled
        return out
    finally:
        hand.close()
        if lazy:
            progress.finish()


def _most(a: int | None, b: int | None) -> int | None:
    return a if b is None else max(a or 0, b)


def row_slabs(value: object, header: onnx.TensorProto, rows: int) -> Iterator[tuple[int, np.ndarray]]:
    """(first row, rows x K array) of a 2-D weight, `rows` at a time: views of a mapped array, or a computed
    tensor's chunks gathered into one reused buffer (use each slab before asking for the next)."""
    n, k = (int(d) for d in header.dims)
    if not isinstance(value, LazyTensor) or value.file_range() is not None:
        arr = value.array() if isinstance(value, LazyTensor) else np.asarray(value)
        for lo in range(0, n, rows):
            yield lo, arr[lo : lo + rows]
        return
    buf = np.empty(min(rows, n) * k, dtype=np_dtype(header.data_type))
    fill = lo = 0
    for chunk in value.iter_chunks(min(buf.nbytes, PIECE_BYTES)):
        at = 0
        while at < chunk.size:
            take = min(chunk.size - at, buf.size - fill)
            buf[fill : fill + take] = chunk[at : at + take]
            fill, at = fill + take, at + take
            if fill == buf.size:
                yield lo, buf.reshape(-1, k)
                lo, fill = lo + buf.size // k, 0
    if fill:
        yield lo, buf[:fill].reshape(-1, k)


def sliced_run(
    graph: cuts.Graph,
    b: cuts.Block,
    model: onnx.ModelProto,
    values: dict,
    hand: Handoff,
    make_session: Callable,
    release: Callable[[], None],
    lap: Callable[[str], None],
) -> list[np.ndarray]:
    """A Gemm too large for one session (cuts.sliced_gemm), run on slabs of its weight's rows: each slab's
    output units are computed by the same kernel over the same values as in the whole node, and the
    slabs' outputs are joined along the unit axis."""
    node = graph.nodes[b.start]
    headers = {t.name: t for t in model.graph.initializer}
    a, w, c_name = node.input[0], node.input[1], (node.input[2] if len(node.input) > 2 else "")
    c = None
    if c_name:
        c = whole_value(values[c_name], headers[c_name]) if c_name in values else tensor_array(headers[c_name])
    pieces = []
    source = values[w] if w in values else tensor_array(headers[w])
    for lo, slab in row_slabs(source, headers[w], b.rows):
        lap("weights")
        feeds = {a: hand.values[a], w: slab}
        if c is not None:
            feeds[c_name] = c if c.size == 1 else c.reshape(-1)[lo : lo + len(slab)]
        part = cuts.Block(b.start, b.stop, inputs=list(feeds), outputs=[node.output[0]])
        sess = make_session(block_model(model, graph, part, feeds), None)  # the slab is an input, not a weight
        lap("session")
        pieces.append(sess.run(part.outputs, feeds)[0])
        lap("run")
        del sess
        release()
    return [np.concatenate(pieces, axis=-1)] if b.outputs else []


def _advance(progress: Progress, names: list[str], values: dict) -> None:
    for x in names:
        if isinstance(values.get(x), LazyTensor):
            progress.advance(int(values[x].nbytes))
            progress.tensor_done(x)


def _output(hand: Handoff, name: str, model: onnx.ModelProto, values: dict) -> np.ndarray:
    """A graph output: as a block made it (read back into memory if it was spilled), or an initializer."""
    if name in hand.values:
        v = hand.values[name]
        return np.array(v) if isinstance(v, np.memmap) else v
    if name in values:
        return np.array(values[name])
    for t in model.graph.initializer:
        if t.name == name:
            return onnx.numpy_helper.to_array(t)
    raise SurgeryError(f"verification in bounded memory: no block makes the output {name!r}")
