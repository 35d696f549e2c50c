"""Index maps per axis: where each position of a new tensor comes from in the old one.

A map is an int64 array over the positions of one axis of the new tensor: the old position it
copies, or -1 (uncovered: filled as the tensor's plan says). Planning builds them; apply, the
optimiser-state remap and perturb only read them."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# slots whose uncovered input columns (and kernel taps) `preserve` zeroes, so new inputs have no influence
WEIGHT_SLOTS = ("weight", "recurrence", "table")


def centred_map(new: int, old: int) -> np.ndarray:
    """A kernel axis: the old taps centred in the new ones (3 -> 5 puts them at 1..3)."""
    off = (new - old) // 2
    m = np.arange(new, dtype=np.int64) - off
    m[(m < 0) | (m >= old)] = -1
    return m


def overlap_map(new: int, old: int) -> np.ndarray:
    """An axis without unit ids (a vocabulary, a size-only axis): the first min(new, old) positions."""
    m = np.arange(new, dtype=np.int64)
    m[m >= old] = -1
    return m


def gated(base: np.ndarray, gates: int, old_h: int) -> np.ndarray:
    """Repeat a per-unit map for each gate block of an axis holding `gates` blocks."""
    if gates == 1:
        return base
    return np.concatenate([np.where(base >= 0, base + g * old_h, -1) for g in range(gates)])


def core_axes(roles: Sequence[str], shape: Sequence[int]) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """Roles and shape without size-1 'none' axes (a bias stored as [M] or [1, M] is the same tensor)."""
    keep = [i for i, r in enumerate(roles) if not (r == "none" and shape[i] == 1)]
    return tuple(roles[i] for i in keep), tuple(int(shape[i]) for i in keep)


def axis_map(role: str, new_n: int, old_n: int, in_map: np.ndarray | None, out_map: np.ndarray | None,
             gates: int) -> np.ndarray | None:
    """The map of one axis by its role, from the layer's unit maps; None when it cannot be mapped
    (a recurrent layer's direction axis whose size changed)."""
    if role in ("in", "vocab"):
        return in_map
    if role == "out":
        return gated(out_map, gates, old_n // gates)
    if role == "self":
        return out_map
    if role == "dir":
        return np.arange(new_n) if new_n == old_n else None
    if role.startswith("k"):
        return centred_map(new_n, old_n)
    return overlap_map(new_n, old_n)  # none
