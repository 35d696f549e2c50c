"""Framework-free helpers shared by the converters (onnx and numpy only).

Every exported file carries the parameter map ``onnx_surgery.param_map``: how each framework
tensor became an initializer, so that ``load_weights`` can read it back.  Its schema, with the
other metadata keys of the annotation contract, is in ``onnx_surgery/contract.py``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import onnx
from onnx import numpy_helper

from onnx_surgery import options as _options
from onnx_surgery.contract import FROM_NAME, LAYER_ID, LAYER_ID_FROM, PARAM_MAP_FORMAT, PARAM_MAP_KEY, units_key

from . import ConversionError

# ops whose constant inputs are trainable tensors (the DESIGN.md "layer" list)
TRAINABLE_OPS = {
    "Gemm": (1, 2),
    "MatMul": (0, 1),
    "Conv": (1, 2),
    "ConvTranspose": (1, 2),
    "LSTM": (1, 2, 3),
    "GRU": (1, 2, 3),
    "RNN": (1, 2, 3),
    "BatchNormalization": (1, 2, 3, 4),
    "LayerNormalization": (1, 2),
    "InstanceNormalization": (1, 2),
    "Gather": (0,),
    "Add": (0, 1),  # a learned table added to activations (positions)
}

# torch gate order i,f,g,o -> ONNX i,o,f,c ; Keras i,f,c,o -> ONNX i,o,f,c
LSTM_GATE_PERM = [0, 3, 1, 2]
# torch GRU r,z,n -> ONNX z,r,h
TORCH_GRU_GATE_PERM = [1, 0, 2]
# Keras GRU z,r,h -> ONNX z,r,h
KERAS_GRU_GATE_PERM = [0, 1, 2]
RNN_GATES = {"LSTM": 4, "GRU": 3, "RNN": 1}


# --------------------------------------------------------------------------
# metadata
# --------------------------------------------------------------------------


def set_meta(props: Any, key: str, value: str) -> None:
    """Set ``key`` in a repeated StringStringEntryProto (model or node)."""
    for entry in props:
        if entry.key == key:
            entry.value = value
            return
    entry = props.add()
    entry.key = key
    entry.value = value


def get_meta(props: Any, key: str) -> str | None:
    for entry in props:
        if entry.key == key:
            return entry.value
    return None


def load_model(path_or_model: Any) -> onnx.ModelProto:
    """An ONNX ModelProto from a path, bytes, a ModelProto (not copied) or the Result of
    onnx_surgery.surgery (its model): the one contract of every converter's load_weights."""
    from onnx_surgery.api import Result

    if isinstance(path_or_model, Result):
        return path_or_model.model
    if isinstance(path_or_model, onnx.ModelProto):
        return path_or_model
    if isinstance(path_or_model, (bytes, bytearray)):
        return onnx.load_from_string(bytes(path_or_model))
    if isinstance(path_or_model, (str, os.PathLike)):
        path = os.fspath(path_or_model)
        if not os.path.exists(path):
            raise ConversionError(f"ONNX file not found: {path}")
        return onnx.load(path)
    raise ConversionError(
        f"expected an ONNX path, an onnx.ModelProto or the Result of onnx_surgery.surgery, "
        f"got {type(path_or_model).__name__}"
    )


def save_model(model: onnx.ModelProto, path: Any) -> None:
    """Save atomically; tensors go to external data only above protobuf's 2 GB."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    if model.ByteSize() > 2_000_000_000:
        location = os.path.basename(path) + ".data"
        onnx.save_model(model, tmp, save_as_external_data=True, all_tensors_to_one_file=True, location=location)
    else:
        onnx.save_model(model, tmp)
    os.replace(tmp, path)


def write_param_map(model: onnx.ModelProto, framework: str, entries: list[dict], **extra: Any) -> None:
    doc = {"format": PARAM_MAP_FORMAT, "framework": framework, **extra, "params": entries}
    set_meta(model.metadata_props, PARAM_MAP_KEY, json.dumps(doc))


def read_param_map(model: onnx.ModelProto, framework: str, reference: Any = None) -> list[dict]:
    """The param-map entries of ``model`` (or of ``reference`` when given)."""
    source = model if reference is None else reference
    if isinstance(source, Mapping):
        doc = dict(source)
    else:
        if not isinstance(source, onnx.ModelProto):
            source = load_model(source)
        raw = get_meta(source.metadata_props, PARAM_MAP_KEY)
        if raw is None:
            raise ConversionError(
                f"the ONNX model has no '{PARAM_MAP_KEY}' metadata; export the model with "
                f"onnx_surgery.converters.{framework}.export, or pass param_map= (the exported new model)"
            )
        try:
            doc = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise ConversionError(f"'{PARAM_MAP_KEY}' is not valid JSON: {exc}") from None
    if isinstance(doc, list):  # tolerate a bare list of entries
        doc = {"framework": framework, "params": doc}
    got = doc.get("framework", framework)
    if got != framework:
        raise ConversionError(
            f"the parameter map was written by the {got} converter, not {framework}; use onnx_surgery.converters.{got}.load_weights"
        )
    params = doc.get("params")
    if not isinstance(params, list):
        raise ConversionError(f"'{PARAM_MAP_KEY}' has no 'params' list")
    return params


# --------------------------------------------------------------------------
# keyword checks, before any export or load starts (onnx_surgery.options, raising ConversionError)


def check_flag(value: Any, name: str) -> bool:
    return _options.flag(value, name, error=ConversionError)


def check_names(values: Any, name: str) -> list[str] | None:
    """None, or distinct non-empty graph input/output names."""
    return None if values is None else _options.names(values, name, error=ConversionError)


def check_units(units: Any, name: str = "units=") -> None:
    """A mapping of graph input/output names to lists of distinct ids (the model checks the rest)."""
    if units is None:
        return
    if not isinstance(units, Mapping):
        raise ConversionError(f"{name} must be a mapping of tensor names to unit ids, got {type(units).__name__}")
    for tensor, ids in units.items():
        check_ids(ids, f"{name} {tensor!r}")


def check_ids(ids: Any, name: str) -> list[str]:
    if isinstance(ids, (str, bytes)) or not isinstance(ids, Iterable):
        raise ConversionError(f"{name} must be a list of ids, got {ids!r}")
    return _options.names([str(i) for i in ids], name, error=ConversionError)


def check_opset(value: Any, name: str, *, optional: bool = False) -> int | None:
    """An opset onnx knows: an integer from 7 to onnx's newest."""
    if value is None and optional:
        return None
    newest = onnx.defs.onnx_opset_version()
    n = _options.integer(value, name, minimum=7, error=ConversionError)
    if n > newest:
        raise ConversionError(f"{name}{n}: this onnx knows opsets up to {newest}")
    return n


def write_units(model: onnx.ModelProto, units: Mapping[str, Sequence[Any]] | None) -> None:
    """``onnx_surgery.units.<tensor>`` = JSON list of strings, for graph inputs/outputs."""
    if not units:
        return
    names = [v.name for v in model.graph.input] + [v.name for v in model.graph.output]
    for tensor, ids in units.items():
        if tensor not in names:
            raise ConversionError(
                f"units given for '{tensor}', which is not a graph input or output (graph has {names})"
            )
        if isinstance(ids, (str, bytes)) or not isinstance(ids, Iterable):
            raise ConversionError(f"units for '{tensor}' must be a list of ids, got {ids!r}")
        ids = [str(i) for i in ids]
        width = _feature_width(model, tensor)
        if width is not None and width != len(ids):
            raise ConversionError(f"{len(ids)} units given for '{tensor}', whose feature axis has {width}")
        if len(set(ids)) != len(ids):
            dup = next(i for i in ids if ids.count(i) > 1)
            raise ConversionError(f"units for '{tensor}' repeat the id '{dup}'")
        set_meta(model.metadata_props, units_key(tensor), json.dumps(ids))


def _feature_width(model: onnx.ModelProto, tensor: str) -> int | None:
    """The last axis of a rank-2 graph input/output (batch, features), else None."""
    for vi in list(model.graph.input) + list(model.graph.output):
        if vi.name == tensor:
            dims = vi.type.tensor_type.shape.dim
            if len(dims) == 2 and dims[1].HasField("dim_value"):
                return int(dims[1].dim_value)
    return None


# --------------------------------------------------------------------------
# graph helpers
# --------------------------------------------------------------------------


def rename_tensor(graph: onnx.GraphProto, old: str, new: str) -> None:
    """Rename a value everywhere in ``graph`` (and its subgraphs' outer references)."""
    if old == new:
        return

    def fix(g: onnx.GraphProto) -> None:
        for node in g.node:
            for i, name in enumerate(node.input):
                if name == old:
                    node.input[i] = new
            for i, name in enumerate(node.output):
                if name == old:
                    node.output[i] = new
            for attr in node.attribute:
                if attr.type == onnx.AttributeProto.GRAPH:
                    fix(attr.g)
                elif attr.type == onnx.AttributeProto.GRAPHS:
                    for sub in attr.graphs:
                        fix(sub)
        for coll in (g.input, g.output, g.value_info):
            for v in coll:
                if v.name == old:
                    v.name = new
        for init in g.initializer:
            if init.name == old:
                init.name = new

    fix(graph)


def set_batch_dim(value_info: onnx.ValueInfoProto, axis: int = 0, name: str = "batch") -> None:
    shape = value_info.type.tensor_type.shape
    if len(shape.dim) > axis:
        dim = shape.dim[axis]
        dim.Clear()
        dim.dim_param = name


class InitializerIndex:
    """Find initializers by exact value (dtype, shape and bytes)."""

    def __init__(self, model: onnx.ModelProto) -> None:
        self.arrays: dict[str, np.ndarray] = {}
        self._by_value: dict[tuple, list[str]] = {}
        for init in model.graph.initializer:
            if init.data_type not in (
                onnx.TensorProto.FLOAT,
                onnx.TensorProto.DOUBLE,
                onnx.TensorProto.FLOAT16,
                onnx.TensorProto.BFLOAT16,
            ):
                continue
            arr = numpy_helper.to_array(init)
            self.arrays[init.name] = arr
            self._by_value.setdefault(self._key(arr), []).append(init.name)

    @staticmethod
    def _key(arr: np.ndarray) -> tuple:
        arr = np.ascontiguousarray(arr)
        return (arr.dtype.str, arr.shape, arr.tobytes())

    def find_rows(self, value: np.ndarray) -> list[dict]:
        """Initializers holding a block of rows of ``value`` (``value[a:b]``, or its transpose for a
        2-D block): a packed attention in_proj cut into q/kv blocks, a position table sliced to the
        sequence length. Returns parts ``{"initializer", "start", "stop", "transpose"}`` by start."""
        if value.ndim == 0 or not value.size:
            return []
        rows: dict[bytes, list[tuple[str, bool]]] = {}
        for name, arr in self.arrays.items():
            if arr.dtype != value.dtype or arr.ndim != value.ndim or not arr.size:
                continue
            if arr.shape[1:] == value.shape[1:]:
                rows.setdefault(np.ascontiguousarray(arr[0]).tobytes(), []).append((name, False))
            if arr.ndim == 2 and arr.shape[0] == value.shape[1]:
                rows.setdefault(np.ascontiguousarray(arr[:, 0]).tobytes(), []).append((name, True))
        parts = []
        for a in range(value.shape[0]):
            for name, transposed in rows.get(np.ascontiguousarray(value[a]).tobytes(), ()):
                arr = self.arrays[name].T if transposed else self.arrays[name]
                b = a + arr.shape[0]
                if b <= value.shape[0] and np.array_equal(arr, value[a:b]):
                    parts.append({"initializer": name, "start": a, "stop": b, "transpose": transposed})
        return parts

    def find(self, expected: np.ndarray) -> list[str]:
        for dtype in (None, np.float32):
            arr = expected if dtype is None else expected.astype(dtype)
            names = self._by_value.get(self._key(arr))
            if names:
                return list(names)
        return []


def annotate_layers(model: onnx.ModelProto, init_layer: Mapping[str, str]) -> int:
    """Write ``onnx_surgery.layer_id`` on every trainable node fed by a mapped initializer.

    ``init_layer`` maps initializer name -> layer id.  A MatMul's bias Add gets the
    MatMul's id.  Returns the number of annotated nodes.
    """
    graph = model.graph
    inits = {i.name: i for i in graph.initializer}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    count = 0
    for node in graph.node:
        slots = TRAINABLE_OPS.get(node.op_type)
        if slots is None:
            continue
        layer = None
        for slot in slots:
            if slot < len(node.input) and node.input[slot] in init_layer:
                if node.op_type == "MatMul" and len(inits[node.input[slot]].dims) != 2:
                    continue
                layer = init_layer[node.input[slot]]
                break
        if layer is None:
            continue
        set_meta(node.metadata_props, LAYER_ID, layer)
        set_meta(node.metadata_props, LAYER_ID_FROM, FROM_NAME)
        count += 1
        if node.op_type == "MatMul":
            for nxt in consumers.get(node.output[0], []):
                if nxt.op_type != "Add":
                    continue
                other = [n for n in nxt.input if n != node.output[0]]
                if other and other[0] in init_layer and init_layer[other[0]] == layer:
                    set_meta(nxt.metadata_props, LAYER_ID, layer)
                    set_meta(nxt.metadata_props, LAYER_ID_FROM, FROM_NAME)
                    count += 1
    return count


# --------------------------------------------------------------------------
# transforms
# --------------------------------------------------------------------------


def reorder_gates(x: np.ndarray, perm: Sequence[int], axis: int = 0) -> np.ndarray:
    """Split ``x`` into len(perm) equal blocks along ``axis``; block j of the result
    is block perm[j] of the input."""
    if len(perm) == 1:
        return x
    blocks = np.split(x, len(perm), axis=axis)
    return np.concatenate([blocks[p] for p in perm], axis=axis)


def unorder_gates(x: np.ndarray, perm: Sequence[int], axis: int = 0) -> np.ndarray:
    inverse = list(np.argsort(perm))
    return reorder_gates(x, inverse, axis)


def rnn_block(entry: Mapping[str, Any], value: np.ndarray) -> np.ndarray:
    """The ONNX block (W[d], R[d] or half of B[d]) a framework RNN tensor becomes."""
    perm = entry["gate_perm"]
    if entry["slot"] in ("W", "R"):
        mat = value.T if entry.get("layout") == "in_out" else value
        return reorder_gates(mat, perm, axis=0)
    return reorder_gates(value, perm, axis=0)


def to_onnx(entry: Mapping[str, Any], value: np.ndarray, current: np.ndarray) -> np.ndarray:
    """The initializer array after writing framework tensor ``value`` into it."""
    t = entry["transform"]
    if t == "identity":
        return np.array(value, dtype=current.dtype).reshape(current.shape)
    if t == "transpose":
        return np.ascontiguousarray(value.T).astype(current.dtype)
    if t == "reshape":
        return np.ascontiguousarray(value).reshape(current.shape).astype(current.dtype)
    if t == "permute":
        if "expand" in entry:  # Keras Conv1D run as a 2-D conv: kernel [1, W, I, O]
            value = np.expand_dims(value, entry["expand"])
        return np.ascontiguousarray(value.transpose(entry["perm"])).astype(current.dtype)
    if t == "depthwise":
        return depthwise_to_onnx(value).astype(current.dtype)
    if t == "rnn":
        out = np.array(current, copy=True)
        d = entry["direction"]
        slot = entry["slot"]
        if slot in ("W", "R"):
            out[d] = rnn_block(entry, value)
            return out
        half = out.shape[1] // 2
        perm = entry["gate_perm"]
        if slot == "Wb":
            out[d, :half] = reorder_gates(value, perm)
        elif slot == "Rb":
            out[d, half:] = reorder_gates(value, perm)
        elif slot == "B_sum":
            out[d, :half] = reorder_gates(value, perm)
            out[d, half:] = 0
        elif slot == "B_rows":
            out[d, :half] = reorder_gates(value[0], perm)
            out[d, half:] = reorder_gates(value[1], perm)
        else:
            raise ConversionError(f"unknown rnn slot '{slot}' for {entry['param']}")
        return out
    raise ConversionError(f"unknown transform '{t}' for {entry['param']}")


def from_onnx(entry: Mapping[str, Any], arr: np.ndarray) -> np.ndarray:
    """The framework tensor held by initializer array ``arr`` (inverse of to_onnx)."""
    t = entry["transform"]
    if t == "identity":
        return arr
    if t == "transpose":
        if arr.ndim != 2:
            raise ConversionError(
                f"parameter {entry['param']}: initializer {entry['initializer']} has shape "
                f"{list(arr.shape)}, expected a 2-D matrix"
            )
        return np.ascontiguousarray(arr.T)
    if t == "reshape":  # the framework shape is the entry's
        shape = [int(d) for d in entry["shape"]]
        if int(np.prod(shape)) != arr.size:
            raise ConversionError(
                f"parameter {entry['param']}: initializer {entry['initializer']} holds {arr.size} values, "
                f"the framework tensor {shape} needs {int(np.prod(shape))}"
            )
        return np.ascontiguousarray(arr.reshape(shape))
    if t == "permute":
        perm = entry["perm"]
        if arr.ndim != len(perm):
            raise ConversionError(
                f"parameter {entry['param']}: initializer {entry['initializer']} has rank "
                f"{arr.ndim}, expected {len(perm)}"
            )
        out = arr.transpose(list(np.argsort(perm)))
        if "expand" in entry:
            if out.shape[entry["expand"]] != 1:
                raise ConversionError(
                    f"parameter {entry['param']}: initializer {entry['initializer']} has shape "
                    f"{list(arr.shape)}, expected size 1 on the expanded axis"
                )
            out = np.squeeze(out, axis=entry["expand"])
        return np.ascontiguousarray(out)
    if t == "depthwise":
        return _depthwise_from_onnx(arr, entry)
    if t == "rnn":
        d = entry["direction"]
        slot = entry["slot"]
        perm = entry["gate_perm"]
        if arr.ndim < 2 or d >= arr.shape[0]:
            raise ConversionError(
                f"parameter {entry['param']}: initializer {entry['initializer']} has shape "
                f"{list(arr.shape)}, which has no direction {d}"
            )
        if slot in ("W", "R"):
            block = unorder_gates(arr[d], perm, axis=0)
            return np.ascontiguousarray(block.T if entry.get("layout") == "in_out" else block)
        half = arr.shape[1] // 2
        wb, rb = arr[d, :half], arr[d, half:]
        if slot == "Wb":
            return unorder_gates(wb, perm)
        if slot == "Rb":
            return unorder_gates(rb, perm)
        if slot == "B_sum":
            return unorder_gates(wb + rb, perm)
        if slot == "B_rows":
            return np.stack([unorder_gates(wb, perm), unorder_gates(rb, perm)])
        raise ConversionError(f"unknown rnn slot '{slot}' for {entry['param']}")
    raise ConversionError(f"unknown transform '{t}' for {entry['param']}")


def depthwise_to_onnx(value: np.ndarray) -> np.ndarray:
    # Keras depthwise kernel [*K, I, M] -> ONNX grouped conv weight [I*M, 1, *K]
    *k, i, m = value.shape
    flat = value.reshape(*k, i * m)
    perm = [len(k)] + list(range(len(k)))
    return np.ascontiguousarray(flat.transpose(perm))[:, None]


def _depthwise_from_onnx(arr: np.ndarray, entry: Mapping[str, Any]) -> np.ndarray:
    shape = entry["shape"]
    *k, i, m = shape
    rank = len(k)
    if arr.ndim != rank + 2 or arr.shape[1] != 1:
        raise ConversionError(
            f"parameter {entry['param']}: initializer {entry['initializer']} has shape "
            f"{list(arr.shape)}, not a depthwise weight"
        )
    out_channels = arr.shape[0]
    flat = arr[:, 0]  # [I*M, *K]
    perm = list(range(1, rank + 1)) + [0]
    flat = flat.transpose(perm)  # [*K, I*M]
    i_new = out_channels // m if m else out_channels
    return np.ascontiguousarray(flat.reshape(*flat.shape[:-1], i_new, m))


def rows_value(entry: Mapping[str, Any], arrays: Mapping[str, Any], current: np.ndarray) -> np.ndarray:
    """A framework tensor assembled from the row blocks (``transform: rows``) an export cut it into;
    rows no block covers (a position table's tail) keep ``current``."""
    out = np.array(current, copy=True)
    for part in entry["parts"]:
        if part["initializer"] not in arrays:
            raise ConversionError(
                f"parameter {entry['param']}: initializer '{part['initializer']}' is not in the ONNX model"
            )
        arr = numpy_helper.to_array(arrays[part["initializer"]])
        arr = arr.T if part.get("transpose") else arr
        a = int(part["start"])
        if arr.shape[1:] != out.shape[1:] or a + arr.shape[0] > out.shape[0]:
            raise ConversionError(
                f"parameter {entry['param']} does not fit: ONNX initializer '{part['initializer']}' gives rows "
                f"{a}:{a + arr.shape[0]} of shape {list(arr.shape)}, the model has {list(out.shape)}"
            )
        out[a : a + arr.shape[0]] = arr
    return out


def extract(
    entries: Sequence[Mapping[str, Any]],
    model: onnx.ModelProto,
    *,
    wanted: Mapping[str, tuple[int, ...]],
    strict: bool,
    framework: str,
    currents: Mapping[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Framework values for the entries, validated against ``wanted`` shapes.

    ``wanted`` maps param name -> framework shape of the model being loaded.  Raises
    ConversionError naming the first parameter that is missing or does not fit;
    with ``strict=False`` missing tensors are skipped (shape mismatches still raise).
    """
    arrays = {}
    for init in model.graph.initializer:
        arrays[init.name] = init
    values: dict[str, np.ndarray] = {}
    seen = set()
    for entry in entries:
        name = entry["param"]
        seen.add(name)
        if name not in wanted:
            if strict:
                raise ConversionError(
                    f"parameter {name} of the ONNX parameter map does not exist in the "
                    f"{framework} model (different architecture?)"
                )
            continue
        init_name = entry.get("initializer")
        if init_name is None:
            if strict:
                raise ConversionError(
                    f"parameter {name} was not found in the exported graph "
                    f"({entry.get('reason', 'dropped by the exporter')}); use strict=False to skip it"
                )
            continue
        if init_name not in arrays:
            if strict:
                raise ConversionError(f"parameter {name}: initializer '{init_name}' is not in the ONNX model")
            continue
        if entry.get("transform") == "rows":
            if currents is None or name not in currents:
                raise ConversionError(f"parameter {name} is held in row blocks; this converter cannot load it")
            values[name] = rows_value(entry, arrays, currents[name])
            continue
        arr = numpy_helper.to_array(arrays[init_name])
        value = from_onnx(entry, arr)
        shape = tuple(wanted[name])
        if tuple(value.shape) != shape:
            raise ConversionError(
                f"parameter {name} does not fit: ONNX initializer '{init_name}' gives shape "
                f"{list(value.shape)}, the {framework} model has {list(shape)}"
            )
        for copy in entry.get("transposed_copies", []):
            # one framework tensor: a surgery that gave its tied copies different values cannot load
            if copy in arrays and not np.array_equal(numpy_helper.to_array(arrays[copy]).T, value):
                raise ConversionError(
                    f"parameter {name} is tied: initializers '{init_name}' and '{copy}' (its transpose) "
                    f"no longer hold the same values, so they cannot be loaded into one tensor"
                )
        values[name] = value
    if strict:
        for name in wanted:
            if name not in seen:
                raise ConversionError(
                    f"parameter {name} of the {framework} model has no entry in the ONNX "
                    f"parameter map (different architecture?)"
                )
    return values


def run_onnx(model: onnx.ModelProto, feeds: Mapping[str, np.ndarray]) -> list[np.ndarray]:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    return sess.run(None, dict(feeds))


def compare_outputs(
    expected: Sequence[np.ndarray], got: Sequence[np.ndarray], names: Sequence[str], what: str, tol: float = 1e-4
) -> None:
    for name, ref, out in zip(names, expected, got):
        ref = np.asarray(ref, dtype=np.float64)
        out = np.asarray(out, dtype=np.float64)
        if ref.shape != out.shape:
            raise ConversionError(
                f"{what}: output '{name}' has shape {list(out.shape)} in onnxruntime, "
                f"{list(ref.shape)} in the framework"
            )
        scale = max(1.0, float(np.abs(ref).max()) if ref.size else 1.0)
        diff = float(np.abs(ref - out).max()) if ref.size else 0.0
        if diff > tol * scale:
            raise ConversionError(
                f"{what}: output '{name}' differs from the framework by {diff:.3g} "
                f"(an exporter probably folded a parameter into a constant)"
            )


def unique_values(
    shape: Sequence[int], rng: np.random.Generator, positive: bool = False, dtype: Any = np.float32
) -> np.ndarray:
    """Random values that no other tensor will share (and that are never zero)."""
    if positive:
        arr = rng.uniform(0.5, 1.5, size=tuple(shape))
    else:
        arr = rng.uniform(0.25, 1.0, size=tuple(shape)) * rng.choice([-1.0, 1.0], size=tuple(shape))
    return arr.astype(dtype)


def write_values(
    model: onnx.ModelProto,
    entries: Sequence[Mapping[str, Any]],
    originals: Mapping[str, np.ndarray],
    index: InitializerIndex,
) -> None:
    """Write the original framework values (transformed) into the initializers found for them."""
    work: dict[str, np.ndarray] = {}
    for entry in entries:
        if entry.get("initializer") is None:
            continue
        if entry.get("transform") == "rows":
            value = originals[entry["param"]]
            for part in entry["parts"]:
                block = value[part["start"] : part["stop"]]
                work[part["initializer"]] = np.ascontiguousarray(block.T if part["transpose"] else block).astype(
                    index.arrays[part["initializer"]].dtype
                )
            continue
        for init in [entry["initializer"], *entry.get("copies", [])]:
            current = work.get(init, index.arrays[init])
            work[init] = to_onnx(entry, originals[entry["param"]], current)
        for init in entry.get("transposed_copies", []):
            work[init] = np.ascontiguousarray(originals[entry["param"]].T).astype(index.arrays[init].dtype)
    for init in model.graph.initializer:
        if init.name in work:
            init.CopyFrom(numpy_helper.from_array(np.ascontiguousarray(work[init.name]), init.name))


# --------------------------------------------------------------------------
# parameters sliced at run time (a packed attention in_proj_weight split into q / kv blocks)
# --------------------------------------------------------------------------


def _constant_values(
    graph: onnx.GraphProto, names: Sequence[str], shapes: Mapping[str, list] | None = None
) -> dict[str, np.ndarray] | None:
    """Values of tensors computed from initializers, Constants and the static part of shapes
    (onnx's reference evaluator on that subgraph; a Shape is evaluated with each symbolic dim at
    two values, and the result must not depend on it), or None when it depends on data."""
    from onnx.reference import ReferenceEvaluator

    producer = {o: n for n in graph.node for o in n.output}
    inits = {i.name: i for i in graph.initializer}
    need, nodes, seen, shaped = list(names), [], set(), {}
    while need:
        name = need.pop()
        if not name or name in seen or name in inits:
            continue
        seen.add(name)
        node = producer.get(name)
        if node is None:
            return None
        if (
            node.op_type == "Shape"
            and shapes is not None
            and shapes.get(node.input[0]) is not None
            and len(node.input) == 1
            and not node.attribute
        ):
            shaped[name] = shapes[node.input[0]]
            continue
        if node not in nodes:
            nodes.append(node)
            need.extend(node.input)
    order = [n for n in graph.node if n in nodes]
    used = {i for n in order for i in n.input} | set(names)
    results = []
    for v in (3, 5):
        feeds = [
            numpy_helper.from_array(np.array([d if isinstance(d, int) else v for d in dims], dtype=np.int64), n)
            for n, dims in shaped.items()
        ]
        sub = onnx.helper.make_graph(
            order,
            "fold",
            [],
            [onnx.helper.make_tensor_value_info(n, 0, None) for n in names],
            [inits[i] for i in used if i in inits] + feeds,
        )
        model = onnx.helper.make_model(sub, opset_imports=[onnx.helper.make_opsetid("", 18)])
        try:
            results.append(ReferenceEvaluator(model).run(None, {}))
        except Exception:
            return None
        if not shaped:
            break
    if any(not np.array_equal(a, b) for a, b in zip(results[0], results[-1])):
        return None
    return dict(zip(names, results[0]))


def _static_shapes(model: onnx.ModelProto) -> dict[str, list]:
    try:
        inferred = onnx.shape_inference.infer_shapes(model)
    except Exception:
        inferred = model
    out = {}
    for vi in list(inferred.graph.input) + list(inferred.graph.value_info) + list(inferred.graph.output):
        t = vi.type.tensor_type
        if t.HasField("shape"):
            out[vi.name] = [int(d.dim_value) if d.HasField("dim_value") else "?" for d in t.shape.dim]
    return out


def fold_weight_slices(model: onnx.ModelProto, params: set[str]) -> dict[str, list[dict]]:
    """Replace Slice/Split of a parameter initializer on its first axis (torch's packed
    ``in_proj_weight`` cut into q and kv blocks for cross-attention), and a Transpose of such a
    block, by initializers of their own, so that each projection is a layer. Returns, per source
    initializer, its parts: ``{"initializer", "start", "stop", "transpose"}``."""
    graph = model.graph
    inits = {i.name: i for i in graph.initializer}
    parts: dict[str, list[dict]] = {}
    drop: set[int] = set()
    rename: dict[str, str] = {}
    shapes = None
    for k, node in enumerate(graph.node):
        if (
            node.op_type not in ("Slice", "Split")
            or not node.input
            or node.input[0] not in params
            or node.input[0] not in inits
        ):
            continue
        src = numpy_helper.to_array(inits[node.input[0]])
        shapes = shapes if shapes is not None else _static_shapes(model)
        found = _constant_values(graph, [i for i in node.input[1:] if i], shapes)
        if found is None and any(node.input[1:]):
            continue
        bounds = found if found is not None else {}  # None only when there is nothing to read
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        if node.op_type == "Split":
            if int(attrs.get("axis", 0)) % src.ndim:
                continue
            sizes = bounds[node.input[1]].tolist() if len(node.input) > 1 and node.input[1] else attrs.get("split")
            if sizes is None:
                sizes = [src.shape[0] // len(node.output)] * len(node.output)
            starts = np.cumsum([0] + list(sizes[:-1])).tolist()
            pieces = [(o, int(a), int(a) + int(s)) for o, a, s in zip(node.output, starts, sizes)]
        else:
            ins = list(node.input) + [""] * (5 - len(node.input))
            axes = bounds[ins[3]].tolist() if ins[3] else [0]
            steps = bounds[ins[4]].tolist() if ins[4] else [1]
            if [a % src.ndim for a in axes] != [0] or steps != [1]:
                continue
            a, b, _ = slice(int(bounds[ins[1]][0]), int(bounds[ins[2]][0])).indices(src.shape[0])
            pieces = [(node.output[0], a, b)]
        drop.add(k)
        for out, a, b in pieces:
            name = f"{node.input[0]}[{a}:{b}]"
            graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(src[a:b]), name))
            rename[out] = name
            parts.setdefault(node.input[0], []).append({"initializer": name, "start": a, "stop": b, "transpose": False})
    if not parts:
        return {}
    for node in graph.node:
        for i, name in enumerate(node.input):
            if name in rename:
                node.input[i] = rename[name]
    # a block read through Transpose (x @ w.T): the transposed block is the initializer
    inits = {i.name: i for i in graph.initializer}
    by_name = {p["initializer"]: p for ps in parts.values() for p in ps}
    for k, node in enumerate(graph.node):
        if node.op_type == "Transpose" and node.input[0] in by_name and inits[node.input[0]].dims.__len__() == 2:
            users = [n for n in graph.node if node.input[0] in n.input]
            if len(users) != 1:
                continue
            part = by_name[node.input[0]]
            t = inits[node.input[0]]
            t.CopyFrom(numpy_helper.from_array(np.ascontiguousarray(numpy_helper.to_array(t).T), t.name))
            part["transpose"] = True
            drop.add(k)
            for other in graph.node:
                for i, name in enumerate(other.input):
                    if name == node.output[0]:
                        other.input[i] = t.name
    keep = [n for k, n in enumerate(graph.node) if k not in drop]
    del graph.node[:]
    graph.node.extend(keep)
    used = {i for n in graph.node for i in n.input} | {o.name for o in graph.output}
    for name in list(parts):
        if name not in used:
            graph.initializer.remove(next(i for i in graph.initializer if i.name == name))
    return parts
