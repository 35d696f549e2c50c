"""Where a graph can be cut into a chain of blocks that run one after the other.

A position between two nodes (in topological order) is a cut when few activations cross it:
the tensors made before it and read after it (between layers, between transformer blocks: the
residual stream and a mask or two). Constants are not activations: initializers are loaded by
each block that reads them, Constant nodes are repeated in each block that reads them. The
blocks are packed greedily, as many cuts apart as the weights of one block allow, which is the
fewest blocks for the budget."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import onnx

from .errors import SurgeryError
from .io import tensor_nbytes
from .io.tensors import outer_reads, subgraphs

MAX_LIVE = 8  # activations that may cross a cut: more, and the position is not one
SLAB_MIN_ROWS = 512  # a Gemm run in slabs of its weight rows: no slab narrower (see slab_rows)
MARGIN_SHARE = 16  # 1/16 of the memory allowed is kept for activations and onnxruntime's own buffers


def capacity(budget: int) -> int:
    """Bytes of weights one block may read within `budget` bytes of memory."""
    return budget - budget // MARGIN_SHARE


def needed(weight_bytes: int) -> int:
    """The least budget whose capacity holds `weight_bytes`."""
    n = -(-weight_bytes * MARGIN_SHARE // (MARGIN_SHARE - 1))
    while capacity(n) < weight_bytes:
        n += 1
    return n


class NoCutError(SurgeryError):
    """No chain of blocks fits the memory allowed (exit code 2, nothing written)."""


@dataclass
class Block:
    """Nodes [start, stop) of the topological order, the initializers they read and what they hand on."""

    start: int
    stop: int
    weights: list[str] = field(default_factory=list)  # initializers read (in the graph's order)
    weight_bytes: int = 0
    consts: list[int] = field(default_factory=list)  # Constant nodes outside [start, stop) the block reads
    inputs: list[str] = field(default_factory=list)  # activations it reads from earlier blocks or the feeds
    outputs: list[str] = field(default_factory=list)  # activations it makes that are read later
    rows: int = 0  # a Gemm too large for one session: run on slabs of this many weight rows (sliced_gemm)


def subgraph_reads(node: onnx.NodeProto) -> set[str]:
    """Names a node's subgraphs (If, Loop, Scan bodies) read from the enclosing graph."""
    return {x for g in subgraphs(node) for x in outer_reads(g)}


def reads(node: onnx.NodeProto) -> list[str]:
    """Every name a node reads, its subgraphs' outer references included, each once."""
    return list(dict.fromkeys([x for x in node.input if x] + sorted(subgraph_reads(node))))


def topological(nodes: list[onnx.NodeProto], known: set[str]) -> list[int]:
    """The nodes' order: the file's where it is topological (the spec asks for it), else a stable sort."""
    made = set(known)
    for n in nodes:
        if not all(x in made for x in reads(n)):
            break
        made.update(n.output)
    else:
        return list(range(len(nodes)))
    producer = {o: k for k, n in enumerate(nodes) for o in n.output}
    order, done, waiting = [], set(), list(range(len(nodes)))
    while waiting:
        ready = [k for k in waiting if all(producer.get(x) in done or x not in producer for x in reads(nodes[k]))]
        if not ready:
            raise SurgeryError("the graph has a cycle; it cannot be cut into blocks")
        order.extend(ready)
        done.update(ready)
        waiting = [k for k in waiting if k not in done]
    return order


def node_label(nodes: list[onnx.NodeProto], k: int) -> str:
    n = nodes[k]
    return repr(n.name) if n.name else f"{n.op_type} #{k}"


class Graph:
    """The facts the cuts need about one graph, in topological order."""

    def __init__(self, model: onnx.ModelProto, sizes: dict[str, int]):
        g = model.graph
        self.inits = {t.name: sizes.get(t.name, tensor_nbytes(t)) for t in g.initializer}
        self.dims = {t.name: [int(d) for d in t.dims] for t in g.initializer}
        self.inits.update({t.values.name: tensor_nbytes(t.values) for t in g.sparse_initializer})
        feeds = [i.name for i in g.input if i.name not in self.inits]
        order = topological(list(g.node), set(self.inits) | set(feeds))
        self.nodes = [g.node[k] for k in order]
        self.outputs = [o.name for o in g.output]
        self.const_of = {  # Constant node outputs (not graph outputs) -> node position: repeated, not handed on
            o: k for k, n in enumerate(self.nodes) if n.op_type == "Constant" and not n.input for o in n.output
        }
        for o in self.outputs:
            self.const_of.pop(o, None)
        self.reads = [reads(n) for n in self.nodes]
        end = len(self.nodes)
        # where each activation is made (-1: a feed), and the last position that reads it (graph outputs: the end)
        self.made = {**{x: -1 for x in feeds}, **{o: k for k, n in enumerate(self.nodes) for o in n.output if o}}
        self.last = {x: k for k, names in enumerate(self.reads) for x in names if self.is_activation(x)}
        self.last.update({o: end for o in self.outputs if self.is_activation(o)})

    def is_activation(self, name: str) -> bool:
        return name in self.made and name not in self.const_of and name not in self.inits

    def live_counts(self) -> list[int]:
        """Activations crossing each position 0..len(nodes): made before it, read at or after it."""
        change = np.zeros(len(self.nodes) + 2, dtype=np.int64)  # activations born minus those dead, per position
        for x, k in self.made.items():
            if x in self.last and self.last[x] > k:
                change[k + 1] += 1
                change[self.last[x] + 1] -= 1
        return np.cumsum(change)[: len(self.nodes) + 1].tolist()

    def weights(self, start: int, stop: int) -> set[str]:
        return {x for k in range(start, stop) for x in self.reads[k] if x in self.inits}

    def block(self, start: int, stop: int) -> Block:
        b = Block(start, stop)
        names: dict[str, None] = {}
        consts: dict[int, None] = {}
        for k in range(start, stop):
            for x in self.reads[k]:
                if x in self.inits:
                    names[x] = None
                elif x in self.const_of and not start <= self.const_of[x] < stop:
                    consts[self.const_of[x]] = None
                elif self.is_activation(x) and self.made[x] < start and x not in b.inputs:
                    b.inputs.append(x)
        b.weights = list(names)
        b.weight_bytes = sum(self.inits[x] for x in b.weights)
        b.consts = sorted(consts)
        b.outputs = [x for x, k in self.made.items() if start <= k < stop and self.last.get(x, -1) >= stop]
        return b

    def held_bytes(self, b: Block) -> int:
        """The weight bytes in memory while the block runs (a sliced Gemm: one slab of its rows)."""
        w = sliced_gemm(self, b.start) if b.rows else None
        if w is None:
            return b.weight_bytes
        return b.weight_bytes - self.inits[w] + b.rows * (self.inits[w] // self.dims[w][0])

    def describe(self, b: Block) -> str:
        first, last = node_label(self.nodes, b.start), node_label(self.nodes, b.stop - 1)
        span = first if b.stop - b.start == 1 else f"{first} .. {last}, {b.stop - b.start} nodes"
        return f"nodes {b.start}-{b.stop - 1} ({span})"


def sliced_gemm(graph: Graph, k: int) -> str | None:
    """The weight of a node whose output units can run in slabs: a Gemm with transB=1 (torch's layout:
    a slab of B's rows is a slab of output units, each computed as in the whole node) reading B and
    C (none, one value, or one per unit) from initializers and A from an activation."""
    n = graph.nodes[k]
    if n.op_type != "Gemm" or len(n.input) < 2 or not graph.is_activation(n.input[0]):
        return None
    trans_b = next((a.i for a in n.attribute if a.name == "transB"), 0)
    w = n.input[1]
    if trans_b != 1 or w not in graph.inits or len(graph.dims[w]) != 2 or graph.dims[w][0] < 2:
        return None
    c = n.input[2] if len(n.input) > 2 else ""
    if c and (c not in graph.inits or int(np.prod(graph.dims[c])) not in (1, graph.dims[w][0])):
        return None
    return w


def slab_rows(n: int, fit: int) -> int:
    """Rows per slab of an n-row weight when `fit` rows fit at a time: the slabs made even, and 0 when they
    would be narrower than SLAB_MIN_ROWS (onnxruntime's kernels step through a narrow output with other
    strides, which rounds differently; from SLAB_MIN_ROWS on a slab's units are the whole node's to the bit)."""
    if fit < 1:
        return 0
    rows = -(-n // -(-n // fit))
    return rows if rows >= SLAB_MIN_ROWS else 0


def gib(n: int, up: bool = False) -> str:
    """Bytes as people read them: 1.06 GiB, 512 MiB, 20 KiB (up: rounded up, for a least amount)."""
    for unit, size in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{math.ceil(n / size * 100) / 100:.2f} {unit}" if up else f"{n / size:.3g} {unit}"
    return f"{n} B"


def plan_chain(graph: Graph, budget: int) -> list[Block]:
    """The fewest blocks, cut where few activations cross, each reading at most `capacity` bytes of
    weights; NoCutError naming the first stretch between two cuts that does not fit."""
    cap = capacity(budget)
    counts = graph.live_counts()
    end = len(graph.nodes)
    blocks: list[Block] = []
    start = prev = 0
    held: set[str] = set()  # the weights of nodes [start, prev)
    held_bytes = 0
    for p in [q for q in range(1, end) if counts[q] <= MAX_LIVE] + [end]:
        more = graph.weights(prev, p) - held
        if held_bytes + sum(graph.inits[x] for x in more) > cap and prev > start:
            blocks.append(graph.block(start, prev))
            start, held, held_bytes = prev, set(), 0
            more = graph.weights(start, p)
        held |= more
        held_bytes += sum(graph.inits[x] for x in more)
        w = sliced_gemm(graph, start) if held_bytes > cap and p == start + 1 else None
        if w is not None:  # one Gemm: in slabs of its rows, as many as fit beside its other weights
            rows = slab_rows(
                graph.dims[w][0], (cap - held_bytes + graph.inits[w]) // (graph.inits[w] // graph.dims[w][0])
            )
            if rows:
                blocks.append(graph.block(start, p))
                blocks[-1].rows = int(rows)
                start = prev = p
                held, held_bytes = set(), 0
                continue
        if held_bytes > cap:  # the stretch between two neighbouring cuts alone does not fit
            b = graph.block(start, p)
            need = gib(needed(b.weight_bytes), up=True)
            raise NoCutError(
                f"verification in bounded memory: the block of {graph.describe(b)} reads {gib(b.weight_bytes)} "
                f"of weights and needs {need} with its activations, more than the {gib(budget)} allowed, "
                f"and has no cut inside it; allow at least {need} (--max-memory, max_memory=) or use --no-verify"
            )
        prev = p
    if start < end or not blocks:
        blocks.append(graph.block(start, end))
    return blocks
