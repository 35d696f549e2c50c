"""Atomic publication of outputs: an output path is checked first (never an input or an input's
external data), files are written beside it under temporary names, synced, and renamed into place,
so a crash leaves either no output or a complete one.

Each write gives its data file a name of its own, `<output>.<16 hex>.data`, and the model names
it. The data file is complete and renamed before the model is renamed over the old one, and the
data files of earlier writes (that name and the older `<output>.data`) are removed only after:
a kill at any moment leaves a model beside the data it names."""

from __future__ import annotations

import errno
import os
import re
import secrets
from collections.abc import Iterable
from contextlib import suppress
from pathlib import Path

import onnx

from ..errors import SurgeryError
from .external import external_files

TEMP_PREFIX = ".onnx-surgery-"  # temporary files beside an output (a crash may leave them behind)
# O_EXCL: never an existing file; O_NOFOLLOW: never through a symlink planted under the name
_TEMP_FLAGS = (
    os.O_RDWR
    | os.O_CREAT
    | os.O_EXCL
    | getattr(os, "O_NOFOLLOW", 0)
    | getattr(os, "O_CLOEXEC", 0)
    | getattr(os, "O_BINARY", 0)
)


def temp_file(folder: Path, suffix: str) -> tuple[int, str]:
    """A new temporary file in `folder`: (open descriptor, path). Created with mode 0666, as open()
    creates a file, so that the umask (or the folder's default ACL) sets the permissions the output
    keeps after the rename; tempfile.mkstemp's 0600 would leave it readable by its owner only."""
    for _ in range(100):
        path = os.path.abspath(os.path.join(folder, f"{TEMP_PREFIX}{secrets.token_hex(8)}{suffix}"))
        try:
            return os.open(path, _TEMP_FLAGS, 0o666), path
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free temporary file name", str(folder))


def output_folder(out: Path) -> Path:
    """The folder an output goes to (temporary files are written there, so that renames stay atomic)."""
    return out.parent if str(out.parent) else Path(".")


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_output_path(out: str | os.PathLike, inputs: Iterable) -> None:
    """Refuse an output that is missing its folder, is a folder, or would replace an input or an input's external data."""
    out = Path(out)
    try:
        _check_output_path(out, inputs)
    # a name the system cannot take (NUL byte, too long, a symlink loop)
    except (OSError, ValueError, RuntimeError) as exc:
        raise SurgeryError(f"{out}: cannot write there: {getattr(exc, 'strerror', None) or exc}") from None


def _check_output_path(out: Path, inputs: Iterable) -> None:
    folder = output_folder(out)
    if not folder.exists():
        raise SurgeryError(f"{out}: destination folder {folder} does not exist")
    if not folder.is_dir():
        raise SurgeryError(f"{out}: destination {folder} is not a folder")
    if not out.name or out.name in (".", ".."):
        raise SurgeryError(f"{out}: give a file name for the output")
    if out.exists() and out.is_dir():
        raise SurgeryError(f"{out}: is a directory; give a file name for the output")
    for src in _paths(inputs):
        if _same_file(out, src) or os.path.realpath(out) == os.path.realpath(src):
            raise SurgeryError(f"{out}: is one of the input models; choose another output path")
        for used in external_files(src):
            if _same_file(out, used) or os.path.realpath(out) == str(used):
                raise SurgeryError(f"{out}: is the external data of the input model {src}; choose another output path")


def _paths(inputs: Iterable) -> list[Path]:
    """The inputs that are files (not models in memory, not None)."""
    return [Path(src) for src in inputs if src is not None and not isinstance(src, onnx.ModelProto)]


def new_data_name(out: Path) -> str:
    """A data file name of its own for this write of `out`."""
    return f"{out.name}.{secrets.token_hex(8)}.data"


def _earlier_data_files(out: Path, folder: Path, keep: str, inputs: Iterable) -> list[Path]:
    """Data files of earlier writes to `out`, never one an input reads."""
    pattern = re.compile(re.escape(out.name) + r"(\.[0-9a-f]{16})?\.data")
    protected = set()
    for src in _paths(inputs):
        protected |= {str(p) for p in external_files(src)}
        protected.add(os.path.realpath(src))
    try:
        names = os.listdir(folder)
    except OSError:
        return []
    return [
        folder / n
        for n in names
        if n != keep
        and pattern.fullmatch(n)
        and os.path.realpath(folder / n) not in protected
        and (folder / n).is_file()
    ]


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:  # pragma: no cover - a system without folder fds
        return
    try:
        with suppress(OSError):  # some file systems refuse fsync on folders
            os.fsync(fd)
    finally:
        os.close(fd)


def publish(
    out: Path, folder: Path, tmp_model: str, tmp_data: str | None, data_name: str | None, inputs: Iterable
) -> None:
    """Rename the written temp files into place: the data first, the model last, then drop older data files."""
    keep = data_name if tmp_data and data_name else ""
    if tmp_data and data_name:
        os.replace(tmp_data, folder / data_name)
        _fsync_folder(folder)
    os.replace(tmp_model, out)
    _fsync_folder(folder)
    for stale in _earlier_data_files(out, folder, keep, inputs):
        with suppress(OSError):  # left behind, harmless: nothing names it
            stale.unlink()


def fsync_write(fd: int, data: bytes) -> None:
    """Write all of `data` to `fd` and sync it."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]
    os.fsync(fd)


def atomic_write_text(path: Path, text: str, inputs: Iterable = ()) -> None:
    """Write a text file (a --report, say) atomically, after the same checks as a model."""
    check_output_path(path, list(inputs))
    folder = output_folder(path)
    fd, made = temp_file(folder, ".tmp")
    tmp: str | None = made
    try:
        try:
            fsync_write(fd, text.encode())
        finally:
            os.close(fd)
        os.replace(made, path)
        tmp = None
    finally:
        if tmp and os.path.exists(tmp):
            os.unlink(tmp)
