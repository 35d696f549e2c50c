"""Where each position of a new initializer comes from, and remapping any array by it.

The plan's remaps move the old weights; the same index maps move anything shaped like an old
initializer the plan touched (an optimiser's moment tensors, an importance mask): copied positions
get the old values, every other position `fill` (zero: no history there)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import SurgeryError
from .planner import Plan
from .tensorplan import WEIGHT_SLOTS, axis_map, core_axes


@dataclass
class Source:
    """How one new initializer is filled from one old one."""
    new_tensor: str
    old_tensor: str               # "" when the new tensor has no source (a new layer)
    new_shape: tuple
    old_shape: tuple
    slot: str                     # weight, bias, ...
    maps: list | None = None      # per core axis of the new tensor: old position or -1
    roles: tuple = ()
    perm: tuple = ()              # core axes of the old tensor, in the new tensor's order
    old_core: tuple = ()
    new_core: tuple = ()

    def remap(self, old_array, fill: float = 0.0) -> np.ndarray:
        """`old_array` (shaped like the old tensor) moved into the new tensor's shape."""
        a = np.asarray(old_array)
        out = np.full(self.new_shape, fill, dtype=a.dtype if a.dtype.kind == "f" else np.float32)
        if self.maps is None:
            return out
        if tuple(a.shape) != tuple(self.old_shape):
            raise SurgeryError(f"remap of {self.new_tensor!r}: got an array of shape {list(a.shape)}, "
                               f"expected the old tensor {self.old_tensor!r}'s {list(self.old_shape)}")
        src = a.reshape(self.old_core).transpose(self.perm)
        core = out.reshape(self.new_core)
        sel_new = [np.flatnonzero(m >= 0) for m in self.maps]
        if all(len(s) for s in sel_new):
            core[np.ix_(*sel_new)] = src[np.ix_(*[m[s] for m, s in zip(self.maps, sel_new)])]
        return out

    def copied(self) -> np.ndarray:
        """Boolean mask of the new tensor: True where a value comes from the old tensor."""
        if self.maps is None:   # no source (a new layer): new_core is not set
            return np.zeros(self.new_shape, dtype=bool)
        mask = np.zeros(self.new_core, dtype=bool)
        sel = [np.flatnonzero(m >= 0) for m in self.maps]
        if all(len(s) for s in sel):
            mask[np.ix_(*sel)] = True
        return mask.reshape(self.new_shape)

    def zeroed(self) -> np.ndarray:
        """Positions `preserve` zeroes: a weight's columns (kernel taps) of new inputs, so that the
        new inputs and new units start with no influence."""
        if self.maps is None or self.slot not in WEIGHT_SLOTS:   # a new layer's init is its own
            return np.zeros(self.new_shape, dtype=bool)
        mask = np.zeros(self.new_core, dtype=bool)
        for axis, role in enumerate(self.roles):
            if role in ("in", "self") or role.startswith("k"):
                idx = [slice(None)] * len(self.roles)
                idx[axis] = np.flatnonzero(self.maps[axis] < 0)
                mask[tuple(idx)] = True
        return mask.reshape(self.new_shape)


def sources(plan: Plan) -> dict[str, Source]:
    """For each initializer of the new model that a layer of the plan uses: its Source."""
    out: dict[str, Source] = {}
    new_gi, old_gi = plan.new.gi, plan.old.gi
    for lp in plan.layers:
        if lp.status == "removed":
            continue
        for slot in lp.slots:
            name = slot.new_tensor
            if not name or name in out or slot.create:
                continue
            try:
                new_shape = tuple(new_gi.array(name).shape)
            except Exception:   # not an initializer (a weight computed by the graph)
                continue
            src = Source(name, "", new_shape, (), slot.name)
            if lp.status == "transferred" and lp.copy and slot.old_tensor:
                old_shape = tuple(old_gi.array(slot.old_tensor).shape)
                roles, new_core = core_axes(slot.roles, new_shape)
                old_roles, old_core = core_axes(slot.old_roles, old_shape)
                if sorted(roles) == sorted(old_roles):
                    perm = tuple(old_roles.index(r) for r in roles)
                    maps = [axis_map(r, new_core[a], old_core[perm[a]], lp.in_map, lp.out_map, slot.gates) for a, r in enumerate(roles)]
                    if all(m is not None and len(m) == new_core[a] for a, m in enumerate(maps)):
                        src = Source(name, slot.old_tensor, new_shape, old_shape, slot.name, maps, roles, perm,
                                     old_core, new_core)
            out[name] = src
    return out


def remap_state(plan: Plan, arrays: dict) -> dict[str, np.ndarray]:
    """Arrays shaped like old initializers (by old name) -> arrays shaped like the new initializers
    they feed (by new name). Copied positions carry the old values, new positions are zero; a new
    tensor whose source is not in `arrays` (or that has none) is all zeros."""
    out = {}
    for name, src in sources(plan).items():
        if src.old_tensor and src.old_tensor in arrays:
            out[name] = src.remap(arrays[src.old_tensor])
        else:
            out[name] = np.zeros(src.new_shape, dtype=np.float32)
    return out


def remap_like(plan: Plan, new_tensor: str, old_array) -> np.ndarray:
    """`old_array`, shaped like the old initializer that feeds `new_tensor`, moved into its shape."""
    srcs = sources(plan)
    if new_tensor not in srcs:
        raise SurgeryError(f"remap_like: {new_tensor!r} is not an initializer the surgery touched "
                           f"(those are {', '.join(sorted(srcs)) or 'none'})")
    return srcs[new_tensor].remap(old_array)
