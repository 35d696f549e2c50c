"""External data, contained: a model's external tensors are read only from regular files inside its own
folder (no absolute path, no '..', no symlink out, no hard link), and only the bytes their offset and
length name, checked against the file and the shape before anything is read."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import onnx
from onnx import external_data_helper as ext

from ..errors import SurgeryError
from .mapped import MappedData, map_external
from .tensors import all_tensors, first_line, tensor_nbytes

EXTERNAL_KEYS = ("location", "offset", "length", "checksum")


def _external_info(tensor: onnx.TensorProto, where: str) -> dict[str, str]:
    info: dict[str, str] = {}
    for e in tensor.external_data:
        if e.key not in EXTERNAL_KEYS:
            raise SurgeryError(
                f"{where}: unknown external data key {e.key[:40]!r} (allowed: {', '.join(EXTERNAL_KEYS)})"
            )
        if e.key in info:
            raise SurgeryError(f"{where}: external data key {e.key!r} is given twice")
        info[e.key] = e.value
    return info


def _safe_external_path(base: Path, location: str, where: str) -> Path:
    if "\0" in location:
        raise SurgeryError(f"{where}: external data location {location!r} holds a NUL byte; refused")
    if not location or os.path.isabs(location) or location.startswith(("/", "\\")) or ":" in location[:3]:
        raise SurgeryError(
            f"{where}: external data location {location!r} must be a relative path inside the model's folder"
        )
    parts = Path(location).parts
    if any(p in ("..", "") for p in parts):
        raise SurgeryError(f"{where}: external data location {location!r} leaves the model's folder ('..' is refused)")
    path = base / location
    try:
        real_base = base.resolve()
        real = path.resolve()
        if real_base not in real.parents and real != real_base:
            raise SurgeryError(
                f"{where}: external data {location!r} resolves outside the model's folder (symlink); refused"
            )
        if not real.exists():
            raise SurgeryError(f"{where}: external data file {location!r} is missing beside the model")
        st = real.stat()
    except (OSError, RuntimeError) as exc:  # RuntimeError: a symlink loop (pathlib)
        raise SurgeryError(
            f"{where}: external data location {location[:80]!r}: {getattr(exc, 'strerror', None) or exc}"
        ) from None
    if not stat.S_ISREG(st.st_mode):
        raise SurgeryError(f"{where}: external data {location!r} is not a regular file")
    if st.st_nlink > 1:
        raise SurgeryError(
            f"{where}: external data file {location!r} has several hard links; copy it into the model's folder first"
        )
    return real


# external data files read by load(), by model file: check_output_path never lets the output replace one
_EXTERNAL_FILES: dict[str, set[Path]] = {}


def _key(path: str | os.PathLike) -> str:
    try:
        return str(Path(path).resolve())
    except (OSError, ValueError, RuntimeError):
        return str(path)


def load_external(model: onnx.ModelProto, model_path: Path, max_bytes: int, mapped: MappedData | None = None) -> None:
    """Check every external tensor, then read its bytes into raw_data, or with `mapped`, memory-map them."""
    base = model_path.parent
    total = 0
    found = []
    for tensor in all_tensors(model):
        if not ext.uses_external_data(tensor):
            continue
        where = f"{model_path}: tensor {tensor.name!r}"
        info = _external_info(tensor, where)
        path = _safe_external_path(base, info.get("location", ""), where)
        _EXTERNAL_FILES.setdefault(_key(model_path), set()).add(path)
        size = path.stat().st_size
        try:
            offset = int(info.get("offset", 0))
            length = int(info["length"]) if "length" in info else size - offset
        except ValueError:
            raise SurgeryError(f"{where}: external data offset/length are not integers") from None
        need = tensor_nbytes(tensor)
        if offset < 0 or length < 0 or offset + length > size:
            raise SurgeryError(
                f"{where}: external data asks for bytes {offset}..{offset + length} but {path.name} has {size}"
            )
        if length != need:
            raise SurgeryError(f"{where}: shape needs {need} bytes, external data holds {length}")
        total += length
        if total > max_bytes:
            raise SurgeryError(
                f"{model_path}: tensors need more than --max-bytes {max_bytes} bytes; raise --max-bytes if this is intended"
            )
        found.append((tensor, path, offset, length))
    if found and mapped is not None:
        try:
            map_external(model, base, found, mapped)
        except (OSError, ValueError) as exc:
            raise SurgeryError(f"{model_path}: cannot read external data: {first_line(exc)}") from None
    elif total:
        try:
            ext.load_external_data_for_model(model, str(base))
        except Exception as exc:  # noqa: BLE001 - onnx's own checks (it re-checks what we checked) or a file changed meanwhile
            raise SurgeryError(
                f"{model_path}: cannot read external data: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
            ) from None


def external_files(model_path: str | os.PathLike) -> set[Path]:
    """The external data files load() read for the model at `model_path` (an output must not replace one)."""
    return _EXTERNAL_FILES.get(_key(model_path), set())
