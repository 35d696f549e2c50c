"""A remapped tensor left lazy: computed when it is written, in slabs of rows, so that a tensor
larger than memory is never whole; where whole rows of it, or the start of each row, are an old
tensor's rows as they lie in its file, the writer copies those bytes inside the kernel instead
(io.FileSpan): no page faults on the mapping, no buffer, no write from user space."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, Literal

import numpy as np

from .io import FileSpan
from .io.lazy import iter_chunks
from .plan_value import LayerPlan, SlotPlan
from .tensorplan import core_axes

# a row start shorter than this is copied in user space: a system call per row would cost more
MIN_SPAN_BYTES = 1 << 14


def slab_axis(shape) -> int:
    """The axis slabs are cut along: the first longer than 1 (slabs of it are contiguous in C order)."""
    return next((i for i, n in enumerate(shape) if n > 1), len(shape))


class RemappedTensor:
    """A remapped tensor computed when it is written, in slabs of rows of its first axis; array()
    computes it whole (verification, Result.model). An io.LazyTensor and an io.SpannedTensor.
    `applier` is the apply.Applier that planned it (its remap() computes the slabs)."""

    def __init__(
        self, applier: Any, lp: LayerPlan, slot: SlotPlan, new: np.ndarray, old: np.ndarray, counted: bool = False
    ):
        self.applier, self.lp, self.slot, self.new, self.old = applier, lp, slot, new, old
        self.count = not counted  # the old values' NaN/Inf are counted by the slabs unless counted before
        self.shape, self.dtype, self.nbytes = new.shape, new.dtype, new.nbytes
        core = core_axes(slot.roles, new.shape)[1]
        self.rows = core[slab_axis(core)]
        self.row_bytes = max(1, self.nbytes // max(1, self.rows))
        self._whole: np.ndarray | None = None

    @staticmethod
    def possible(applier: Any, lp: LayerPlan, slot: SlotPlan, new: np.ndarray) -> bool:
        roles, core = core_axes(slot.roles, new.shape)
        ax = slab_axis(core)
        if ax >= len(core):
            return False
        # new output units are placed by absolute position, the mean of old units needs them all
        return not (lp.new_outputs and "out" in roles and (roles[ax] == "out" or applier.plan.new_units == "mean"))

    @classmethod
    def make(cls, applier, lp, slot, new, old, counted: bool = False):
        first = applier.remap(lp, slot, new, old, rows=(0, 0))  # checks the layout, gives the key
        if first is None:
            return None
        return cls(applier, lp, slot, new, old, counted), first[1], first[2]

    def slab(self, lo: int, hi: int) -> np.ndarray:
        return self.applier.remap(self.lp, self.slot, self.new, self.old, rows=(lo, hi), count=self.count)[0]

    def array(self) -> np.ndarray:
        return self._whole if self._whole is not None else self.slab(0, self.rows).reshape(self.shape)

    def __array__(self, dtype=None, copy=None):
        a = self.array()
        return a if dtype is None else a.astype(dtype)

    def keep(self) -> np.ndarray:
        """Compute it whole once and keep it (verification runs on it, then it is written)."""
        self._pages("prefetch")
        self._whole = self.array()
        self._pages("release")  # the inputs' pages: the tensor is computed, they are not needed again
        return self._whole

    def drop(self) -> None:
        self._whole = None

    def file_range(self) -> None:
        """Computed, not read: its bytes lie in no one file range."""
        return None

    def _pages(self, advice: Literal["prefetch", "release"]) -> None:
        """Read ahead ("prefetch") or drop ("release") the mapped pages of the tensors the slabs read."""
        getattr(self.applier.plan.new.gi, advice)(self.slot.new_tensor)
        if self.slot.old_tensor:
            getattr(self.applier.old_gi, advice)(self.slot.old_tensor)

    def iter_chunks(self, limit: int):
        if self._whole is not None:
            yield from iter_chunks(self._whole, limit)
            return
        step = max(1, limit // self.row_bytes)
        self._pages("prefetch")
        for lo in range(0, self.rows, step):
            chunk = self.slab(lo, min(self.rows, lo + step))
            yield chunk.reshape(-1)
            self._pages("release")

    def pieces(self, limit: int) -> Iterator[np.ndarray | FileSpan]:
        """Its values in C order: the rows the old tensor holds as they are, as spans of its file
        (whole rows, or each row's start with its computed end); the other rows in computed slabs."""
        copy = self._row_copy()
        if copy is None:
            yield from self.iter_chunks(limit)
            return
        rows, k, path, start, old_row = copy
        width = self.row_bytes // self.dtype.itemsize
        step = max(1, limit // self.row_bytes)
        old_core = self.old.reshape(-1, old_row // self.dtype.itemsize)
        for lo, hi, copied in _row_runs(rows, step, whole=k == width):
            if not copied:
                self._pages("prefetch")
                yield self.slab(lo, hi).reshape(-1)
                self._pages("release")
                continue
            if self.count:  # NaN/Inf of the old rows, read from the mapping (the one pass that reads them)
                for at in range(lo, hi, step):  # a slab's worth at a time, its pages dropped after
                    self.applier.count_rows(self.slot.old_tensor, old_core, 0, rows[at : min(hi, at + step)])
                    self.applier.old_gi.release(self.slot.old_tensor)
            if k == width:
                yield FileSpan(path, start + int(rows[lo]) * old_row, (hi - lo) * self.row_bytes)
                continue
            ends = self.applier.remap(self.lp, self.slot, self.new, self.old, rows=(lo, hi), count=False, cols=k)[0]
            self.applier.plan.new.gi.release(self.slot.new_tensor)
            for i in range(hi - lo):
                yield FileSpan(path, start + int(rows[lo + i]) * old_row, k * self.dtype.itemsize)
                yield ends[i]

    def _row_copy(self) -> tuple[np.ndarray, int, Any, int, int] | None:
        """(row map, k, old file, its offset, old row bytes) when every copied row of this 2-d tensor
        starts with the first k values of an old row, unchanged, in the old tensor's file, and the rest
        of each row copies nothing old; else None (the slabs compute it all)."""
        name = self.slot.old_tensor
        if self._whole is not None or not name:
            return None
        where = self.applier.old_gi.file_range(name)
        tp = self.applier.tensor(self.lp, self.slot)
        roles, shape = core_axes(self.slot.roles, self.shape)
        old_roles, old_shape = core_axes(self.slot.old_roles or self.slot.roles, self.old.shape)
        if where is None or len(shape) != 2 or shape[0] < 2 or tuple(roles) != tuple(old_roles) or tp.maps is None:
            return None
        mapped = self.applier.old_gi.array(name)
        if mapped.dtype != self.dtype or where[2] != mapped.nbytes or len(old_shape) != 2:
            return None  # a cast, or bytes not as they lie: computed
        if tp.share or tp.noisy is not None or any(f.value != "zero" for f in tp.fills):
            return None  # --init clone's shares and noise, a mean fill: computed
        rows, cols = tp.maps
        if rows is None or cols is None:
            return None
        same = cols == np.arange(len(cols))
        k = len(cols) if same.all() else int(np.argmin(same))
        if k * self.dtype.itemsize < MIN_SPAN_BYTES or k > old_shape[1] or (cols[k:] >= 0).any():
            return None
        return rows, k, where[0], int(where[1]), old_shape[1] * self.dtype.itemsize


def _row_runs(rows: np.ndarray, step: int, whole: bool) -> Iterator[tuple[int, int, bool]]:
    """(lo, hi, copied): runs of rows that are all copied from old rows (consecutive ones, of any
    length, when whole rows are copied; else at most `step`) or all computed (at most `step`)."""
    n, lo = len(rows), 0
    while lo < n:
        copied = bool(rows[lo] >= 0)
        hi = lo + 1
        while hi < n and bool(rows[hi] >= 0) == copied and (hi - lo < step or copied and whole):
            if copied and whole and rows[hi] != rows[hi - 1] + 1:
                break
            hi += 1
        yield lo, hi, copied
        lo = hi
