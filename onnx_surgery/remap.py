"""Where each position of a new initializer comes from, and remapping any array by it.

The plan's remaps move the old weights; the same index maps move anything shaped like an old
initializer the plan touched (an optimiser's moment tensors, an importance mask): copied positions
get the old values, every other position `fill` (zero: no history there)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .errors import SurgeryError
from .init import along
from .plan_value import Plan
from .tensorplan import WEIGHT_SLOTS, core_axes


@dataclass
class Source:
    """How one new initializer is filled from one old one."""

    new_tensor: str
    old_tensor: str  # "" when the new tensor has no source (a new layer)
    new_shape: tuple
    old_shape: tuple
    slot: str  # weight, bias, ...
    maps: list | None = None  # per core axis of the new tensor: old position or -1
    roles: tuple = ()
    perm: tuple = ()  # core axes of the old tensor, in the new tensor's order
    old_core: tuple = ()
    new_core: tuple = ()

    def remap(self, old_array, fill: float = 0.0) -> np.ndarray:
        """`old_array` (shaped like the old tensor) moved into the new tensor's shape."""
        a = np.asarray(old_array)
        out = np.full(self.new_shape, fill, dtype=a.dtype if a.dtype.kind == "f" else np.float32)
        if self.maps is None:
            return out
        if tuple(a.shape) != tuple(self.old_shape):
            raise SurgeryError(
                f"remap of {self.new_tensor!r}: got an array of shape {list(a.shape)}, "
                f"expected the old tensor {self.old_tensor!r}'s {list(self.old_shape)}"
            )
        src = a.reshape(self.old_core).transpose(self.perm)
        core = out.reshape(self.new_core)
        sel_new = [np.flatnonzero(m >= 0) for m in self.maps]
        if all(len(s) for s in sel_new):
            core[np.ix_(*sel_new)] = src[np.ix_(*[m[s] for m, s in zip(self.maps, sel_new)])]
        return out

    def copied(self) -> np.ndarray:
        """Boolean mask of the new tensor: True where a value comes from the old tensor."""
        if self.maps is None:  # no source (a new layer): new_core is not set
            return np.zeros(self.new_shape, dtype=bool)
        mask = np.zeros(self.new_core, dtype=bool)
        sel = [np.flatnonzero(m >= 0) for m in self.maps]
        if all(len(s) for s in sel):
            mask[np.ix_(*sel)] = True
        return mask.reshape(self.new_shape)

    def zeroed(self) -> np.ndarray:
        """Positions `preserve` zeroes: a weight's columns (kernel taps) of new inputs, so that the
        new inputs and new units start with no influence."""
        if self.maps is None or self.slot not in WEIGHT_SLOTS:  # a new layer's init is its own
            return np.zeros(self.new_shape, dtype=bool)
        mask = np.zeros(self.new_core, dtype=bool)
        for axis, role in enumerate(self.roles):
            if role in ("in", "self") or role.startswith("k"):
                mask[along(axis, np.flatnonzero(self.maps[axis] < 0))] = True
        return mask.reshape(self.new_shape)


def sources(plan: Plan) -> dict[str, Source]:
    """For each initializer of the new model that a layer of the plan uses: its Source, read from
    the plan's tensor plans (the first use of a tied tensor)."""
    out: dict[str, Source] = {}
    for tp in plan.tensors:
        if not tp.name or tp.name in out or tp.create or tp.shape is None:  # shape None: computed by the graph
            continue
        src = Source(tp.name, "", tp.shape, (), tp.slot)
        if tp.init == "copy" and tp.source and tp.old_shape is not None and tp.maps is not None and tp.complete():
            roles, new_core = core_axes(tp.roles, tp.shape)
            old_roles, old_core = core_axes(tp.old_roles, tp.old_shape)
            perm = tuple(old_roles.index(r) for r in roles)
            src = Source(
                tp.name, tp.source, tp.shape, tp.old_shape, tp.slot, list(tp.maps), roles, perm, old_core, new_core
            )
        out[tp.name] = src
    return out


def remap_state(plan: Plan, arrays: dict) -> dict[str, np.ndarray]:
    """Arrays shaped like old initializers (by old name) -> arrays shaped like the new initializers
    they feed (by new name). Copied positions carry the old values, new positions are zero; a new
    tensor whose source is not in `arrays` (or that has none) is all zeros.

    For optimiser state: Adam's moments move the way the weights moved.

    Args:
        plan: the surgery's plan (`result.plan`).
        arrays: old initializer name -> an array shaped like it.

    Returns:
        New initializer name -> the array moved into its shape.

    Examples:
        >>> res = onnx_surgery.surgery("models/cartpole_obs2.onnx", "models/cartpole_obs4.onnx")
        >>> moments = onnx_surgery.remap_state(res.plan, {"hidden.0.weight": np.ones((16, 2))})
        >>> moments["hidden.0.weight"].shape
        (16, 4)
    """
    out = {}
    for name, src in sources(plan).items():
        if src.old_tensor and src.old_tensor in arrays:
            out[name] = src.remap(arrays[src.old_tensor])
        else:
            out[name] = np.zeros(src.new_shape, dtype=np.float32)
    return out


def remap_like(plan: Plan, new_tensor: str, old_array: ArrayLike) -> np.ndarray:
    """`old_array`, shaped like the old initializer that feeds `new_tensor`, moved into its shape."""
    srcs = sources(plan)
    if new_tensor not in srcs:
        raise SurgeryError(
            f"remap_like: {new_tensor!r} is not an initializer the surgery touched "
            f"(those are {', '.join(sorted(srcs)) or 'none'})"
        )
    return srcs[new_tensor].remap(old_array)
