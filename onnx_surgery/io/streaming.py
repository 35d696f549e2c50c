"""The streaming writer: a model written tensor by tensor from the values it is given (arrays, views
of memory-mapped inputs, lazy tensors), chunk by chunk, so that no whole-model buffer is ever built.
Up to 2 GB in one file; above (or when asked), the values go to `<name>.<16 hex>.data` beside it,
4 KiB aligned. Both files are published atomically (atomic.py)."""

from __future__ import annotations

import errno
import os
from contextlib import suppress
from pathlib import Path
from typing import BinaryIO

import numpy as np
import onnx
from onnx import external_data_helper as ext

from ..errors import SurgeryError
from ..progress import Progress
from . import limits
from .atomic import new_data_name, publish, temp_file
from .lazy import FileSpan, LazyTensor, SpannedTensor, iter_chunks
from .tensors import copy_except, set_external, tensor_header
from .wire import GRAPH_INITIALIZER, MODEL_GRAPH, TENSOR_RAW_DATA, key_len


class Copier:
    """Writes a value whose bytes lie in a file as they are (an untouched tensor of either model) inside
    the kernel: os.copy_file_range, else os.sendfile; False when neither is possible (the caller then
    writes the value's chunks)."""

    STEP = 1 << 30

    def __init__(self) -> None:
        self.fds: dict[Path, int] = {}
        self.ok = hasattr(os, "copy_file_range") or hasattr(os, "sendfile")

    def copy(self, fh: BinaryIO, value: np.ndarray | LazyTensor, wb: _Writeback, progress: Progress) -> bool:
        where = value.file_range() if self.ok and isinstance(value, LazyTensor) else None
        if where is None or where[2] != int(value.nbytes):
            return False
        return self.copy_span(fh, FileSpan(*where), wb, progress)

    def copy_span(self, fh: BinaryIO, span: FileSpan, wb: _Writeback, progress: Progress) -> bool:
        """The span's bytes at the file's position, inside the kernel; False (nothing written) when
        that is not possible here."""
        if not self.ok:
            return False
        src, dst = self._fd(span.path), fh.fileno()
        start, done = os.lseek(dst, 0, os.SEEK_CUR), 0
        try:
            while done < span.length:
                n = self._step(src, dst, span.offset + done, min(self.STEP, span.length - done))
                if n <= 0:
                    raise OSError("no progress")
                done += n
                wb.wrote(n)
                progress.advance(n)
        except OSError:  # another file system, an old kernel: write from user space instead
            if done:
                progress.advance(-done)
            os.lseek(dst, start, os.SEEK_SET)
            os.ftruncate(dst, start)
            self.ok = False
            return False
        return True

    def read_span(self, span: FileSpan) -> np.ndarray:
        """The span's bytes read into memory (where they cannot be copied inside the kernel)."""
        out = np.empty(span.length, np.uint8)
        view, at = out.data, 0
        while at < span.length:
            n = os.preadv(self._fd(span.path), [view[at:]], span.offset + at)
            if n <= 0:
                raise SurgeryError(f"{span.path}: ended before the tensor's bytes (truncated while writing?)")
            at += n
        return out

    def _fd(self, path: Path) -> int:
        if path not in self.fds:
            self.fds[path] = os.open(path, os.O_RDONLY)
        return self.fds[path]

    @staticmethod
    def _step(src: int, dst: int, offset: int, count: int) -> int:
        if hasattr(os, "copy_file_range"):
            try:
                return os.copy_file_range(src, dst, count, offset)
            except OSError as exc:
                if exc.errno not in (errno.EXDEV, errno.ENOSYS, errno.EOPNOTSUPP, errno.EINVAL) or not hasattr(
                    os, "sendfile"
                ):
                    raise
        return os.sendfile(dst, src, offset, count)

    def close(self) -> None:
        for fd in self.fds.values():
            os.close(fd)
        self.fds.clear()


class _Sink:
    """One file being written: its writeback, the progress bar, and the copier for bytes that lie in files."""

    def __init__(self, fh: BinaryIO, progress: Progress, copier: Copier) -> None:
        self.fh, self.wb, self.progress, self.copier = fh, _Writeback(fh), progress, copier

    def raw(self, data: bytes) -> None:
        _write_all(self.fh, np.frombuffer(data, np.uint8))

    def value(self, value: np.ndarray | LazyTensor) -> None:
        """One tensor's bytes at the file's position: copied inside the kernel where they lie in a file
        (the whole tensor, or the spans of its pieces)."""
        fh, wb, progress, copier = self.fh, self.wb, self.progress, self.copier
        if copier.copy(fh, value, wb, progress):
            return
        pieces = value.pieces(limits.CHUNK_BYTES) if isinstance(value, SpannedTensor) else None
        for piece in pieces if pieces is not None else iter_chunks(value, limits.CHUNK_BYTES):
            if isinstance(piece, FileSpan):
                if copier.copy_span(fh, piece, wb, progress):
                    continue
                piece = copier.read_span(piece)
            _write_all(fh, piece)
            wb.wrote(piece.nbytes)
            progress.advance(piece.nbytes)


def _write_all(fh: BinaryIO, chunk: np.ndarray) -> None:
    # bytes: also for bfloat16 (ml_dtypes); `.data` is the array's memoryview (numpy's stubs give
    # ndarray the buffer protocol only from Python 3.12)
    view = np.ascontiguousarray(chunk).reshape(-1).view(np.uint8).data
    while view:
        n = fh.write(view)
        view = view[n:]


class _Writeback:
    """Start writing back what was written so far every WRITEBACK_BYTES (posix_fadvise DONTNEED starts
    the writeback of dirty pages), so that the disk works while the next tensors are computed and the
    final fsync has little left to wait for."""

    def __init__(self, fh: BinaryIO) -> None:
        self.fh, self.start, self.pending = fh, 0, 0

    def wrote(self, n: int) -> None:
        self.pending += n
        if self.pending >= limits.WRITEBACK_BYTES and hasattr(os, "posix_fadvise"):
            with suppress(OSError):  # advice only
                os.posix_fadvise(self.fh.fileno(), self.start, self.pending, os.POSIX_FADV_DONTNEED)
            self.start += self.pending
            self.pending = 0


def save_streaming(
    model: onnx.ModelProto,
    out: Path,
    folder: Path,
    data: dict,
    progress: Progress | None,
    external: bool | None = None,
    inputs: tuple | list = (),
) -> Path:
    """Write `model` with the values of the tensors in `data` taken from there, tensor by tensor.
    Up to 2 GB in one file; above, in `<name>.<16 hex>.data` beside it (4 KiB aligned)."""
    graph = model.graph
    for t in graph.initializer:
        if t.name not in data and ext.uses_external_data(t):
            raise SurgeryError(f"tensor {t.name!r} refers to external data that was not loaded; nothing written")
    sizes = {name: int(v.nbytes) for name, v in data.items()}
    head = onnx.ModelProto()
    copy_except(model, head, {"graph"})
    g = onnx.GraphProto()
    copy_except(graph, g, {"initializer"})
    headers = []
    inline_total = head.ByteSize() + g.ByteSize()
    for t in graph.initializer:
        h = tensor_header(t) if t.name in data else t
        headers.append(h)
        inline_total += h.ByteSize() + sizes.get(t.name, 0) + 16
    external = bool(external) or inline_total > limits.PROTOBUF_LIMIT - 2**20
    data_name = new_data_name(out)
    progress = progress or Progress(False)
    progress.start("writing", sum(sizes.values()), len(data))
    tmp_model = tmp_data = None
    copier = Copier()
    try:
        if external:
            fd, tmp_data = temp_file(folder, ".data.tmp")
            with os.fdopen(fd, "wb", buffering=0) as fh:
                _write_data_file(_Sink(fh, progress, copier), graph, headers, sizes, data, data_name)
                os.fsync(fh.fileno())
        fd, tmp_model = temp_file(folder, ".onnx.tmp")
        with os.fdopen(fd, "wb", buffering=0) as fh:
            _write_model_file(_Sink(fh, progress, copier), head, g, _pieces(graph, headers, sizes), data)
            os.fsync(fh.fileno())
        publish(out, folder, tmp_model, tmp_data, data_name, inputs)
        tmp_model = tmp_data = None
    finally:
        copier.close()
        progress.finish()
        for leftover in (tmp_model, tmp_data):
            if leftover and os.path.exists(leftover):
                os.unlink(leftover)
    return out


def _write_data_file(
    out: _Sink, graph: onnx.GraphProto, headers: list, sizes: dict, data: dict, data_name: str
) -> None:
    """The external data file: the given values and the model's own large inline tensors, 4 KiB aligned;
    their headers then name it, and their sizes are set to -1 (written externally)."""
    offset = 0
    for i, t in enumerate(graph.initializer):
        h = headers[i]
        n = sizes.get(t.name)
        if n is None and (not t.HasField("raw_data") or len(t.raw_data) < limits.EXTERNAL_MIN_BYTES):
            continue
        if n is None:  # an inline tensor of the model itself
            value, n = np.frombuffer(t.raw_data, np.uint8), len(t.raw_data)
            h = tensor_header(t)
        else:
            value = data[t.name]
        pad = (-offset) % 4096
        if pad:
            out.fh.write(b"\0" * pad)
            offset += pad
            out.wb.wrote(pad)
        out.value(value)
        set_external(h, data_name, offset, n)
        headers[i] = h
        offset += n
        out.progress.tensor_done(t.name)
        sizes[t.name] = -1  # written externally


def _pieces(graph: onnx.GraphProto, headers: list, sizes: dict) -> list[tuple[bytes, str | None, int]]:
    """Per initializer, the bytes that precede its values in the model file, its name and the values'
    size; (bytes, None, 0) when the header is the whole initializer."""
    pieces: list[tuple[bytes, str | None, int]] = []
    for t, h in zip(graph.initializer, headers):
        n = sizes.get(t.name)
        body = h.SerializeToString()
        if n is None or n < 0:
            pieces.append((key_len(GRAPH_INITIALIZER, len(body)) + body, None, 0))
        else:
            inner = len(body) + len(key_len(TENSOR_RAW_DATA, n)) + n
            pieces.append((key_len(GRAPH_INITIALIZER, inner) + body + key_len(TENSOR_RAW_DATA, n), t.name, n))
    return pieces


def _write_model_file(out: _Sink, head: onnx.ModelProto, g: onnx.GraphProto, pieces: list, data: dict) -> None:
    """The model file: the model's fields, then the graph's, then each initializer with its values."""
    out.raw(head.SerializeToString())
    g_bytes = g.SerializeToString()
    g_len = len(g_bytes) + sum(len(p) + n for p, _, n in pieces)
    out.raw(key_len(MODEL_GRAPH, g_len) + g_bytes)
    for prefix, name, _ in pieces:
        out.raw(prefix)
        if name is None:
            continue
        out.value(data[name])
        out.progress.tensor_done(name)
