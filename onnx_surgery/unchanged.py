"""A tensor of the new model that the surgery leaves as it is: read (or memory-mapped) only when
the writer asks for its bytes, so that an untouched tensor is never copied in user space."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import onnx

from .io import tensor_nbytes
from .io.lazy import iter_chunks


class UnchangedTensor:
    """The values of `tensor` as the graph index `gi` holds them (mapped or parsed). An
    io.LazyTensor; nothing is kept, so keep() is array() and drop() has nothing to forget."""

    def __init__(self, gi: Any, tensor: onnx.TensorProto):
        self.gi, self.name = gi, tensor.name
        self.nbytes = tensor_nbytes(tensor)

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        a = self.array()
        return a if dtype is None else a.astype(dtype)

    def array(self) -> np.ndarray:
        return self.gi.array(self.name)

    def keep(self) -> np.ndarray:
        return self.array()

    def drop(self) -> None:
        pass

    def file_range(self) -> Any:
        """Where its bytes lie, when mapped: the writer copies them inside the kernel."""
        return self.gi.file_range(self.name)

    def iter_chunks(self, limit: int) -> Iterator[np.ndarray]:
        self.gi.prefetch(self.name)
        for chunk in iter_chunks(self.gi.array(self.name), limit):
            yield chunk
            self.gi.release(self.name)
