"""Memory-mapped tensors.

A surgery reads two models and writes one. Parsing a file with protobuf copies every tensor into
the message, and every read of `raw_data` copies it again. Instead, load(..., mapped=MappedData())
scans the file's wire format, parses only the small parts (graph, nodes, tensor headers) and leaves
the payload of each large tensor where it is: a read-only numpy view of the memory-mapped file (the
.onnx file itself, or its external data file, after the same safety checks)."""

from __future__ import annotations

import mmap
from contextlib import suppress
from pathlib import Path

import numpy as np
import onnx
from google.protobuf.message import DecodeError

from . import limits
from .tensors import MAPPABLE, np_dtype, set_raw, tensor_nbytes
from .wire import GRAPH_INITIALIZER, MODEL_GRAPH, TENSOR_RAW_DATA, fields


class MappedData:
    """Read-only arrays over memory-mapped model files, by tensor name.

    Pages are read from the file (page cache) when touched; release(name) drops a tensor's
    pages from the process again, so a model larger than memory can be walked tensor by tensor."""

    def __init__(self) -> None:
        self.arrays: dict[str, np.ndarray] = {}
        self._maps: dict[str, mmap.mmap] = {}
        self._where: dict[str, tuple[mmap.mmap, int, int]] = {}
        self._files: dict[str, tuple[Path, int, int]] = {}

    def _map(self, path: Path) -> mmap.mmap:
        key = str(path)
        if key not in self._maps:
            with open(path, "rb") as fh:
                self._maps[key] = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        return self._maps[key]

    def add(self, tensor: onnx.TensorProto, path: Path, offset: int, length: int) -> None:
        mm = self._map(path)
        dtype = np_dtype(tensor.data_type)
        arr = np.frombuffer(mm, dtype=dtype, count=length // dtype.itemsize, offset=offset)
        self.arrays[tensor.name] = arr.reshape(tuple(int(d) for d in tensor.dims))
        self._where[tensor.name] = (mm, offset, length)
        self._files[tensor.name] = (Path(path), offset, length)

    def file_range(self, name: str) -> tuple[Path, int, int] | None:
        """(file, offset, length) of a mapped tensor's bytes: the writer copies them inside the kernel."""
        return self._files.get(name)

    def __contains__(self, name: object) -> bool:
        return name in self.arrays

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def release(self, name: str | None = None) -> None:
        """Let the kernel drop the pages of `name` (None: of every tensor) from this process (they stay
        in the page cache)."""
        self._advise(name, "MADV_DONTNEED")

    def prefetch(self, name: str | None = None) -> None:
        """Ask the kernel to read the pages of `name` (None: of every tensor) ahead: large reads, not one
        page fault at a time."""
        self._advise(name, "MADV_WILLNEED")

    def _advise(self, name: str | None, advice_name: str) -> None:
        advice = getattr(mmap, advice_name, None)
        for n in list(self._where) if name is None else [name]:
            if n not in self._where or advice is None:
                continue
            mm, offset, length = self._where[n]
            start = offset - offset % mmap.PAGESIZE
            with suppress(OSError, ValueError):  # an old kernel: advice only
                mm.madvise(advice, start, min(len(mm), offset + length) - start)

    def nbytes(self) -> int:
        return sum(length for _, _, length in self._where.values())


def parse_mapped(path: Path, mapped: MappedData, where: str) -> onnx.ModelProto | None:
    """Parse the model without the payloads of its large initializers, which are mapped instead.
    None when the file is not laid out as expected: the caller then parses it as usual."""
    try:
        mm = mapped._map(path)
    except (OSError, ValueError):
        return None
    try:
        top, graph, inits = [], [], []
        graphs = 0
        for num, wt, fs, vs, ve in fields(mm, 0, len(mm)):
            if num == MODEL_GRAPH and wt == 2:
                graphs += 1
                for gnum, gwt, gfs, gvs, gve in fields(mm, vs, ve):
                    if gnum == GRAPH_INITIALIZER and gwt == 2:
                        inits.append((gvs, gve))
                    else:
                        graph.append(mm[gfs:gve])
            else:
                top.append(mm[fs:ve])
        if graphs != 1:
            return None
        model = onnx.ModelProto.FromString(b"".join(top))
        model.graph.MergeFromString(b"".join(graph))
        found = []
        for s, e in inits:
            keep, raw = [], None
            for num, wt, fs, vs, ve in fields(mm, s, e):
                if num == TENSOR_RAW_DATA and wt == 2:
                    raw = (fs, vs, ve)  # the last one wins, as in protobuf
                else:
                    keep.append(mm[fs:ve])
            t = model.graph.initializer.add()
            t.MergeFromString(b"".join(keep))
            if raw is None:
                continue
            if raw[2] - raw[1] >= limits.MAP_MIN_BYTES and t.data_type in MAPPABLE and not t.external_data:
                found.append((t, raw[1], raw[2] - raw[1]))
            else:
                t.raw_data = mm[raw[1] : raw[2]]
    except (DecodeError, RuntimeError, ValueError, IndexError, UnicodeDecodeError):
        return None
    for t, offset, length in found:
        if any(d < 0 for d in t.dims) or length != tensor_nbytes(t):
            t.raw_data = mm[offset : offset + length]  # left to the usual checks, which refuse it
            continue
        mapped.add(t, path, offset, length)
    return model


def map_external(model: onnx.ModelProto, base: Path, found: list, mapped: MappedData) -> None:
    """Checked external tensors: large ones are mapped, small ones read into raw_data (shape inference needs them)."""
    for tensor, path, offset, length in found:
        if length >= limits.MAP_MIN_BYTES and tensor.data_type in MAPPABLE:
            mapped.add(tensor, path, offset, length)
        else:
            with open(path, "rb") as fh:
                fh.seek(offset)
                set_raw(tensor, fh.read(length))
