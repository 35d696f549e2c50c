"""PyTorch <-> annotated ONNX.

``export(module, example_inputs, path, ...)`` runs either torch exporter
(``dynamo=True``: ``torch.export`` + onnxscript; ``dynamo=False``: the legacy
TorchScript exporter), makes the batch dimension dynamic and writes the
onnx-surgery annotations:

* ``onnx_surgery.layer_id`` on every trainable node = the torch module's
  qualified name (``fc1``, ``features.0``, ``head.0``; the Add of a MatMul's
  bias gets the MatMul's id).  A multi-layer ``nn.LSTM``/``nn.GRU``/``nn.RNN``
  (``num_layers > 1``) becomes one ONNX node per layer, with ids
  ``lstm.l0``, ``lstm.l1``, ...; a single-layer one keeps the plain ``lstm``.
  A bidirectional layer is one ONNX node with both directions.
* ``onnx_surgery.units.<tensor>`` from ``units={"obs": [...], "q": [...]}``.
* ``onnx_surgery.param_map``: for every parameter and float buffer (BatchNorm
  running_mean / running_var) the initializer holding it and the transform:

  - ``identity``: Gemm weight [out, in] (transB=1), Conv/ConvTranspose weight,
    biases, BatchNorm/LayerNorm tensors, Embedding table (Gather).
  - ``transpose``: Linear weight read by MatMul as [in, out] (the dynamo
    exporter on 3-D inputs, the legacy exporter's ``onnx::MatMul_106``).
  - ``rnn``: LSTM weight_ih_lk -> ``W[d]``, weight_hh_lk -> ``R[d]`` with the
    gate blocks reordered torch i,f,g,o -> ONNX i,o,f,c; bias_ih / bias_hh are
    the two halves of ``B[d] = concat(W_bias, R_bias)``; d = 0 forward,
    1 for the ``_reverse`` tensors.  GRU likewise with torch r,z,n -> ONNX
    z,r,h (the exporters emit ``linear_before_reset=1``, which is torch's GRU).
    RNN (tanh/relu): no reorder.

How the initializers are found: every parameter and buffer is temporarily
replaced with unique random values, the module is exported, each initializer
is identified by exact value match against the transformed candidates, and
the original values (transformed) are written into those initializers; the
module is restored afterwards.  This is exporter-agnostic (the legacy exporter
names folded LSTM weights ``onnx::LSTM_133``, the dynamo one ``val_46``) and
stops both exporters from dropping all-zero biases or merging equal tensors
(fresh BatchNorm: bias == running_mean == 0).  BatchNorm is kept as a
BatchNormalization node: the legacy exporter runs with
``training=TrainingMode.PRESERVE`` (its eval-mode Conv+BN folding only runs for
``TrainingMode.EVAL``) and the dynamo exporter's onnxscript optimizer runs
without its ``FuseBatchNormInto*`` and ``RemoveOptionalBias`` rules.  Finally
onnxruntime runs the file on the example inputs and must reproduce the
module's outputs (``check=True``).

``load_weights(module, path_or_model, strict=True)`` reads the map and puts
the initializers back, undoing each transform; every shape is validated
before anything is assigned (all or nothing).
"""

from __future__ import annotations

import contextlib
import inspect
import io
import threading
import warnings
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import onnx
import torch

from . import ConversionError
from . import _common as C
from .onnxscript_optimizer import optimize
from .quiet import quiet_torch_exporter
from .torchvision_shim import prepare as prepare_torchvision

__all__ = ["export", "load_weights", "ConversionError"]

quiet_torch_exporter()  # torch's "torchvision is not installed" notice, on every export
prepare_torchvision()  # a CUDA torchvision beside the CPU torch would break transformers' imports

_RNN_TYPES = (torch.nn.LSTM, torch.nn.GRU, torch.nn.RNN)
_LOCK = threading.Lock()


# --------------------------------------------------------------------------
# module tensors
# --------------------------------------------------------------------------


def _tensors(module: torch.nn.Module) -> dict[str, tuple[torch.Tensor, str]]:
    """Parameters and float buffers by state_dict name (not the non-persistent buffers, which
    are derived, not state: HF's rotary ``inv_freq``)."""
    out: dict[str, tuple[torch.Tensor, str]] = {}
    for name, p in module.named_parameters():
        out[name] = (p, "parameter")
    state = set(module.state_dict(keep_vars=True))
    for name, b in module.named_buffers():
        if b is not None and b.is_floating_point() and name in state:
            out[name] = (b, "buffer")
    return out


def _owner(name: str) -> tuple[str, str]:
    mod, _, leaf = name.rpartition(".")
    return mod, leaf


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().copy()


@contextlib.contextmanager
def _randomized(module: torch.nn.Module, seed: int = 20240613) -> Iterator[dict[str, np.ndarray]]:
    """Replace every parameter / float buffer with unique values; restore on exit.

    Yields the random values (numpy) by name.
    """
    rng = np.random.default_rng(seed)
    originals: dict[str, torch.Tensor] = {}
    randoms: dict[str, np.ndarray] = {}
    tensors = _tensors(module)
    try:
        with torch.no_grad():
            for name, (t, _) in tensors.items():
                originals[name] = t.detach().clone()
                positive = name.endswith("running_var")
                dtype = np.float64 if t.dtype == torch.float64 else np.float32
                vals = C.unique_values(tuple(t.shape), rng, positive=positive, dtype=dtype)
                t.copy_(torch.from_numpy(vals).to(t.dtype))
                randoms[name] = _np(t)
        yield randoms
    finally:
        with torch.no_grad():
            for name, orig in originals.items():
                tensors[name][0].copy_(orig)


# --------------------------------------------------------------------------
# export
# --------------------------------------------------------------------------


def flatten_tensors(obj: Any) -> list[torch.Tensor]:
    """The tensors of a module's output (nested tuples, lists and dicts), in order.

    Args:
        obj: a tensor, or tuples, lists and dicts of them.

    Returns:
        The tensors, depth first (a dict's in its order).

    Examples:
        >>> [t.shape for t in flatten_tensors((torch.zeros(2), {"v": torch.zeros(1, 3)}))]
        [torch.Size([2]), torch.Size([1, 3])]
    """
    if isinstance(obj, torch.Tensor):
        return [obj]
    if isinstance(obj, (list, tuple)):
        return [t for o in obj for t in flatten_tensors(o)]
    if isinstance(obj, dict):
        return [t for k in obj for t in flatten_tensors(obj[k])]
    return []


def _default_input_names(module: torch.nn.Module, n: int) -> list[str]:
    try:
        sig = inspect.signature(module.forward)
        names = [p.name for p in sig.parameters.values() if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    except (TypeError, ValueError):
        names = []
    if len(names) >= n:
        return names[:n]
    return [f"input_{i}" for i in range(n)]


@contextlib.contextmanager
def _no_fused_attention() -> Iterator[None]:
    """nn.TransformerEncoderLayer / nn.MultiheadAttention take a fused kernel in eval mode under
    no_grad (aten::_transformer_encoder_layer_fwd, _native_multi_head_attention) that has no ONNX
    export: export the plain ops instead."""
    mha = getattr(torch.backends, "mha", None)
    if mha is None:  # pragma: no cover - older torch
        yield
        return
    before = mha.get_fastpath_enabled()
    mha.set_fastpath_enabled(False)
    try:
        yield
    finally:
        mha.set_fastpath_enabled(before)


def _batch_axes(dynamic_batch: Any, names: Sequence[str]) -> dict[str, int | None]:
    if dynamic_batch is True:
        return {n: 0 for n in names}
    if not dynamic_batch:
        return {n: None for n in names}
    if isinstance(dynamic_batch, Mapping):
        unknown = set(dynamic_batch) - set(names)
        if unknown:
            raise ConversionError(f"dynamic_batch names {sorted(unknown)}, which are not inputs {list(names)}")
        return {n: dynamic_batch.get(n, 0) for n in names}
    raise ConversionError("dynamic_batch must be True, False or a {input name: axis} mapping")


def _run_exporter(
    module: torch.nn.Module,
    args: tuple,
    *,
    dynamo: bool,
    input_names: list[str],
    output_names: list[str],
    axes: dict[str, int | None],
    out_axes: dict[str, int],
    opset_version: int | None,
    extra_axes: Mapping[str, Mapping[int, str]] | None = None,
) -> onnx.ModelProto:
    extra_axes = extra_axes or {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if dynamo:
            batch = torch.export.Dim("batch")
            dyn: list[Any] = []
            dims = {name: torch.export.Dim.AUTO for spec in extra_axes.values() for name in spec.values()}
            for a, n in zip(args, input_names):
                ax = axes.get(n)
                spec = {ax: batch} if isinstance(a, torch.Tensor) and ax is not None else {}
                spec.update({int(k): dims[v] for k, v in extra_axes.get(n, {}).items()})
                dyn.append(spec or None)
            any_dynamic = any(d is not None for d in dyn)
            # torch.export specialises a batch of 1: trace with 2 rows
            targs = tuple(
                torch.cat([a, a], dim=axes[n])
                if isinstance(a, torch.Tensor) and axes.get(n) is not None and a.shape[axes[n]] == 1
                else a
                for a, n in zip(args, input_names)
            )
            prog = torch.onnx.export(
                module,
                targs,
                dynamo=True,
                optimize=False,
                verbose=False,
                input_names=input_names,
                output_names=output_names,
                dynamic_shapes=tuple(dyn) if any_dynamic else None,
                opset_version=opset_version,
            )
            optimize(prog)
            return prog.model_proto
        buf = io.BytesIO()
        dynamic_axes: dict[str, dict[int, str]] = {}
        for n in input_names:
            batch_axis = axes.get(n)
            if batch_axis is not None:
                dynamic_axes[n] = {batch_axis: "batch"}
            if n in extra_axes:
                dynamic_axes.setdefault(n, {}).update({int(k): v for k, v in extra_axes[n].items()})
        for n, ax in out_axes.items():
            dynamic_axes[n] = {ax: "batch"}
        kwargs: dict[str, Any] = {}
        if opset_version is not None:
            kwargs["opset_version"] = opset_version
        torch.onnx.export(
            module,
            args,
            buf,
            dynamo=False,
            input_names=input_names,
            output_names=output_names,
            dynamic_axes=dynamic_axes or None,
            training=torch.onnx.TrainingMode.PRESERVE,
            do_constant_folding=True,
            **kwargs,
        )
        return onnx.load_from_string(buf.getvalue())


def _rnn_op(mod: torch.nn.Module) -> str:
    if isinstance(mod, torch.nn.LSTM):
        return "LSTM"
    if isinstance(mod, torch.nn.GRU):
        return "GRU"
    return "RNN"


def _match_rnn(
    mod_name: str, mod: torch.nn.Module, values: Mapping[str, np.ndarray], index: C.InitializerIndex
) -> list[dict]:
    op = _rnn_op(mod)
    perm = C.LSTM_GATE_PERM if op == "LSTM" else C.TORCH_GRU_GATE_PERM if op == "GRU" else [0]
    dirs = ["", "_reverse"] if mod.bidirectional else [""]
    prefix = f"{mod_name}." if mod_name else ""
    entries: list[dict] = []
    proj = getattr(mod, "proj_size", 0)
    lid = mod_name or type(mod).__name__.lower()  # the root module: "lstm"
    for k in range(mod.num_layers):
        layer = lid if mod.num_layers == 1 else f"{lid}.l{k}"
        base = {
            "module": mod_name,
            "layer": layer,
            "transform": "rnn",
            "op": op,
            "gates": len(perm),
            "gate_perm": perm,
            "layout": "out_in",
        }
        slots = [("W", "weight_ih"), ("R", "weight_hh")]
        if mod.bias:
            slots += [("Wb", "bias_ih"), ("Rb", "bias_hh")]
        if proj:
            slots.append(("P", "weight_hr"))
        blocks: dict[str, list[np.ndarray]] = {}
        names: dict[tuple[str, int], str] = {}
        for slot, stem in slots:
            for d, sfx in enumerate(dirs):
                pname = f"{prefix}{stem}_l{k}{sfx}"
                names[(slot, d)] = pname
                if slot != "P":
                    blocks.setdefault(slot, []).append(
                        C.rnn_block({"slot": slot, "gate_perm": perm, "layout": "out_in"}, values[pname])
                    )
        # candidate ONNX arrays: stacked over directions, or one per direction
        found: dict[tuple[str, int], tuple[str, int, list[str]]] = {}
        stacked = {}
        if "W" in blocks:
            stacked["W"] = np.stack(blocks["W"])
            stacked["R"] = np.stack(blocks["R"])
        if "Wb" in blocks:
            b = np.stack([np.concatenate([wb, rb]) for wb, rb in zip(blocks["Wb"], blocks["Rb"])])
            stacked["Wb"] = stacked["Rb"] = b
        for slot, arr in stacked.items():
            hits = index.find(arr)
            if hits:
                for d in range(len(dirs)):
                    found[(slot, d)] = (hits[0], d, hits[1:])
                continue
            for d in range(len(dirs)):
                hits = index.find(arr[d : d + 1])
                if hits:
                    found[(slot, d)] = (hits[0], 0, hits[1:])
        for (slot, d), pname in names.items():
            entry = {
                "param": pname,
                "kind": "parameter",
                "shape": list(values[pname].shape),
                **base,
                "slot": slot,
                "direction": d,
            }
            if (slot, d) in found:
                init, dd, copies = found[(slot, d)]
                entry.update(initializer=init, direction=dd, copies=copies)
            else:
                entry.update(
                    initializer=None,
                    reason=f"no ONNX {op} input holds it (projection or unknown layout)"
                    if slot == "P"
                    else f"no ONNX {op} input matches its values",
                )
            entries.append(entry)
    return entries


def _match(
    module: torch.nn.Module, values: Mapping[str, np.ndarray], index: C.InitializerIndex, kinds: Mapping[str, str]
) -> list[dict]:
    entries: list[dict] = []
    done: set[str] = set()
    # the other names of a tied parameter (HF lm_head.weight is transformer.wte.weight)
    by_id: dict[int, list[str]] = {}
    for pname, p in module.named_parameters(remove_duplicate=False):
        by_id.setdefault(id(p), []).append(pname)
    aliases = {names[0]: names for names in by_id.values()}
    for mod_name, mod in module.named_modules():
        if isinstance(mod, _RNN_TYPES):
            rnn_entries = _match_rnn(mod_name, mod, values, index)
            entries += rnn_entries
            done.update(e["param"] for e in rnn_entries)
    for name, value in values.items():
        if name in done:
            continue
        mod_name, _ = _owner(name)
        entry: dict[str, Any] = {
            "param": name,
            "kind": kinds[name],
            "module": mod_name,
            "layer": mod_name or type(module).__name__.lower(),
            "shape": list(value.shape),
        }
        hits = index.find(value)
        transform = "identity"
        if not hits and value.ndim == 2:
            hits = index.find(np.ascontiguousarray(value.T))
            transform = "transpose"
        if not hits and value.size > 1:  # a reshape the exporter folded (timm's gamma.reshape(1, -1, 1, 1))
            flat = np.ascontiguousarray(value).ravel()
            hits = [
                n
                for n, a in index.arrays.items()
                if a.size == value.size and a.dtype == value.dtype and np.array_equal(a.ravel(), flat)
            ]
            transform = "reshape"
        parts = [] if hits else index.find_rows(value)
        if hits:
            entry.update(initializer=hits[0], copies=hits[1:], transform=transform)
            if transform == "identity" and value.ndim == 2:
                # a tied weight read transposed (HF lm_head = wte): the exporter folds the
                # Transpose into an initializer of its own
                tied = [h for h in index.find(np.ascontiguousarray(value.T)) if h not in hits]
                if tied:
                    entry["transposed_copies"] = tied
                    others = [_owner(a)[0] for a in aliases.get(name, []) if a != name]
                    entry["transposed_layer"] = others[0] if others else mod_name
        elif parts:
            entry.update(initializer=parts[0]["initializer"], copies=[], transform="rows", parts=parts)
        else:
            entry.update(
                initializer=None,
                transform="identity",
                reason="not an initializer of the exported graph (unused, or folded into a constant by the exporter)",
            )
        entries.append(entry)
    return entries


def _block_layer(entry: Mapping[str, Any], part: Mapping[str, Any]) -> str:
    """Layer id of one row block: `attn.q`, `attn.kv` for nn.MultiheadAttention's packed in_proj
    (weight [3E, E], bias [3E]); a single block keeps the module's id (a position table's rows)."""
    if len(entry["parts"]) == 1:
        return entry["layer"]
    a, b = part["start"], part["stop"]
    rows = entry["shape"][0]
    if entry["param"].rsplit(".", 1)[-1] in ("in_proj_weight", "in_proj_bias") and rows % 3 == 0:
        e = rows // 3
        if a % e == 0 and b % e == 0:
            return f"{entry['layer']}.{'qkv'[a // e : b // e]}"
    return f"{entry['layer']}.rows{a}-{b}"


def export(
    module: torch.nn.Module,
    example_inputs: Any,
    path: Any = None,
    *,
    units: Mapping[str, Sequence[Any]] | None = None,
    input_names: Sequence[str] | None = None,
    output_names: Sequence[str] | None = None,
    dynamo: bool = True,
    dynamic_batch: bool | Mapping[str, int | None] = True,
    opset_version: int | None = None,
    dynamic_axes: Mapping[str, Mapping[int, str]] | None = None,
    check: bool = True,
) -> onnx.ModelProto:
    """Export ``module`` to an annotated ONNX model (and save it to ``path`` if given).

    Every trainable node gets its module name as layer id (``fc1``, ``head.2``), the graph
    inputs and outputs their unit ids, and the model a parameter map that ``load_weights``
    reads back.

    Args:
        module: the torch module.
        example_inputs: a tensor or a tuple of positional inputs.
        path: where to save the model; None to only return it.
        units: unit ids per graph input/output name (``{"obs": ["x", "v"]}``); positional when absent.
        input_names: default to the names of ``forward``'s parameters.
        output_names: default to ``output_0``, ``output_1``, ...
        dynamo: True for torch's dynamo exporter, False for the legacy one.
        dynamic_batch: True (axis 0 of every input), False, or ``{input: axis}``
            (e.g. ``{"seq": 1}`` for a sequence-first LSTM input).
        opset_version: the ONNX opset; the exporter's default when None.
        dynamic_axes: further dynamic axes, ``{input: {axis: dim name}}`` (``{"ids": {1: "seq"}}``
            for a language model: with a static sequence length the exporter folds the
            position-embedding lookup into a constant, and the position table is lost).
        check: run onnxruntime on the example inputs and require the module's outputs.

    Returns:
        The annotated model.

    Raises:
        ConversionError: the module cannot be exported, or its export does not compute its outputs.

    Examples:
        >>> from onnx_surgery.converters import torch as ct
        >>> net = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.ReLU(), torch.nn.Linear(16, 2))
        >>> model = ct.export(net, torch.zeros(1, 4), "old.onnx", input_names=["obs"], output_names=["q"],
        ...                   units={"obs": ["x", "v", "theta", "omega"]})
    """
    if not isinstance(module, torch.nn.Module):
        raise ConversionError(f"expected a torch.nn.Module, got {type(module).__name__}")
    C.check_units(units)
    input_names, output_names = C.check_names(input_names, "input_names="), C.check_names(output_names, "output_names=")
    C.check_flag(dynamo, "dynamo=")
    C.check_flag(check, "check=")
    C.check_opset(opset_version, "opset_version=", optional=True)
    if not isinstance(dynamic_batch, (bool, Mapping)):
        raise ConversionError(f"dynamic_batch={dynamic_batch!r}: True, False or {{input: axis}}")
    args = (
        example_inputs
        if isinstance(example_inputs, tuple)
        else (tuple(example_inputs) if isinstance(example_inputs, list) else (example_inputs,))
    )
    input_names = list(input_names) if input_names is not None else _default_input_names(module, len(args))
    if len(input_names) != len(args):
        raise ConversionError(f"{len(input_names)} input_names for {len(args)} example inputs")
    was_training = {m: m.training for m in module.modules()}
    module.eval()
    try:
        with torch.no_grad():
            ref = flatten_tensors(module(*args))
        if output_names is None:
            output_names = [f"output_{i}" for i in range(len(ref))]
        output_names = list(output_names)
        if len(output_names) != len(ref):
            raise ConversionError(f"{len(output_names)} output_names for {len(ref)} module outputs")
        axes = _batch_axes(dynamic_batch, input_names)
        unknown = set(dynamic_axes or {}) - set(input_names)
        if unknown:
            raise ConversionError(f"dynamic_axes names {sorted(unknown)}, which are not inputs {list(input_names)}")
        out_axes: dict[str, int] = {}
        first = next(
            (
                (a, axes[n])
                for a, n in zip(args, input_names)
                if isinstance(a, torch.Tensor) and axes.get(n) is not None
            ),
            None,
        )
        if first is not None:
            ax = first[1]
            bsz = first[0].shape[ax]
            for name, out in zip(output_names, ref):
                order = [ax] + [a for a in range(out.ndim) if a != ax]
                hit = next((a for a in order if a < out.ndim and out.shape[a] == bsz), None)
                if hit is not None:
                    out_axes[name] = hit
        tensors = _tensors(module)
        originals = {n: _np(t) for n, (t, _) in tensors.items()}
        kinds = {n: k for n, (_, k) in tensors.items()}
        with _LOCK, _randomized(module) as randoms:
            try:
                with _no_fused_attention():
                    model = _run_exporter(
                        module,
                        args,
                        dynamo=dynamo,
                        input_names=input_names,
                        output_names=output_names,
                        axes=axes,
                        out_axes=out_axes,
                        opset_version=opset_version,
                        extra_axes=dynamic_axes,
                    )
            except ConversionError:
                raise
            except Exception as exc:
                line = next((ln for ln in str(exc).splitlines() if ln.strip()), "")
                raise ConversionError(
                    f"torch.onnx.export (dynamo={dynamo}) failed for {type(module).__name__}: "
                    f"{type(exc).__name__}: {line[:300]} (try dynamo={not dynamo})"
                ) from exc
            index = C.InitializerIndex(model)
            # a parameter sliced at run time (nn.MultiheadAttention's in_proj_weight cut into q and kv
            # blocks for cross-attention) gets one initializer per block, so each projection is a layer
            held = {h for v in randoms.values() for h in index.find(v)}
            if C.fold_weight_slices(model, held):
                index = C.InitializerIndex(model)
            entries = _match(module, randoms, index, kinds)
    finally:
        for m, flag in was_training.items():
            m.train(flag)
    C.write_values(model, entries, originals, index)
    missing = [e["param"] for e in entries if e.get("initializer") is None]
    if missing:
        warnings.warn(
            f"{type(module).__name__}: no initializer holds {missing} (unused in "
            f"forward?); load_weights(strict=True) will refuse this file",
            stacklevel=2,
        )
    for vi in model.graph.input:
        ax = axes.get(vi.name)
        if ax is not None:
            C.set_batch_dim(vi, ax)
    init_layer: dict[str, str] = {}
    for e in entries:
        if e.get("transform") == "rows":
            for part in e["parts"]:
                init_layer.setdefault(part["initializer"], _block_layer(e, part))
        elif e.get("initializer") is not None:
            for init in [e["initializer"], *e.get("copies", [])]:
                init_layer.setdefault(init, e["layer"])
            for init in e.get("transposed_copies", []):
                init_layer.setdefault(init, e.get("transposed_layer", e["layer"]))
    C.annotate_layers(model, init_layer)
    C.write_units(model, units)
    C.write_param_map(model, "torch", entries, exporter="dynamo" if dynamo else "torchscript")
    if check:
        feeds = {}
        graph_inputs = {v.name for v in model.graph.input}
        for a, n in zip(args, input_names):
            if isinstance(a, torch.Tensor) and n in graph_inputs:
                feeds[n] = _np(a)
        got = C.run_onnx(model, feeds)
        names = [o.name for o in model.graph.output]
        C.compare_outputs([_np(r) for r in ref], got, names, f"export of {type(module).__name__}")
    if path is not None:
        C.save_model(model, path)
    return model


# --------------------------------------------------------------------------
# load back
# --------------------------------------------------------------------------


def load_weights(
    module: torch.nn.Module, path_or_model: Any, *, strict: bool = True, param_map: Any = None
) -> list[str]:
    """Put the initializers of an ONNX model back into ``module``; returns the names loaded.

    Every transform the export made (a transposed weight, reordered gates) is undone. Every
    shape is checked before anything is assigned: on error the module is untouched.

    Args:
        module: the torch module the model was exported from (or one of the same architecture).
        path_or_model: a path, an ``onnx.ModelProto`` or the ``Result`` of
            ``onnx_surgery.surgery`` (the same in every converter's ``load_weights``).
        strict: a module tensor without a value, or a mapped tensor the module lacks, raises
            ConversionError.
        param_map: the parameter map to use (an exported ONNX file / ModelProto / the JSON
            object) instead of the model's own ``onnx_surgery.param_map``.

    Returns:
        The names of the module's tensors that were loaded.

    Raises:
        ConversionError: a tensor that does not fit, named (nothing is assigned).

    Examples:
        >>> result = onnx_surgery.surgery("old.onnx", "new.onnx")
        >>> loaded = ct.load_weights(new_net, result)
        >>> loaded[:2]
        ['0.weight', '0.bias']
    """
    if not isinstance(module, torch.nn.Module):
        raise ConversionError(f"expected a torch.nn.Module, got {type(module).__name__}")
    C.check_flag(strict, "strict=")
    model = C.load_model(path_or_model)
    entries = C.read_param_map(model, "torch", param_map)
    tensors = _tensors(module)
    wanted = {n: tuple(t.shape) for n, (t, _) in tensors.items()}
    values = C.extract(
        entries,
        model,
        wanted=wanted,
        strict=strict,
        framework="torch",
        currents={n: _np(t) for n, (t, _) in tensors.items()},
    )
    with torch.no_grad():
        for name, value in values.items():
            t = tensors[name][0]
            t.copy_(torch.from_numpy(np.array(value, copy=True)).to(dtype=t.dtype, device=t.device))
    return list(values)
