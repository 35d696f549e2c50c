"""A read-only index over one ONNX graph: producers, consumers, constants, shapes, order."""

from __future__ import annotations

import heapq
from collections import defaultdict
from collections.abc import Iterable, Mapping
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
import onnx
from onnx import numpy_helper

from .attributes import attr as attr  # read by the layer kinds and rules from here
from .errors import SurgeryError
from .io import model_shell, tensor_header

T = TypeVar("T")
_SMALL = 4096  # initializers up to this many bytes keep their data for shape inference
FLOAT_TYPES = (onnx.TensorProto.FLOAT, onnx.TensorProto.DOUBLE, onnx.TensorProto.FLOAT16, onnx.TensorProto.BFLOAT16)


def tensor_array(tensor: onnx.TensorProto) -> np.ndarray:
    """The tensor's values without copying raw bytes where possible (read-only view)."""
    if tensor.HasField("raw_data") and tensor.data_type not in (onnx.TensorProto.STRING,):
        dtype = onnx.helper.tensor_dtype_to_np_dtype(tensor.data_type)
        if tensor.data_type == onnx.TensorProto.BFLOAT16:
            return numpy_helper.to_array(tensor)
        return np.frombuffer(tensor.raw_data, dtype=dtype).reshape(tuple(tensor.dims))
    return numpy_helper.to_array(tensor)


def _skeleton(model: onnx.ModelProto) -> onnx.ModelProto:
    """The model without large tensor payloads: cheap to copy, check and shape-infer."""
    sk = model_shell(model, ("initializer", "sparse_initializer"))
    for init in model.graph.initializer:
        t = sk.graph.initializer.add()
        if init.ByteSize() <= _SMALL:
            t.CopyFrom(init)
        else:
            t.CopyFrom(tensor_header(init))
            t.raw_data = b""
    return sk


def _dims(type_proto) -> list | None:
    if not type_proto.HasField("tensor_type") or not type_proto.tensor_type.HasField("shape"):
        return None
    return [
        int(d.dim_value) if d.HasField("dim_value") else (d.dim_param or None) for d in type_proto.tensor_type.shape.dim
    ]


@dataclass
class Findings:
    """What the exporter normalisations (onnx_surgery.normalise) found in one graph, for layer finding."""

    # node index -> layer id from the exporter's module scopes; outranks ids derived from names
    scoped_ids: dict[int, str] = field(default_factory=dict)
    # weight -> the module its name gives ('fc1.weight' -> 'fc1'); after scopes, before node names
    param_modules: dict[str, str] = field(default_factory=dict)
    # node index -> layer id the exporter's name of a fused node implies; used when names give none
    named_ids: dict[int, str] = field(default_factory=dict)
    # MatMul output -> output of the Reshape between that MatMul and its bias Add (a Tensordot)
    tensordot: dict[str, str] = field(default_factory=dict)
    # Transpose output -> the 2-D weight it transposes at run time for a MatMul (normalise/transposed.py)
    transposed: dict[str, str] = field(default_factory=dict)
    # Gather output -> the tensor a strided view of it reads unchanged (normalise/strided.py)
    views: dict[str, str] = field(default_factory=dict)
    # pass name -> what it found, one line each (passes that found nothing are absent)
    by_pass: dict[str, list[str]] = field(default_factory=dict)


class GraphIndex:
    def __init__(self, model: onnx.ModelProto, where: str = "model", data=None):
        self.model = model
        self.where = where
        self.data = data  # io.MappedData: memory-mapped values of large initializers, or None
        graph = model.graph
        self.graph = graph
        self.inits: dict[str, onnx.TensorProto] = {}
        for t in graph.initializer:
            if t.name in self.inits:
                raise SurgeryError(f"{where}: initializer {t.name!r} is defined twice")
            self.inits[t.name] = t
        self.input_names = [i.name for i in graph.input if i.name not in self.inits]
        self.output_names = [o.name for o in graph.output]
        self.producer: dict[str, int] = {}
        self.consumers: dict[str, list[int]] = defaultdict(list)
        self.constants: dict[str, onnx.TensorProto] = dict(self.inits)
        for k, node in enumerate(graph.node):
            for out in node.output:
                if not out:
                    continue
                if out in self.producer or out in self.inits or out in self.input_names:
                    raise SurgeryError(
                        f"{where}: tensor {out!r} is produced twice (node {node.name or node.op_type!r})"
                    )
                self.producer[out] = k
            for inp in node.input:
                if inp:
                    self.consumers[inp].append(k)
            if node.op_type == "Constant" and node.domain in ("", "ai.onnx"):
                for at in node.attribute:
                    if at.name == "value" and at.type == onnx.AttributeProto.TENSOR:
                        self.constants[node.output[0]] = at.t
        # trainable tensors: the initializers and what the exporter normalisations add (normalise/)
        self.weights: dict[str, onnx.TensorProto] = dict(self.inits)
        self.weight_alias: dict[str, str] = {}  # another name of a weight -> the weight it reads
        self.found = Findings()  # filled by onnx_surgery.normalise.normalise
        self.order = self._topological_order()
        self.shapes, self.elem_types = self._infer_shapes()
        self._const_cache: dict[str, np.ndarray] = {}

    def _topological_order(self) -> list[int]:
        """Kahn's algorithm, smallest index first: the stored order when it is already valid."""
        known = set(self.input_names) | set(self.inits) | {""}
        indeg = {}
        for k, node in enumerate(self.graph.node):
            need = 0
            for name in node.input:
                if name in known:
                    continue
                if name not in self.producer:
                    raise SurgeryError(
                        f"{self.where}: node {node.name or node.op_type!r} reads {name!r}, which nothing produces"
                    )
                need += 1
            indeg[k] = need
        ready = [k for k, d in indeg.items() if d == 0]
        heapq.heapify(ready)
        order = []
        while ready:
            k = heapq.heappop(ready)
            order.append(k)
            for out in self.graph.node[k].output:
                for j in self.consumers.get(out, ()):
                    indeg[j] -= 1
                    if indeg[j] == 0:
                        heapq.heappush(ready, j)
        if len(order) != len(self.graph.node):
            stuck = next(self.graph.node[k] for k, d in indeg.items() if d > 0)
            raise SurgeryError(f"{self.where}: the graph has a cycle (through node {stuck.name or stuck.op_type!r})")
        return order

    def _infer_shapes(self):
        sk = _skeleton(self.model)
        try:
            inferred = onnx.shape_inference.infer_shapes(sk, data_prop=True)
        except Exception:  # a model onnx cannot infer still gets the shapes it declares
            inferred = sk
        shapes, types = {}, {}
        g = inferred.graph
        for vi in list(g.input) + list(g.value_info) + list(g.output):
            d = _dims(vi.type)
            if d is not None:
                shapes[vi.name] = d
            types[vi.name] = vi.type.tensor_type.elem_type
        for name, t in self.inits.items():
            shapes[name] = [int(x) for x in t.dims]
            types[name] = t.data_type
        for name, t in self.constants.items():
            shapes.setdefault(name, [int(x) for x in t.dims])
        return shapes, types

    def add_weight(self, name: str, tensor: onnx.TensorProto, alias_of: str | None = None) -> None:
        """Count a tensor that is not an initializer as trainable in this view (the model is unchanged):
        a Constant's output, or, with `alias_of`, another name that reads that weight."""
        self.weights[name] = tensor
        if alias_of is not None:
            self.weight_alias[name] = alias_of

    # -- queries -------------------------------------------------------------
    def node(self, k: int) -> onnx.NodeProto:
        return self.graph.node[k]

    def shape(self, name: str) -> list | None:
        return self.shapes.get(name)

    def const(self, name: str) -> np.ndarray | None:
        """Value of an initializer or Constant output, else None."""
        if not name or name not in self.constants:
            return None
        if name not in self._const_cache:
            self._const_cache[name] = self.array(name) if name in self.inits else tensor_array(self.constants[name])
        return self._const_cache[name]

    def is_const(self, name: str) -> bool:
        return bool(name) and name in self.constants

    def _mapped(self, name: str) -> str | None:
        """The memory-mapped initializer a weight (or an alias of one) reads, or None."""
        src = self.weight_alias.get(name, name)
        return src if self.data is not None and src in self.data else None

    def array(self, name: str) -> np.ndarray:
        """Values of a weight (initializer, Constant or alias), memory-mapped where the model was loaded so."""
        src = self._mapped(name)
        if src is not None and src in self.inits:
            return self.data[src]
        return tensor_array(self.weights[name])

    def prefetch(self, name: str) -> None:
        """Start reading a memory-mapped weight ahead of its use."""
        if (src := self._mapped(name)) is not None:
            self.data.prefetch(src)

    def file_range(self, name: str):
        """(file, offset, length) of a memory-mapped weight's bytes, or None."""
        src = self._mapped(name)
        return None if src is None else self.data.file_range(src)

    def release(self, name: str) -> None:
        """Drop the pages of a memory-mapped weight from the process (they are read again if needed)."""
        if (src := self._mapped(name)) is not None:
            self.data.release(src)

    def reach(self, start: Iterable[str], stops: Mapping[int, T], skip: AbstractSet[str]) -> tuple[set[T], set[str]]:
        """Walk forward from the tensors `start` through what reads them, passing no op in `skip` (ops that
        read shapes, not values): (the values in `stops` of the nodes the walk stops at, the graph outputs
        it reaches)."""
        outputs = set(self.output_names)
        found: set[T] = set()
        ports: set[str] = set()
        seen: set[str] = set()
        stack = list(start)
        while stack:
            t = stack.pop()
            if t in seen:
                continue
            seen.add(t)
            if t in outputs:
                ports.add(t)
            for j in self.consumers.get(t, ()):
                if j in stops:
                    found.add(stops[j])
                elif self.node(j).op_type not in skip:
                    stack.extend(o for o in self.node(j).output if o)
        return found, ports

    def first_input(self, name: str) -> str | None:
        """The first input of the node producing `name`; None for a graph input, an initializer, or a
        node without inputs (a Constant): every walk back up the graph stops there."""
        k = self.producer.get(name)
        if k is None:
            return None
        node = self.graph.node[k]
        return node.input[0] if node.input else None

    def node_label(self, k: int) -> str:
        n = self.graph.node[k]
        return f"{n.op_type} node {n.name!r}" if n.name else f"{n.op_type} node #{k}"
