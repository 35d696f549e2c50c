"""load(): a model from a path, checked before anything is computed from it (see checks.py and
external.py), its large tensors memory-mapped on request (see mapped.py)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import onnx
from google.protobuf.message import DecodeError
from onnx import external_data_helper as ext

from ..errors import SurgeryError
from . import limits
from .checks import check_inline_sizes, check_structure
from .external import load_external
from .mapped import MappedData, parse_mapped
from .tensors import all_tensors, first_line

# what load() accepts: a path, or a model already in memory (never modified)
ModelSource = str | os.PathLike | onnx.ModelProto


def load(
    source: ModelSource, *, what: str = "model", max_bytes: int | None = None, mapped: MappedData | None = None
) -> onnx.ModelProto:
    """Load a model from a path (safely) or accept a ModelProto as it is.

    A path is checked before anything is allocated (a regular ONNX file under 2 GB, known opsets,
    declared sizes that match the bytes present, external data only inside the model's folder;
    see the threat model).

    Args:
        source: a path, or an `onnx.ModelProto` (checked, never modified).
        what: how messages name the model ("old", "new").
        max_bytes: the largest total of tensor bytes accepted (default 80% of memory).
        mapped: a MappedData: the payloads of large tensors are not parsed, they stay in the
            files, memory-mapped, as read-only arrays in `mapped` (the model holds their headers).

    Returns:
        The model.

    Raises:
        SurgeryError: the file or the model is refused, in one line.

    Examples:
        >>> model = onnx_surgery.load("models/cartpole_obs2.onnx")
        >>> [i.name for i in model.graph.input]
        ['obs']
    """
    if max_bytes is None:
        max_bytes = int(limits.machine_memory_bytes() * limits.DEFAULT_MAX_BYTES_FRACTION)
    if isinstance(source, onnx.ModelProto):
        model = source
        where = f"{what} model"
        check_structure(model, where)
        for tensor in all_tensors(model):
            if ext.uses_external_data(tensor):
                raise SurgeryError(
                    f"{where}: tensor {tensor.name!r} keeps its data in an external file; "
                    "pass the model's path, or load it with its external data first"
                )
    else:
        path = Path(source)
        where = str(path)
        try:
            st = path.stat()
        except FileNotFoundError:
            raise SurgeryError(f"{path}: no such file") from None
        except (OSError, ValueError) as exc:
            raise SurgeryError(f"{path}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
        if stat.S_ISDIR(st.st_mode):
            raise SurgeryError(f"{path}: is a directory, not an ONNX model file")
        if not stat.S_ISREG(st.st_mode):
            raise SurgeryError(f"{path}: is not a regular file (a pipe or device?), not an ONNX model file")
        size = st.st_size
        if size == 0:
            raise SurgeryError(f"{path}: file is empty, not an ONNX model")
        if size > limits.PROTOBUF_LIMIT:
            raise SurgeryError(
                f"{path}: file is over 2 GB; protobuf cannot hold it (save the weights as external data)"
            )
        parsed = parse_mapped(path, mapped, where) if mapped is not None else None
        model = parsed if parsed is not None else _parse_whole(path)
        check_structure(model, where)
        load_external(model, path, max_bytes, mapped)
    check_inline_sizes(model, where, max_bytes, mapped)
    return model


def _parse_whole(path: Path) -> onnx.ModelProto:
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise SurgeryError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        model = onnx.ModelProto()
        model.ParseFromString(data)
    except (DecodeError, RuntimeError, ValueError, UnicodeDecodeError) as exc:
        raise SurgeryError(f"{path}: not an ONNX model (cannot parse: {first_line(exc)})") from None
    except Exception as exc:  # noqa: BLE001 - protobuf raises assorted types on garbage
        raise SurgeryError(f"{path}: not an ONNX model (cannot parse: {type(exc).__name__})") from None
    return model
