"""A progress bar on stderr for surgeries that take a while: per tensor, with bytes.

Progress(None) shows itself only when stderr is a terminal and the work has lasted more
than a moment (MOMENT seconds); Progress(False) (the command's --quiet) never does;
Progress(True) always does, on the stream it is given (tests)."""

from __future__ import annotations

import sys
import time
from contextlib import suppress

MOMENT = 0.5  # seconds of work before a bar appears
REFRESH = 0.1  # seconds between redraws
WIDTH = 24


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"  # pragma: no cover


class Progress:
    def __init__(self, enabled: bool | None = None, stream=None):
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            try:
                enabled = self.stream.isatty()
            except (AttributeError, ValueError):
                enabled = False
            self.delay = MOMENT
        else:
            self.delay = 0.0 if enabled else MOMENT
        self.enabled = bool(enabled)
        self.shown = False
        self._begin = self._drawn = 0.0
        self.label, self.total, self.done, self.tensors, self.count, self.current = "", 0, 0, 0, 0, ""

    def start(self, label: str, total_bytes: int, tensors: int) -> None:
        self.label, self.total, self.tensors = label, int(total_bytes), int(tensors)
        self.done = self.count = 0
        self.current = ""
        self._begin = time.perf_counter()
        self._drawn = 0.0

    def advance(self, nbytes: int) -> None:
        self.done += int(nbytes)
        self._maybe_draw()

    def tensor_done(self, name: str) -> None:
        self.count += 1
        self.current = name
        self._maybe_draw()

    def _maybe_draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and (now - self._begin < self.delay or now - self._drawn < REFRESH):
            return
        self._drawn = now
        frac = self.done / self.total if self.total else 1.0
        filled = int(WIDTH * min(1.0, frac))
        name = self.current if len(self.current) <= 32 else "..." + self.current[-29:]
        line = (
            f"\r{self.label} [{'#' * filled}{'.' * (WIDTH - filled)}] {self.count}/{self.tensors} tensors, "
            f"{_size(self.done)} of {_size(self.total)}  {name}"
        )
        try:
            self.stream.write(line.ljust(100)[:120])
            self.stream.flush()
        except (OSError, ValueError):  # a closed terminal: carry on without a bar
            self.enabled = False
            return
        self.shown = True

    def finish(self) -> None:
        if self.shown:
            self._maybe_draw(force=True)
            with suppress(OSError, ValueError):
                self.stream.write("\n")
                self.stream.flush()
        self.shown = False
