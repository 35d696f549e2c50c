"""save(): a model written atomically, whole, or tensor by tensor from given values (streaming.py)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import onnx

from . import limits
from .atomic import check_output_path, fsync_write, new_data_name, output_folder, publish, temp_file
from .streaming import save_streaming
from .tensors import all_tensors, set_external

if TYPE_CHECKING:
    from ..progress import Progress


def save(
    model: onnx.ModelProto,
    path: str | os.PathLike,
    *,
    inputs: tuple | list = (),
    data: dict | None = None,
    progress: Progress | None = None,
    external: bool | None = None,
) -> Path:
    """Write atomically. Models over 2 GB put their tensors in `<name>.<16 hex>.data` beside the output.

    A temp file in the destination folder, fsynced, then renamed: a kill at any moment leaves no
    output or a complete one.

    Args:
        model: the model to write.
        path: where to write it.
        inputs: paths the output must not be (also through a link): the models it was made from.
        data: initializer names -> their values (arrays or LazyTensors): those are written from
            there, tensor by tensor, whatever the model holds.
        progress: a progress bar to advance by the bytes written.
        external: with `data`, True writes external data whatever the size.

    Returns:
        The path written.

    Raises:
        SurgeryError: the output is one of `inputs`, or cannot be written.

    Examples:
        >>> model = onnx_surgery.annotate("models/cartpole_obs2.onnx", units={"q": ["left", "right"]})
        >>> onnx_surgery.save(model, "old.onnx", inputs=["models/cartpole_obs2.onnx"])
        PosixPath('old.onnx')
    """
    out = Path(path)
    check_output_path(out, list(inputs))
    folder = output_folder(out)
    if data is not None:
        return save_streaming(model, out, folder, data, progress, external, inputs)
    size = model.ByteSize()
    tmp_model = None
    tmp_data = data_name = None
    try:
        if size > limits.PROTOBUF_LIMIT - 2**20:
            data_name = new_data_name(out)
            fd, tmp_data = temp_file(folder, ".data.tmp")
            offset = 0
            with os.fdopen(fd, "wb") as fh:
                for tensor in all_tensors(model):
                    if not tensor.HasField("raw_data") or len(tensor.raw_data) < limits.EXTERNAL_MIN_BYTES:
                        continue
                    pad = (-offset) % 4096
                    fh.write(b"\0" * pad)
                    offset += pad
                    raw = tensor.raw_data
                    fh.write(raw)
                    set_external(tensor, data_name, offset, len(raw))
                    offset += len(raw)
                fh.flush()
                os.fsync(fh.fileno())
        fd, tmp_model = temp_file(folder, ".onnx.tmp")
        try:
            fsync_write(fd, model.SerializeToString())
        finally:
            os.close(fd)
        publish(out, folder, tmp_model, tmp_data, data_name, inputs)
        tmp_model = tmp_data = None
    finally:
        for leftover in (tmp_model, tmp_data):
            if leftover and os.path.exists(leftover):
                os.unlink(leftover)
    return out
