"""Initialisation levers applied to a surgery's result, for training that follows it.

``small:TOL``     the positions `preserve` zeroes (columns of new inputs and new units) get small random
                  values: the new model's own initial values there, scaled down until the outputs move by
                  at most TOL (max abs) from the preserving surgery's on random inputs whose new input units
                  are active (standard normal, like the shared ones). A small gradient path into the new
                  units instead of exact zeros.
``shrink:L:S``    shrink and perturb (Ash and Adams 2020, "On warm-starting neural network training"):
                  every weight and bias of the plan's layers becomes L * surgery value + S * the new model's
                  own initial value (a fresh initialisation: the noise). Does not preserve the function.

The result's verification is run again on the changed weights and `Result.perturbation` says what was done."""

from __future__ import annotations

import numpy as np
from onnx import numpy_helper

from .errors import SurgeryError
from .init import along
from .io import LazyTensor
from .remap import sources
from .verify import auto_samples, headers_only, make_feeds, session
from .verify import verify as _verify

DEFAULTS = {"small": {"tolerance": 0.01}, "shrink": {"shrink": 0.8, "noise": 0.2}}  # the numbers of each mode
MODES = tuple(DEFAULTS)


def parse(spec) -> dict | None:
    """'small:0.01' / 'shrink:0.8:0.2' (or a dict with mode and its numbers) -> dict; None/'none' -> None."""
    if spec is None or spec == "none":
        return None
    if isinstance(spec, dict):
        d = dict(spec)
    else:
        given, *parts = str(spec).split(":")
        try:
            nums = [float(x) for x in parts]
        except ValueError:
            nums = None
        if given not in MODES or nums is None or len(nums) > len(DEFAULTS[given]):
            raise SurgeryError(
                f"--perturb {spec!r}: use small[:TOL] or shrink[:SHRINK[:NOISE]] (e.g. small:0.01, shrink:0.8:0.2)"
            )
        d = {"mode": given, **DEFAULTS[given], **dict(zip(DEFAULTS[given], nums))}
    mode = d.get("mode")
    if mode not in MODES:
        raise SurgeryError(f"perturb mode {mode!r}: use one of {', '.join(MODES)}")
    for k in ("tolerance", "shrink", "noise"):
        if k in d and not (np.isfinite(d[k]) and d[k] >= 0):
            raise SurgeryError(f"perturb {k} {d[k]!r}: must be a finite number >= 0")
    if mode == "small" and not d.get("tolerance", 0.0) > 0:
        raise SurgeryError("perturb small: the tolerance must be > 0")
    for k, v in DEFAULTS[mode].items():  # a dict's missing numbers
        d.setdefault(k, v)
    return d


def _values(result) -> dict:
    """The result's initializer values as arrays (new arrays: the result's own are not changed in place)."""
    if result.data is not None:
        return {k: (v.array() if isinstance(v, LazyTensor) else np.array(v)) for k, v in result.data.items()}
    return {t.name: numpy_helper.to_array(t) for t in result.model.graph.initializer}


def _store(result, values: dict) -> None:
    if result.data is not None:
        result.data.update(values)
        return
    for t in result.model.graph.initializer:
        if t.name in values:
            value = np.ascontiguousarray(values[t.name]).astype(numpy_helper.to_array(t).dtype)
            t.CopyFrom(numpy_helper.from_array(value, t.name))


def _outputs(result, values: dict, feeds: dict) -> list[np.ndarray]:
    model = result._model if result.data is not None else headers_only(result.model, values)
    return session(model, values).run(None, feeds)


def _active_feeds(plan, samples: int, seed: int) -> dict:
    """The verification's inputs for the new model, with its new input units drawn too."""
    _, feeds = make_feeds(plan.old, plan.new, samples, seed)
    rng = np.random.default_rng(seed + 1)
    out = {}
    for name, value in feeds.items():
        port = plan.new.inputs.get(name)
        old_port = plan.old.inputs.get(port.canonical) if port is not None else None
        if value.dtype.kind != "f" or port is None:
            out[name] = value
            continue
        if old_port is None:
            out[name] = rng.standard_normal(value.shape).astype(value.dtype)
            continue
        value = value.copy()
        if port.axis is not None and port.units and old_port.units:
            old_units = set(old_port.units)
            new_pos = [i for i, u in enumerate(port.units) if u not in old_units]
            if new_pos:
                idx = along(port.axis, new_pos)
                value[idx] = rng.standard_normal(value[idx].shape).astype(value.dtype)
        out[name] = value
    return out


def apply(result, spec, *, samples: int | None = None, seed: int = 0) -> dict | None:
    """Apply the lever `spec` (see parse) to `result`'s weights; returns (and stores as
    result.perturbation) what was done. samples None: at least 64, as many as the verification uses."""
    d = parse(spec)
    if d is None:
        return None
    plan = result.plan
    samples = max(64, auto_samples(plan.new)) if samples is None else samples
    srcs = sources(plan)
    values = _values(result)
    new_gi = plan.new.gi
    floats = [n for n in srcs if n in values and values[n].dtype.kind == "f"]
    own = {n: np.asarray(new_gi.array(n)) for n in floats}  # the new model's own initial values
    info = dict(d)
    if d["mode"] == "shrink":
        lam, sig = float(d["shrink"]), float(d["noise"])
        mixed = {n: lam * values[n].astype(np.float64) + sig * own[n].astype(np.float64) for n in floats}
        changed = {n: mixed[n].astype(values[n].dtype) for n in floats}
        info.update(tensors=len(changed), preserves=False)
        # the plan is a value: the result gets a new one that says why it is not preserved any more
        why = (
            f"shrink and perturb ({lam:g} x the surgery's weights + {sig:g} x the new model's own) "
            "moves the function by design"
        )
        plan = result.plan = plan.amended(reasons=(why,))
    else:
        masks = {n: m for n in own if (m := srcs[n].zeroed()).any()}  # the positions the surgery zeroed
        if not masks:
            nothing = "the surgery zeroed nothing (no new inputs or units): nothing to perturb"
            info.update(scale=0.0, max_abs_change=0.0, positions=0, note=nothing)
            result.perturbation = info
            result.notes.append("perturb small: nothing to perturb (no zeroed positions)")
            return info
        changed = _small(result, float(d["tolerance"]), masks, values, own, samples, seed, info)
    _store(result, changed)
    result.perturbation = info
    result.notes.append(describe(info))
    if result.verification is not None:
        checks = {k: getattr(result.verification, k) for k in ("samples", "seed", "atol", "rtol")}
        data = dict(result.data) if result.data is not None else None
        model = result._model if data is not None else result.model
        result.verification = _verify(plan.old, plan.new, model, expected=plan.expected_preserved, data=data, **checks)
    return info


Arrays = dict[str, np.ndarray]


def _small(
    result, tol: float, masks: Arrays, values: Arrays, own: Arrays, samples: int, seed: int, info: dict
) -> Arrays:
    """small:TOL: the zeroed positions (`masks`) get the new model's own values (`own`) scaled down until
    the outputs move by at most `tol`; the changed tensors (what was done goes in `info`)."""
    plan = result.plan
    rng = np.random.default_rng(seed)
    # the new model's own values there; where they are zero too (a zero init), unit normal noise
    noise = {}
    for n, m in masks.items():
        base = own[n].astype(np.float64)
        scale = float(np.std(base)) or 1.0
        fallback = rng.standard_normal(base.shape) * scale
        noise[n] = np.where(base != 0, base, fallback) * m
    feeds = _active_feeds(plan, samples, seed)
    ref = _outputs(result, values, feeds)

    def change(s: float) -> tuple[float, dict[str, np.ndarray]]:
        trial = dict(values)
        for n in masks:
            trial[n] = np.where(masks[n], s * noise[n], values[n]).astype(values[n].dtype)
        got = _outputs(result, trial, feeds)
        return max(
            float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64)))) if a.size else 0.0
            for a, b in zip(got, ref)
        ), trial

    s = 1.0
    delta, trial = change(s)
    for _ in range(60):
        if delta <= tol or not np.isfinite(delta) and s < 1e-30:
            break
        s = s * min(0.5, 0.9 * tol / delta) if np.isfinite(delta) and delta > 0 else s * 0.5
        delta, trial = change(s)
    if not delta <= tol:
        raise SurgeryError(f"perturb small: could not keep the outputs within {tol:g} (change {delta:.3g})")
    changed = {n: trial[n] for n in masks}
    info.update(
        scale=s,
        max_abs_change=delta,
        positions=int(sum(m.sum() for m in masks.values())),
        tensors=len(changed),
        measured_on=f"{samples} random inputs, new input units active",
    )
    return changed


def describe(info: dict) -> str:
    if info["mode"] == "shrink":
        return (
            f"perturb shrink: {info['tensors']} tensor(s) = {info['shrink']:g} x the surgery's values "
            f"+ {info['noise']:g} x the new model's own initial values (shrink and perturb; not preserving)"
        )
    return (
        f"perturb small: {info.get('positions', 0)} zeroed position(s) in {info.get('tensors', 0)} tensor(s) "
        f"= {info.get('scale', 0):.3g} x the new model's own values; outputs moved by "
        f"{info.get('max_abs_change', 0):.3g} <= {info['tolerance']:g} with the new inputs active"
    )
