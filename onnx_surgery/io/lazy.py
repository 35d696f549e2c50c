"""The one interface of a tensor value that is not an array in memory yet.

A surgery's output values are numpy arrays (new values, or read-only views of memory-mapped
inputs) or lazy tensors: a tensor of the new model left as it is, read when written (api), or a
remapped tensor computed slab by slab as it is written (apply). Verification, saving and the init
levers ask for what they need through this protocol (onnx-ir's TensorProtocol plays the same part)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class LazyTensor(Protocol):
    """A tensor value computed or read on demand."""

    nbytes: int  # bytes of its values, C order

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        """The whole value (np.asarray)."""
        ...

    def array(self) -> np.ndarray:
        """The whole value, computed (or read) if need be; not kept."""
        ...

    def keep(self) -> np.ndarray:
        """The whole value, computed once and kept until drop() (verification runs on it, then it is written)."""
        ...

    def drop(self) -> None:
        """Forget what keep() kept."""
        ...

    def iter_chunks(self, limit: int) -> Iterator[np.ndarray]:
        """Its values in C order, flat, in chunks of at most about `limit` bytes."""
        ...

    def file_range(self) -> tuple[Path, int, int] | None:
        """(file, offset, length) where its bytes lie as they are, or None: the writer then copies
        them inside the kernel."""
        ...


@dataclass(frozen=True)
class FileSpan:
    """Bytes of a tensor's values that lie in a file as they are (a run of an old tensor's rows):
    the writer copies them inside the kernel instead of through a buffer."""

    path: Path
    offset: int
    length: int


@runtime_checkable
class SpannedTensor(Protocol):
    """A lazy tensor whose values are partly spans of a file: it gives them as pieces."""

    def pieces(self, limit: int) -> Iterator[np.ndarray | FileSpan]:
        """Its values in C order: flat chunks of at most about `limit` bytes, and file spans."""
        ...


def iter_chunks(value: np.ndarray | LazyTensor, limit: int) -> Iterator[np.ndarray]:
    """C-order chunks of a tensor value, an array or a lazy tensor."""
    if isinstance(value, LazyTensor):
        yield from value.iter_chunks(limit)
        return
    flat = np.ascontiguousarray(value).reshape(-1)
    step = max(1, limit // max(1, flat.itemsize))
    for lo in range(0, flat.size, step):
        yield flat[lo : lo + step]
