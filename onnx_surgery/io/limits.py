"""The sizes io works with, in one module: every reader of one reads it here at call time, so that
setting `onnx_surgery.io.CHUNK_BYTES` (and the others) tunes the whole package (see io/__init__.py)."""

from __future__ import annotations

import os
from contextlib import suppress

PROTOBUF_LIMIT = 2**31 - 1  # the largest message protobuf parses or serialises
DEFAULT_MAX_BYTES_FRACTION = 0.8  # of physical memory: the default of --max-bytes
MAP_MIN_BYTES = 1 << 16  # tensors at least this large are mapped; smaller ones are parsed as usual
CHUNK_BYTES = 1 << 25  # bytes per write when streaming a tensor
EXTERNAL_MIN_BYTES = 1024  # in an external-data output, smaller tensors stay inline
WRITEBACK_BYTES = 1 << 28  # written bytes between two writeback starts (see streaming.Writeback)

TUNABLES = (
    "PROTOBUF_LIMIT",
    "DEFAULT_MAX_BYTES_FRACTION",
    "MAP_MIN_BYTES",
    "CHUNK_BYTES",
    "EXTERNAL_MIN_BYTES",
    "WRITEBACK_BYTES",
)


def available_memory_bytes() -> int:
    """Memory a new allocation can have now without swapping (Linux MemAvailable), else half the machine's."""
    avail = proc_bytes("/proc/meminfo", "MemAvailable:")
    return machine_memory_bytes() // 2 if avail is None else avail


def proc_bytes(path: str, key: str) -> int | None:
    """A `key: N kB` line of a /proc file, in bytes."""
    with suppress(OSError, ValueError, IndexError), open(path, encoding="ascii") as fh:
        for line in fh:
            if line.startswith(key):
                return int(line.split()[1]) * 1024
    return None


def machine_memory_bytes() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return 16 * 2**30
