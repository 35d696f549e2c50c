"""The public API: surgery(old, new) and its pieces."""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from numpy.typing import ArrayLike

from . import contract, options
from . import ids as idmod
from .analyse import ModelView, analyse, pair_ports
from .apply import apply_plan
from .errors import NotPreservedError, SurgeryError
from .io import LazyTensor, MappedData, ModelSource, load, model_shell, save, tensor_header
from .io.limits import MAP_MIN_BYTES
from .io.tensors import set_raw
from .plan_value import Plan
from .planner import make_plan, parse_new_units
from .progress import Progress
from .unchanged import UnchangedTensor
from .verify import Verification
from .verify import verify as _verify


@dataclass
class Result:
    """What a surgery made: the new model with its weights replaced, the plan and the verification.

    `model` is the complete ModelProto, built on first use. save() does not build it: it writes
    the tensors one by one from `data` (initializer name -> values: memory-mapped arrays of the
    inputs, new arrays, or slabs computed as they are written), so the output is never whole
    in memory. `str(result)` is the text the command prints (the per-layer table, the ports,
    the verification and its verdict); `report()` is the JSON the command's `--report` writes.

    Attributes:
        plan: the plan the surgery applied (a frozen, serialisable `Plan`).
        verification: the onnxruntime comparison of the result with the old model, or None with
            `verify=False`.
        notes: what the surgery noted beyond the plan's own notes.
        timings: seconds spent loading, planning, applying, verifying and saving.
        perturbation: what an init lever (`perturb=`) changed after the plan, or None.

    Examples:
        >>> res = onnx_surgery.surgery("models/cartpole_obs2.onnx", "models/cartpole_obs4.onnx")
        >>> res.verification.preserved
        True
        >>> res.save("cartpole_obs4.trained.onnx")
        PosixPath('cartpole_obs4.trained.onnx')
    """

    _model: onnx.ModelProto  # the new model's graph; initializers in `data` hold only headers
    plan: Plan
    verification: Verification | None
    notes: list[str] = field(default_factory=list)
    inputs: tuple = ()
    data: dict | None = None
    timings: dict = field(default_factory=dict)  # seconds: load, plan, apply, verify, save
    progress: bool | None = None  # None: a progress bar when stderr is a terminal and it takes a while
    perturbation: dict | None = None  # what an init lever (onnx_surgery.perturb) changed after the plan

    @property
    def model(self) -> onnx.ModelProto:
        if self.data is not None:
            m = onnx.ModelProto()
            m.CopyFrom(self._model)
            for t in m.graph.initializer:
                if t.name in self.data:
                    set_raw(t, np.ascontiguousarray(np.asarray(self.data[t.name])).tobytes())
            self._model, self.data = m, None
        return self._model

    def save(self, path: str | os.PathLike) -> Path:
        """Write the result to `path`, atomically, tensor by tensor.

        Args:
            path: where to write; refused when it is one of the inputs (also through a link).

        Returns:
            The path written.

        Examples:
            >>> res.save("cartpole_obs4.trained.onnx")
            PosixPath('cartpole_obs4.trained.onnx')
        """
        start = time.perf_counter()
        # with data (streamed): a new model that kept its weights in external data gets an output that does too
        external = any(t.data_location == onnx.TensorProto.EXTERNAL for t in self.plan.new.model.graph.initializer)
        bar = Progress(self.progress)
        out = save(self._model, path, inputs=list(self.inputs), data=self.data, progress=bar, external=external or None)
        for v in (self.data or {}).values():  # kept whole for verification: not needed any more
            if isinstance(v, LazyTensor):
                v.drop()
        self.timings["save"] = time.perf_counter() - start
        return out

    def report(self) -> dict:
        """The JSON report the command's `--report` writes.

        Returns:
            The plan's dict with the notes, the verification, the timings and the perturbation.

        Examples:
            >>> res.report()["verification"]["preserved"]
            True
        """
        d = self.plan.to_dict()
        d["notes"] = list(dict.fromkeys(d["notes"] + self.notes))
        d["verification"] = self.verification.as_dict() if self.verification else None
        d["timings"] = {k: round(v, 4) for k, v in self.timings.items()}
        d["perturbation"] = self.perturbation
        return d

    def remap_like(self, new_tensor: str, old_array: ArrayLike) -> np.ndarray:
        """An array shaped like the old initializer feeding `new_tensor` (an optimiser moment, say),
        moved by the plan into `new_tensor`'s shape; new positions zero (onnx_surgery.remap).

        Args:
            new_tensor: the name of an initializer of the new model.
            old_array: an array shaped like the old initializer the plan maps into `new_tensor`.

        Returns:
            The array moved the way the weights moved, shaped like `new_tensor`.

        Examples:
            >>> moment = np.ones((16, 2), np.float32)   # shaped like the old hidden.0 weight
            >>> res.remap_like("hidden.0.weight", moment).shape
            (16, 4)
        """
        from .remap import remap_like

        return remap_like(self.plan, new_tensor, old_array)

    def __str__(self) -> str:
        from .report import result_text

        return result_text(self)


def _name(source, what):
    return str(source) if not isinstance(source, onnx.ModelProto) else f"{what} model"


def _load_mapped(source, what: str, max_bytes):
    """A model whose large tensors stay in its files, memory-mapped: (model, MappedData or None)."""
    data = MappedData()
    model = load(source, what=what, max_bytes=max_bytes, mapped=data)
    return model, (data if data.arrays else None)


def analyse_pair(
    old,
    new,
    *,
    rename: dict[str, str] | None = None,
    max_bytes: int | None = None,
    timings: dict | None = None,
    pairing: str | None = "auto",
    pairs: dict[str, str] | None = None,
):
    """Load and read both models: (old view, new view). pairing: ids, names or auto (see pairing.py;
    None: by layer id only, for a comparison that needs no pairs); pairs: old layer id -> new layer id."""
    timings = {} if timings is None else timings
    start = time.perf_counter()
    old_m, old_d = _load_mapped(old, "old", max_bytes)
    new_m, new_d = _load_mapped(new, "new", max_bytes)
    timings["load"] = time.perf_counter() - start
    start = time.perf_counter()
    old_v = analyse(old_m, _name(old, "old"), data=old_d)
    explicit = {**dict(idmod.renames(idmod.props(new_m))), **(rename or {})}
    weights = {t.name for t in new_m.graph.initializer}
    feeds = [i.name for i in new_m.graph.input if i.name not in weights]
    try:
        inputs = pair_ports(list(old_v.inputs), feeds, explicit, "input")
        outputs = pair_ports(list(old_v.outputs), [o.name for o in new_m.graph.output], explicit, "output")
    except SurgeryError as exc:  # a rename (--rename or the new model's metadata) that names no old port
        raise SurgeryError(f"{_name(new, 'new')}: {exc} ({_name(old, 'old')})") from None
    ports = {**inputs, **outputs}
    pair = None
    if pairing is not None:
        from .pairing import check_mode, pair_graphs

        check_mode(pairing)

        def pair_new(gi, layers):  # the new model's layers against the old ones, once analyse has found them
            return pair_graphs(old_v.gi, old_v.layers, gi, layers, ports, mode=pairing, manual=pairs)

        pair = pair_new
    elif pairs:
        raise SurgeryError("pairs= needs a pairing mode (ids, names or auto)")
    new_v = analyse(new_m, _name(new, "new"), rename=ports, new_layers_of=set(old_v.layer_by_id), data=new_d, pair=pair)
    timings["analyse"] = time.perf_counter() - start
    return old_v, new_v


def plan(
    old: ModelSource,
    new: ModelSource,
    *,
    init: str = "preserve",
    new_units: str = "keep",
    rename: dict[str, str] | None = None,
    max_bytes: int | None = None,
    timings: dict | None = None,
    noise: float = 0.0,
    pairing: str = "auto",
    pairs: dict[str, str] | None = None,
) -> Plan:
    """The plan of a surgery, without touching a weight: what `surgery` would copy and initialise.

    Args:
        old: the trained model, a path or an `onnx.ModelProto` (never modified).
        new: the changed architecture, a path or an `onnx.ModelProto` (never modified).
        init: how new units and layers start: "preserve", "keep" or "clone" (see `surgery`).
        new_units: how new output units start: "keep", "zero", "mean" or "copy:ID".
        rename: new port name -> old port name, for inputs and outputs renamed between the models.
        max_bytes: the largest total of tensor bytes accepted (default 80% of memory).
        timings: a dict that receives the seconds spent loading and planning.
        noise: with init="clone", noise of this relative size added to the copies.
        pairing: how layers pair: "ids", "names" or "auto" (ids, then names, then the structure
            of both graphs).
        pairs: old layer id -> new layer id, set by hand (`--pair OLD=NEW`).

    Returns:
        The `Plan`, a frozen value (`to_dict()`, `to_json()`).

    Raises:
        SurgeryError: an input or an option is refused (the command's exit code 2).

    Examples:
        >>> p = onnx_surgery.plan("models/cartpole_obs2.onnx", "models/cartpole_obs4.onnx")
        >>> [layer.id for layer in p.layers]
        ['hidden.0', 'out']
    """
    rename, pairs = options.surgery(
        init=init, noise=noise, pairing=pairing, rename=rename, pairs=pairs, max_bytes_value=max_bytes
    )
    parse_new_units(new_units)  # a bad spec fails before anything is loaded
    timings = {} if timings is None else timings
    old_v, new_v = analyse_pair(
        old, new, rename=rename, max_bytes=max_bytes, timings=timings, pairing=pairing, pairs=pairs
    )
    start = time.perf_counter()
    p = make_plan(old_v, new_v, init=init, new_units=new_units, noise=noise)
    # planning: reading layers, propagating unit ids through both graphs, pairing (not loading)
    timings["plan"] = time.perf_counter() - start + timings.get("analyse", 0.0)
    return p


def _output_model(new: ModelView) -> tuple[onnx.ModelProto, dict]:
    """The new model without the values of its large initializers, and those values by name
    (the new model's own, until the plan replaces them): no copy of a whole model."""
    model, gi = new.model, new.gi
    out = model_shell(model)
    data = {}
    for t in model.graph.initializer:
        if (gi.data is not None and t.name in gi.data) or t.ByteSize() >= MAP_MIN_BYTES:
            out.graph.initializer.add().CopyFrom(tensor_header(t))
            data[t.name] = UnchangedTensor(gi, t)
        else:
            out.graph.initializer.add().CopyFrom(t)
    return out, data


def surgery(
    old: ModelSource,
    new: ModelSource,
    *,
    init: str = "preserve",
    new_units: str = "keep",
    verify: bool = True,
    samples: int | None = None,
    seed: int = 0,
    atol: float = 1e-5,
    rtol: float = 1e-5,
    rename: dict[str, str] | None = None,
    strict: bool = False,
    max_bytes: int | None = None,
    progress: bool | None = None,
    noise: float = 0.0,
    perturb: str | dict[str, Any] | None = None,
    pairing: str = "auto",
    pairs: dict[str, str] | None = None,
    max_memory: int | str | None = None,
) -> Result:
    """Carry the old model's weights into the new model; loaded memory-mapped, written tensor by tensor.

    Args:
        old: the trained model, a path or an `onnx.ModelProto` (never modified).
        new: the changed architecture, a path or an `onnx.ModelProto` (never modified).
        init: "preserve" (new units start with zero influence), "keep" (only the copy) or "clone" (copies).
        new_units: how new output units start: "keep", "zero", "mean" or "copy:ID".
        verify: compare the result with the old model in onnxruntime.
        samples: random samples fed to both models (default: enough for 64 input vectors per unit).
        seed: the seed of those samples.
        atol: the absolute tolerance of the comparison.
        rtol: the relative tolerance of the comparison.
        rename: new port name -> old port name, for inputs and outputs renamed between the models.
        strict: raise NotPreservedError (exit code 3) when a surgery expected to preserve does not.
        max_bytes: the largest total of tensor bytes accepted (default 80% of memory).
        progress: False for silence, None for a progress bar on stderr when it is a terminal.
        noise: with init="clone", noise of this relative size added to the copies.
        perturb: an init lever on the plan: "small:TOL" or "shrink:L:S" (shrink and perturb).
        pairing: "ids", "names" or "auto" (default: ids, then names, then the graphs' structure).
        pairs: old layer id -> new layer id, set by hand.
        max_memory: bytes (or "2G") verification may use, one sub-graph at a time.

    Returns:
        A `Result`; a refused input or option raises SurgeryError (exit code 2).

    Examples:
        >>> onnx_surgery.surgery("models/cartpole_obs2.onnx", "models/cartpole_obs4.onnx").verification.preserved
        True
    """
    from . import perturb as _perturb

    samples, seed, atol, rtol = options.verification(samples=samples, seed_value=seed, atol=atol, rtol=rtol)
    options.flag(verify, "verify=")
    options.flag(strict, "strict=")
    max_memory = options.byte_size(max_memory, "max_memory=")
    if progress is not None:
        options.flag(progress, "progress=")
    options.surgery(init=init, noise=noise, pairing=pairing, rename=rename, pairs=pairs, max_bytes_value=max_bytes)
    lever = _perturb.parse(perturb)  # a bad spec fails before any work
    if lever is not None and lever["mode"] == "small":  # the stated tolerance is what "preserved" means then
        atol = max(atol, lever["tolerance"])
    timings: dict = {}
    planned: dict[str, Any] = dict(init=init, new_units=new_units, rename=rename, max_bytes=max_bytes, noise=noise)
    p = plan(old, new, timings=timings, pairing=pairing, pairs=pairs, **planned)
    start = time.perf_counter()
    out, data = _output_model(p.new)
    applied = apply_plan(p, out, data)
    p, notes = applied.plan, applied.notes
    timings["apply"] = time.perf_counter() - start
    result = Result(out, p, None, notes, inputs=(old, new), data=data, timings=timings, progress=progress)
    if perturb is not None:
        start = time.perf_counter()
        _perturb.apply(result, perturb, samples=samples, seed=seed)
        timings["perturb"] = time.perf_counter() - start
    if verify:
        _verify_result(
            result, out, data, strict, samples=samples, seed=seed, atol=atol, rtol=rtol, max_memory=max_memory
        )
    return result


def _verify_result(result: Result, out: onnx.ModelProto, data: dict | None, strict: bool, **checks: Any) -> None:
    """surgery()'s check of its result (`out` with the values in `data`) on onnxruntime, against the
    result's plan (a lever that moves the function says so in a new plan), with `checks` (samples,
    seed, atol, rtol); with strict, a surgery expected to preserve the old function that does not,
    or that could not be verified, raises NotPreservedError."""
    p = result.plan
    start = time.perf_counter()
    v = _verify(
        p.old, p.new, out, expected=p.expected_preserved, data=data, progress=Progress(result.progress), **checks
    )
    result.verification = v
    result.timings["verify"] = time.perf_counter() - start
    if strict and p.expected_preserved and not v.preserved:
        why = (
            f"could not be verified ({v.skipped})"
            if v.skipped
            else f"differs by {v.max_abs_diff:.3g} (atol {checks['atol']:g}, rtol {checks['rtol']:g})"
        )
        raise NotPreservedError(
            f"the surgery was expected to preserve the old function but {why}; nothing written "
            "(use --force to write anyway)",
            result,
        )


def verify_models(
    old: ModelSource,
    new: ModelSource,
    *,
    samples: int | None = None,
    seed: int = 0,
    atol: float = 1e-5,
    rtol: float = 1e-5,
    rename: dict[str, str] | None = None,
    max_memory: int | str | None = None,
) -> Verification:
    """Compare two models on shared unit ids, as surgery() does after applying a plan.

    Args:
        old: the reference model, a path or an `onnx.ModelProto`.
        new: the model compared with it, a path or an `onnx.ModelProto`.
        samples: random samples fed to both models (default: enough for 64 input vectors per unit).
        seed: the seed of those samples.
        atol: the absolute tolerance.
        rtol: the relative tolerance.
        rename: new port name -> old port name.
        max_memory: bytes (or "2G") the comparison may use (see `surgery`).

    Returns:
        The `Verification`: the differences per output and whether the models agree.

    Raises:
        SurgeryError: an input or an option is refused.

    Examples:
        >>> v = onnx_surgery.verify_models("models/cartpole_obs2.onnx", "cartpole_obs4.trained.onnx")
        >>> v.preserved
        True
    """
    samples, seed, atol, rtol = options.verification(samples=samples, seed_value=seed, atol=atol, rtol=rtol)
    max_memory = options.byte_size(max_memory, "max_memory=")
    rename = options.one_to_one(rename, "rename=", "new port", "old port")
    old_v, new_v = analyse_pair(old, new, rename=rename, pairing=None)
    v = _verify(old_v, new_v, new_v.model, samples=samples, seed=seed, atol=atol, rtol=rtol, max_memory=max_memory)
    v.of_surgery = False
    return v


def inspect(model: ModelSource) -> dict:
    """Layers, ids, kinds, shapes and unit ids as the tool sees them (what `inspect --json` prints).

    Args:
        model: a path or an `onnx.ModelProto`.

    Returns:
        A JSON-serialisable dict with the model's layers and ports.

    Raises:
        SurgeryError: the model is refused.

    Examples:
        >>> info = onnx_surgery.inspect("models/cartpole_obs4.onnx")
        >>> [layer["id"] for layer in info["layers"]]
        ['hidden.0', 'out']
    """
    return view_dict(analyse(load(model), _name(model, "the")))


def _mapping(value, what: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise options.OptionError(f"{what} must be a dict, got {type(value).__name__}")
    return value


def _id_list(value, what: str) -> list:
    if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
        raise options.OptionError(f"{what} must be a list of unit ids, got {type(value).__name__}")
    return list(value)


def view_dict(view: ModelView) -> dict:
    def port(p):
        return {"name": p.name, "axis": p.axis, "shape": p.shape, "units": p.units}

    layers = []
    for layer in view.layers:
        node = view.gi.node(layer.node)
        tensors = {
            s.name: {"name": s.tensor or None, "shape": list(s.shape), "axes": list(s.roles)}
            for s in layer.slots.values()
        }
        layers.append(
            {
                "id": layer.id,
                "kind": layer.kind,
                "node": node.name,
                "op": node.op_type,
                "tensors": tensors,
                "in_units": layer.in_ids,
                "out_units": layer.out_ids,
            }
        )
    return {
        "inputs": [port(p) for p in view.inputs.values()],
        "outputs": [port(p) for p in view.outputs.values()],
        "layers": layers,
    }


def annotate(
    model: ModelSource,
    *,
    units: dict[str, list[str]] | None = None,
    layers: dict[str, str] | None = None,
    axes: dict[str, int] | None = None,
) -> onnx.ModelProto:
    """A copy of `model` with unit ids of inputs/outputs and layer ids written into its metadata.

    Args:
        model: a path or an `onnx.ModelProto` (never modified).
        units: graph input or output name -> its unit ids, one per unit of its unit axis.
        layers: a node name or a weight (initializer) name -> a layer id.
        axes: graph input name -> its unit axis.

    Returns:
        The annotated copy.

    Raises:
        SurgeryError: a name that is not in the model, or ids that do not fit it.

    Examples:
        >>> m = onnx_surgery.annotate("models/cartpole_obs2.onnx", units={"q": ["left", "right"]},
        ...                           layers={"/hidden.0/Gemm": "encoder"})
        >>> onnx_surgery.save(m, "old.onnx")
        PosixPath('old.onnx')
    """
    units = {options.name(k, "units="): _id_list(v, f"units= {k!r}") for k, v in _mapping(units, "units=").items()}
    layers = {
        options.name(k, "layers="): options.name(v, f"layers= {k!r}") for k, v in _mapping(layers, "layers=").items()
    }
    axes = {options.name(k, "axes="): options.integer(v, f"axes= {k!r}") for k, v in _mapping(axes, "axes=").items()}
    m = load(model)
    out = onnx.ModelProto()
    out.CopyFrom(m)
    gi_names = {i.name for i in out.graph.input} | {o.name for o in out.graph.output}
    for tensor, ids in (units or {}).items():
        if tensor not in gi_names:
            raise SurgeryError(
                f"--units {tensor}=...: the model has no input or output named {tensor!r} "
                f"(it has {', '.join(sorted(gi_names))})"
            )
        ids = [str(u) for u in ids]
        idmod.check_distinct(ids, f"--units {tensor}")
        idmod.set_prop(out, contract.units_key(tensor), json.dumps(ids))
    for tensor, axis in (axes or {}).items():
        idmod.set_prop(out, contract.axis_key(tensor), str(int(axis)))
    for target, lid in (layers or {}).items():
        hits = [n for n in out.graph.node if n.name == target or (target in n.input[1:] and target)]
        if not hits:
            raise SurgeryError(f"--layer {target}={lid}: no node or weight named {target!r}")
        for n in hits:
            idmod.set_prop(n, contract.LAYER_ID, lid)
            keep = [p for p in n.metadata_props if p.key != contract.LAYER_ID_FROM]  # a user's id is an id, not a name
            del n.metadata_props[:]
            n.metadata_props.extend(keep)
    analyse(out, _name(model, "annotated"))  # the annotations must make sense: fail now, not at surgery time
    return out
