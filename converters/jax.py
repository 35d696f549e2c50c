"""JAX / Flax NNX <-> annotated ONNX, through jax2onnx.

``export(module, example_inputs, path, ...)`` converts a Flax NNX module with
``jax2onnx.to_onnx`` (batch axis dynamic, float32) and writes the onnx-surgery
annotations:

* ``onnx_surgery.layer_id`` on every trainable node = the attribute path of the
  module owning the parameter it reads (``fc1``, ``encoder.layers.0.linear``,
  ``attn.query``); a parameter of the exported module itself gets the class name
  (``linear``).
* ``onnx_surgery.units.<tensor>`` from ``units={"obs": [...], "q": [...]}``.
* ``onnx_surgery.param_map``: per NNX variable (``nnx.Param`` -> ``parameter``,
  other float variables such as ``nnx.BatchStat`` -> ``buffer``; the name is the
  state path joined with dots, ``fc1.kernel``) the initializer and the transform:

  - ``identity``: Linear kernel [in, out] read by Gemm (transB=0) as is, biases,
    LayerNorm scale / bias (a LayerNormalization node), BatchNorm scale, bias,
    mean and var (a BatchNormalization node), Embed ``embedding`` table (Gather),
    LSTMCell gate kernels (``ii`` ... ``ho``, one Gemm each: a layer per gate
    and projection, ``cell.ii``).
  - ``rnn``: one step of an OptimizedLSTMCell, ``cell((c, h), x)``, is rewritten
    into one ONNX LSTM node (``converters/flax_lstm.py``; layer id ``cell``):
    ``dense_i.kernel`` [I, 4H] -> W, ``dense_h.kernel`` [H, 4H] -> R (layout
    ``in_out``, gate blocks Flax i, f, g, o -> ONNX i, o, f, c), ``dense_h.bias``
    -> B (``B_sum``).
  - ``permute``: Conv kernel [*K, I, O] (HWIO) -> ONNX [O, I, *K]; Conv reads
    NHWC, so jax2onnx puts a Transpose on each side (``inputs_as_nchw=`` makes
    an image input channels-first, as a torch CNN's).
  - ``reshape``: MultiHeadAttention query / key / value kernels
    [in, heads, head_dim] -> the Gemm's [in, heads*head_dim], out kernel
    [heads, head_dim, out] -> [heads*head_dim, out], biases [heads, head_dim] ->
    [heads*head_dim].

The module is exported in inference mode (``module.eval()``: no dropout, BatchNorm on its
running statistics), its submodules' flags restored afterwards.

How the initializers are found: as in the torch and Keras converters, every
variable is given unique random values while jax2onnx traces (it bakes values in
as constants and would merge equal ones: Flax's zero biases), each initializer is
identified by exact value against the transformed candidates, and the real values
are written into it.  Finally onnxruntime must reproduce the module's outputs on
the example inputs (``check=True``).

Not supported (a ConversionError): ``nnx.RNN`` and other ``scan`` / ``fori_loop``
over time (jax2onnx emits a Loop or Scan, whose layers the core cannot change:
export the cell's step ``cell((c, h), x)`` instead), and whatever jax2onnx cannot
trace.

``load_weights(module, path_or_model)`` puts the initializers back into the
module's state (``nnx.update``), shapes checked first, all or nothing.
"""

from __future__ import annotations

import contextlib
import inspect
import threading
import warnings
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import onnx
from flax import nnx

from . import ConversionError, flax_lstm
from . import _common as C

__all__ = ["export", "load_weights", "ConversionError", "SUPPORTED"]

# what the converter maps (tests cover each); anything else jax2onnx traces to Gemm / Conv /
# LayerNormalization / Gather over these variables may map too
SUPPORTED = (
    "nnx.Linear, nnx.Conv, nnx.LayerNorm, nnx.BatchNorm, nnx.Embed, nnx.MultiHeadAttention, "
    "nnx.LSTMCell / nnx.OptimizedLSTMCell (one step)"
)
_LOOP_OPS = {"Loop", "Scan"}
_LOCK = threading.Lock()


# --------------------------------------------------------------------------
# module state
# --------------------------------------------------------------------------


def _check_module(module: Any) -> None:
    if not isinstance(module, nnx.Module):
        raise ConversionError(f"expected a flax.nnx.Module, got {type(module).__name__}")


def _check_no_scan(module: nnx.Module) -> None:
    """nnx.RNN scans its cell over time: an ONNX Loop at best, whose layers the core cannot change."""
    scans = [".".join(map(str, p)) or "the module" for p, sub in nnx.iter_modules(module) if isinstance(sub, nnx.RNN)]
    if scans:
        raise ConversionError(
            f"{scans[0]} is an nnx.RNN (a scan over time, an ONNX Loop whose layers onnx-surgery cannot change); "
            f"export the cell's step, cell((c, h), x), instead (supported: {SUPPORTED})"
        )


def _variables(module: nnx.Module) -> dict[str, tuple[tuple, nnx.Variable]]:
    """The float variables of the module's state (not its RNG keys and counts) by dotted path."""
    out: dict[str, tuple[tuple, nnx.Variable]] = {}
    for path, var in nnx.to_flat_state(nnx.state(module)):
        if isinstance(var, nnx.RngState):
            continue
        value = var.get_value()
        if not hasattr(value, "dtype") or not jnp.issubdtype(value.dtype, jnp.floating):
            continue
        out[".".join(str(p) for p in path)] = (tuple(path), var)
    return out


def _kind(var: nnx.Variable) -> str:
    return "parameter" if isinstance(var, nnx.Param) else "buffer"


def _np(value: Any) -> np.ndarray:
    return np.array(value, copy=True)


def _assign(module: nnx.Module, values: Mapping[str, np.ndarray]) -> None:
    """Write ``values`` (dotted path -> array) into the module's state, each in its variable's dtype."""
    variables = _variables(module)
    flat = []
    for name, value in values.items():
        path, var = variables[name]
        flat.append((path, var.replace(jnp.asarray(value, dtype=var.get_value().dtype))))
    nnx.update(module, nnx.from_flat_state(flat))


@contextlib.contextmanager
def _randomized(module: nnx.Module, seed: int = 20240613) -> Iterator[dict[str, np.ndarray]]:
    """Give every variable unique values while jax2onnx traces; restore on exit."""
    rng = np.random.default_rng(seed)
    originals = {name: _np(var.get_value()) for name, (_, var) in _variables(module).items()}
    randoms = {
        name: C.unique_values(v.shape, rng, positive=name.endswith("var"), dtype=v.dtype)
        for name, v in originals.items()
    }
    try:
        _assign(module, randoms)
        yield randoms
    finally:
        _assign(module, originals)


# the flags nnx.Module.eval() sets (Dropout, BatchNorm, MultiHeadAttention)
_MODE_FLAGS = ("deterministic", "use_running_average")


@contextlib.contextmanager
def _eval_mode(module: nnx.Module) -> Iterator[None]:
    """Inference mode while exporting (no dropout, BatchNorm on its running statistics, which
    a training-mode forward would also update); each submodule's flags restored on exit."""
    saved = [
        (sub, flag, getattr(sub, flag))
        for _, sub in nnx.iter_modules(module)
        for flag in _MODE_FLAGS
        if hasattr(sub, flag)
    ]
    module.eval()
    try:
        yield
    finally:
        for sub, flag, value in saved:
            setattr(sub, flag, value)


# --------------------------------------------------------------------------
# jax2onnx
# --------------------------------------------------------------------------


@contextlib.contextmanager
def _lean_plugins() -> Iterator[None]:
    """Load only jax2onnx's jax and flax plugins for this export.

    Its first conversion imports every plugin, and the Equinox and example trees build and
    compile models at import time (15-30 s on a CPU).  The flag is restored afterwards, so a
    later jax2onnx call of the user's still loads the rest.  Any other jax2onnx layout: the
    default import.
    """
    try:
        from pathlib import Path

        from jax2onnx.plugins import plugin_system as ps

        before = ps._already_imported_plugins
        root = Path(ps.__file__).parent
    except Exception:  # pragma: no cover - other jax2onnx layouts
        yield
        return
    if not before:
        for sub in ("jax", "flax"):
            ps._import_tree(root / sub, f"jax2onnx.plugins.{sub}")
        ps._already_imported_plugins = True
    try:
        yield
    finally:
        ps._already_imported_plugins = before


def _specs(args: Sequence[np.ndarray], batch_axes: Sequence[int | None]) -> list[jax.ShapeDtypeStruct]:
    """Input specs with a symbolic ``batch`` dimension where asked."""
    (batch,) = jax.export.symbolic_shape("batch")
    specs = []
    for a, ax in zip(args, batch_axes):
        shape: list[Any] = list(a.shape)
        if ax is not None:
            shape[ax] = batch
        specs.append(jax.ShapeDtypeStruct(tuple(shape), a.dtype))
    return specs


def _default_input_names(module: nnx.Module, n: int) -> list[str]:
    try:
        sig = inspect.signature(module.__call__)
        names = [p.name for p in sig.parameters.values() if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    except (TypeError, ValueError):
        names = []
    return names[:n] if len(names) >= n else [f"input_{i}" for i in range(n)]


def _batch_axes(dynamic_batch: Any, names: Sequence[str], args: Sequence[np.ndarray]) -> list[int | None]:
    if dynamic_batch is True:
        return [0 if a.ndim else None for a in args]
    if dynamic_batch is False:
        return [None] * len(args)
    if isinstance(dynamic_batch, Mapping):
        unknown = set(dynamic_batch) - set(names)
        if unknown:
            raise ConversionError(f"dynamic_batch names {sorted(unknown)}, which are not inputs {list(names)}")
        return [dynamic_batch.get(n, 0) for n in names]
    raise ConversionError("dynamic_batch must be True, False or a {input name: axis} mapping")


def _run_jax2onnx(module: nnx.Module, specs: list, names: list[str], outs: list[str], **kw: Any) -> onnx.ModelProto:
    import jax2onnx

    with warnings.catch_warnings(), _lean_plugins():
        warnings.simplefilter("ignore")
        try:
            model = jax2onnx.to_onnx(module, specs, input_names=names, output_names=outs, **kw)
        except Exception as exc:
            line = next((ln for ln in str(exc).splitlines() if ln.strip()), "")
            raise ConversionError(
                f"jax2onnx could not convert {type(module).__name__}: {type(exc).__name__}: {line[:300]} "
                f"(supported: {SUPPORTED})"
            ) from exc
    loops = sorted({n.op_type for n in model.graph.node if n.op_type in _LOOP_OPS})
    if loops:
        raise ConversionError(
            f"{type(module).__name__} exports as an ONNX {'/'.join(loops)} (a scan over time, nnx.RNN), whose "
            f"layers onnx-surgery cannot change; export the cell's step instead (supported: {SUPPORTED})"
        )
    return model


# --------------------------------------------------------------------------
# matching
# --------------------------------------------------------------------------


def _candidates(value: np.ndarray) -> list[tuple[dict, np.ndarray]]:
    """Possible (entry fields, expected initializer array) for one variable, most likely first."""
    out: list[tuple[dict, np.ndarray]] = [({"transform": "identity"}, value)]
    if value.ndim == 2:
        out.append(({"transform": "transpose"}, np.ascontiguousarray(value.T)))
    if value.ndim >= 3:  # Conv kernel [*K, I, O] -> [O, I, *K]
        perm = [value.ndim - 1, value.ndim - 2, *range(value.ndim - 2)]
        out.append(({"transform": "permute", "perm": perm}, np.ascontiguousarray(value.transpose(perm))))
    if value.ndim >= 2:  # MultiHeadAttention kernels and biases, flattened for the Gemm
        for shape in ((value.shape[0], -1), (-1, value.shape[-1]), (-1,)):
            flat = value.reshape(shape)
            if flat.shape != value.shape:
                out.append(({"transform": "reshape"}, np.ascontiguousarray(flat)))
    return out


def _match(
    module: nnx.Module,
    randoms: Mapping[str, np.ndarray],
    kinds: Mapping[str, str],
    index: C.InitializerIndex,
    fused: Mapping[str, Mapping[str, Any]],
) -> list[dict]:
    root = type(module).__name__.lower()
    entries = []
    for name, value in randoms.items():
        owner = name.rpartition(".")[0]
        entry: dict[str, Any] = {
            "param": name,
            "kind": kinds[name],
            "module": owner,
            "layer": owner or root,
            "shape": list(value.shape),
        }
        candidates = _candidates(value)
        if name in fused:  # a tensor of an LSTM cell step rewritten into one LSTM node: the cell is the layer
            fields = dict(fused[name])
            entry["layer"] = fields.pop("layer")
            candidates.insert(0, (fields, flax_lstm.onnx_block(fields, value)))
        for fields, expected in candidates:
            hits = index.find(expected)
            if hits:
                entry.update(fields, initializer=hits[0], copies=hits[1:])
                break
        else:
            entry.update(
                initializer=None,
                transform="identity",
                reason="not an initializer of the converted graph (unused, or folded into a constant by jax2onnx)",
            )
        entries.append(entry)
    return entries


# --------------------------------------------------------------------------
# export
# --------------------------------------------------------------------------


def _as_args(example_inputs: Any) -> list[np.ndarray]:
    items = list(example_inputs) if isinstance(example_inputs, (tuple, list)) else [example_inputs]
    args = []
    for i, a in enumerate(items):
        if not hasattr(a, "shape") or not hasattr(a, "dtype"):
            raise ConversionError(f"example input {i} is a {type(a).__name__}, not an array")
        arr = np.asarray(a)
        if not jax.config.jax_enable_x64 and arr.dtype.itemsize == 8 and arr.dtype.kind in "fiu":
            # JAX computes in 32 bits unless x64 is on: the graph's inputs say what the module reads
            arr = arr.astype(arr.dtype.kind + "4")
        args.append(arr)
    return args


def export(
    module: Any,
    example_inputs: Any,
    path: Any = None,
    *,
    units: Mapping[str, Sequence[Any]] | None = None,
    input_names: Sequence[str] | None = None,
    output_names: Sequence[str] | None = None,
    dynamic_batch: bool | Mapping[str, int | None] = True,
    inputs_as_nchw: Sequence[str] | None = None,
    opset: int = 18,
    fuse_lstm: bool = True,
    check: bool = True,
) -> onnx.ModelProto:
    """Export a Flax NNX ``module`` to an annotated ONNX model (and save it to ``path`` if given).

    Through jax2onnx; every trainable node gets the module's attribute path as layer id (``fc1``,
    ``encoder.layers.0.linear``, ``attn.query``).

    Args:
        module: the Flax NNX module.
        example_inputs: an array or a tuple of positional arrays (numpy or jax; their dtypes are
            the graph's).
        path: where to save the model; None to only return it.
        units: unit ids per graph input/output name; positional when absent.
        input_names: default to the names of ``__call__``'s parameters.
        output_names: default to ``output_0``, ``output_1``, ...
        dynamic_batch: True (axis 0 of every input), False, or ``{input: axis}``.
        inputs_as_nchw: input names whose ONNX input is channels-first although the module reads
            NHWC (a torch CNN's layout; jax2onnx adds the Transpose).
        opset: the ONNX opset jax2onnx writes.
        fuse_lstm: each traced step of an ``nnx.OptimizedLSTMCell`` becomes one ONNX LSTM node
            (``converters/flax_lstm.py``), the recurrent layer the core changes gate by gate.
        check: run onnxruntime on the example inputs and require the module's outputs.

    Returns:
        The annotated model.

    Raises:
        ConversionError: the module cannot be exported (a scan over time, ``nnx.RNN``, becomes a
            Loop the core cannot change), or its export does not compute its outputs.

    Examples:
        >>> from onnx_surgery.converters import jax as cj
        >>> mlp = MLP(nnx.Rngs(0))  # fc1 = nnx.Linear(4, 16), fc2 = nnx.Linear(16, 2)
        >>> model = cj.export(mlp, np.zeros((1, 4), np.float32), "old.onnx",
        ...                   input_names=["obs"], output_names=["q"])
    """
    _check_module(module)
    _check_no_scan(module)
    C.check_units(units)
    input_names, output_names = C.check_names(input_names, "input_names="), C.check_names(output_names, "output_names=")
    C.check_names(inputs_as_nchw, "inputs_as_nchw=")
    C.check_opset(opset, "opset=")
    C.check_flag(fuse_lstm, "fuse_lstm=")
    C.check_flag(check, "check=")
    if not isinstance(dynamic_batch, (bool, Mapping)):
        raise ConversionError(f"dynamic_batch={dynamic_batch!r}: True, False or {{input: axis}}")
    args = _as_args(example_inputs)
    names = list(input_names) if input_names is not None else _default_input_names(module, len(args))
    if len(names) != len(args):
        raise ConversionError(f"{len(names)} input_names for {len(args)} example inputs")
    nchw = list(inputs_as_nchw or [])
    unknown = [n for n in nchw if n not in names]
    if unknown:
        raise ConversionError(f"inputs_as_nchw names {unknown}, which are not inputs {names}")
    with _eval_mode(module):
        return _export(module, args, path, names, output_names, units, nchw, dynamic_batch, opset, fuse_lstm, check)


def _export(
    module: nnx.Module,
    args: list[np.ndarray],
    path: Any,
    names: list[str],
    output_names: list[str] | None,
    units: Mapping[str, Sequence[Any]] | None,
    nchw: list[str],
    dynamic_batch: bool | Mapping[str, int | None],
    opset: int,
    fuse_lstm: bool,
    check: bool,
) -> onnx.ModelProto:
    try:
        reference = [_np(o) for o in jax.tree.leaves(module(*[jnp.asarray(a) for a in args]))]
    except Exception as exc:
        raise ConversionError(
            f"{type(module).__name__} does not run on the example inputs: {type(exc).__name__}: "
            f"{str(exc).splitlines()[0][:300] if str(exc) else ''}"
        ) from exc
    outs = list(output_names) if output_names is not None else [f"output_{i}" for i in range(len(reference))]
    if len(outs) != len(reference):
        raise ConversionError(f"{len(outs)} output_names for {len(reference)} module outputs")
    specs = _specs(args, _batch_axes(dynamic_batch, names, args))
    variables = _variables(module)
    originals = {n: _np(v.get_value()) for n, (_, v) in variables.items()}
    kinds = {n: _kind(v) for n, (_, v) in variables.items()}
    kw: dict[str, Any] = {"opset": opset, "normalization_mode": "prefer_native"}  # LayerNorm as one node
    if nchw:
        kw["inputs_as_nchw"] = [names.index(n) for n in nchw]
    root = type(module).__name__.lower()
    cells = {
        ".".join(map(str, path)): ".".join(map(str, path)) or root
        for path, sub in nnx.iter_modules(module)
        if isinstance(sub, nnx.OptimizedLSTMCell)
    }
    with _LOCK, _randomized(module) as randoms:
        model = _run_jax2onnx(module, specs, names, outs, **kw)
        index = C.InitializerIndex(model)
        fused = flax_lstm.fuse_steps(model, cells, randoms, index) if fuse_lstm and cells else {}
        if fused:
            index = C.InitializerIndex(model)
        entries = _match(module, randoms, kinds, index, fused)
    C.write_values(model, entries, originals, index)
    missing = [e["param"] for e in entries if e.get("initializer") is None]
    if missing:
        warnings.warn(
            f"{type(module).__name__}: no initializer holds {missing} (unused in __call__?); "
            f"load_weights(strict=True) will refuse this file",
            stacklevel=2,
        )
    # jax2onnx renames an NCHW input (img -> img_nchw): the names asked for are the graph's
    for vi, name in zip(list(model.graph.input), names):
        C.rename_tensor(model.graph, vi.name, name)
    init_layer = {i: e["layer"] for e in entries if e.get("initializer") for i in [e["initializer"], *e["copies"]]}
    C.annotate_layers(model, init_layer)
    C.write_units(model, units)
    C.write_param_map(model, "jax", entries, exporter="jax2onnx")
    if check:
        feeds = {n: (np.moveaxis(a, -1, 1) if n in nchw else a) for n, a in zip(names, args)}
        got = C.run_onnx(model, feeds)
        C.compare_outputs(reference, got, outs, f"export of {type(module).__name__}")
    if path is not None:
        C.save_model(model, path)
    return model


# --------------------------------------------------------------------------
# load back
# --------------------------------------------------------------------------


def load_weights(module: Any, path_or_model: Any, *, strict: bool = True, param_map: Any = None) -> list[str]:
    """Put the initializers of an ONNX model back into a Flax NNX ``module``; returns the names loaded.

    Written into the module's state (``nnx.update``). Every shape is checked before anything is
    assigned: on error the module is untouched.

    Args:
        module: the Flax NNX module to load into.
        path_or_model: a path, an ``onnx.ModelProto`` or the ``Result`` of
            ``onnx_surgery.surgery`` (the same in every converter's ``load_weights``).
        strict: a module variable without a value, or a mapped one the module lacks, raises
            ConversionError.
        param_map: the parameter map to use (an exported ONNX file / ModelProto / the JSON
            object) instead of the model's own ``onnx_surgery.param_map``.

    Returns:
        The attribute paths of the variables that were loaded.

    Raises:
        ConversionError: a variable that does not fit, named (nothing is assigned).

    Examples:
        >>> result = onnx_surgery.surgery("old.onnx", "new.onnx")
        >>> loaded = cj.load_weights(new_mlp, result)
    """
    _check_module(module)
    C.check_flag(strict, "strict=")
    model = C.load_model(path_or_model)
    entries = C.read_param_map(model, "jax", param_map)
    variables = _variables(module)
    wanted = {n: tuple(v.get_value().shape) for n, (_, v) in variables.items()}
    values = C.extract(entries, model, wanted=wanted, strict=strict, framework="jax")
    if values:
        _assign(module, values)
    return list(values)
