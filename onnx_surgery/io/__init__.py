"""Safe loading and atomic saving, by job:

  limits.py     the sizes io works with (tunable here: onnx_surgery.io.CHUNK_BYTES = ...)
  tensors.py    facts about a TensorProto: element sizes, byte counts, header, every tensor of a model
  checks.py     what a model must be before anything is computed from it (header, text, sizes)
  external.py   external data, contained in the model's folder and checked before it is read
  wire.py       the protobuf wire format, the little of it needed to map payloads in place
  mapped.py     memory-mapped tensors (MappedData)
  lazy.py       LazyTensor: the protocol of a value that is not an array in memory yet
  loading.py    load()
  atomic.py     output path checks and atomic publication (temporary file, fsync, rename)
  streaming.py  the writer that streams a model tensor by tensor
  saving.py     save()

Loading never follows external data outside the model's own folder and checks every external
tensor's offset and length against the file before reading it. Saving writes beside the
destination and renames into place, so a crash leaves either no output or a complete one; it
refuses to write over an input. External data gets a file name of its own on every write."""

from __future__ import annotations

import sys
import types
from typing import Any

from . import limits
from .atomic import atomic_write_text, check_output_path, new_data_name
from .checks import RUNTIME_DOMAINS, check_header
from .external import EXTERNAL_KEYS
from .lazy import FileSpan, LazyTensor, SpannedTensor
from .limits import machine_memory_bytes
from .loading import ModelSource, load
from .mapped import MappedData
from .saving import save
from .tensors import all_tensors, copy_except, model_shell, tensor_header, tensor_nbytes, tensor_numel

__all__ = [
    "EXTERNAL_KEYS",
    "RUNTIME_DOMAINS",
    "FileSpan",
    "LazyTensor",
    "SpannedTensor",
    "MappedData",
    "ModelSource",
    "all_tensors",
    "atomic_write_text",
    "check_header",
    "check_output_path",
    "copy_except",
    "load",
    "machine_memory_bytes",
    "model_shell",
    "new_data_name",
    "save",
    "tensor_header",
    "tensor_nbytes",
    "tensor_numel",
]  # and the sizes of limits.py, through _Package


class _Package(types.ModuleType):
    """The sizes in limits.py read and set through the package: `onnx_surgery.io.CHUNK_BYTES = 256`
    (or a test's monkeypatch) changes what every module of io reads, as it did when io was one file."""

    def __getattr__(self, name: str) -> Any:
        if name in limits.TUNABLES:
            return getattr(limits, name)
        raise AttributeError(f"module {self.__name__!r} has no attribute {name!r}")

    def __setattr__(self, name: str, value: Any) -> None:
        if name in limits.TUNABLES:
            setattr(limits, name, value)
        else:
            super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
