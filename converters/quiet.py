"""Silencing library output that says nothing to the user of a converter.

Two sources, each silenced as narrowly as it can be:

- torch's dynamo exporter logs ``torchvision is not installed. Skipping torchvision::nms``
  (and three more ops) on every export: a filter on that one logger drops exactly those records.
- TensorFlow's C++ runtime prints info lines (``I0000 ... cpu_feature_guard.cc``, grappler's
  ``devices.cc`` and ``single_machine.cc``) straight to file descriptor 2. ``TF_CPP_MIN_LOG_LEVEL``
  silences them only when it is set before TensorFlow loads (``converters.keras`` sets it), so
  around a conversion the descriptor is captured and every line but those info lines is written
  back: warnings and errors still reach the user.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
import tempfile
from collections.abc import Iterator

TORCH_REGISTRATION_LOGGER = "torch.onnx._internal.exporter._registration"
# glog/absl info lines: severity I, MMDD, time, thread id, file:line]
TF_INFO_LINE = re.compile(rb"^I\d{4} [\d:.]+ +\d+ [\w.]+:\d+\] ")
TF_PRELUDE = b"WARNING: All log messages before absl::InitializeLog() is called are written to STDERR"
# The second line of the cpu_feature_guard message.
TF_INFO_CONTINUATION = b"To enable the following instructions:"


class DropTorchvisionNotice(logging.Filter):
    """Drops torch's ``torchvision is not installed`` notice (the converters never use torchvision).

    Examples:
        >>> logging.getLogger(TORCH_REGISTRATION_LOGGER).addFilter(DropTorchvisionNotice())
    """

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("torchvision is not installed")


def quiet_torch_exporter() -> None:
    """Install the filter once on the logger of torch's op registry.

    Examples:
        >>> quiet_torch_exporter()   # again: still one filter
    """
    logger = logging.getLogger(TORCH_REGISTRATION_LOGGER)
    if not any(isinstance(f, DropTorchvisionNotice) for f in logger.filters):
        logger.addFilter(DropTorchvisionNotice())


def without_tf_info(data: bytes) -> bytes:
    """``data`` (captured stderr) without TensorFlow's info lines.

    Args:
        data: what a block wrote to stderr.

    Returns:
        The lines that are not TensorFlow's info log (glog lines of severity I, absl's prelude).

    Examples:
        >>> without_tf_info(b"I0000 00:00:1.0 1 cpu_feature_guard.cc:210] AVX2\\nreal warning\\n")
        b'real warning\\n'
    """
    kept = [
        line
        for line in data.splitlines(keepends=True)
        if not (TF_INFO_LINE.match(line) or line.startswith((TF_PRELUDE, TF_INFO_CONTINUATION)))
    ]
    return b"".join(kept)


@contextlib.contextmanager
def tf_info_silenced() -> Iterator[None]:
    """Capture file descriptor 2 for the block, then write back all but TensorFlow's info lines.

    Examples:
        >>> with tf_info_silenced():
        ...     import tensorflow
    """
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # no real descriptor (an embedding host)
        yield
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), fd)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, fd)
            os.close(saved)
            capture.seek(0)
            rest = without_tf_info(capture.read())
            while rest:
                rest = rest[os.write(fd, rest) :]
