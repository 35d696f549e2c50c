"""`python -` without paying for the imports each time: a server imports torch, SB3 and the
package once, and every source it is given runs in its own process forked from it.

Each run is what `python -` does with that source: the code runs as `__main__` (`__file__` is
`<stdin>`, `sys.argv` is `['-']`, `sys.path[0]` is the working folder), in its own working
folder, with stdin at end of file and its own stdout and stderr (file descriptors, so C-level
output is caught too); an uncaught exception prints its traceback and exits 1, SystemExit exits
with its code, and at the end non-daemon threads are joined and atexit handlers run, as an
interpreter's shutdown does. What the server printed while importing is added to the front of
every run's stderr, since a cold interpreter would print it there.

The server is started with the environment the runs get (the client's `env`): settings read at
import time (TF_CPP_MIN_LOG_LEVEL, OMP_NUM_THREADS) are the runs' own.

Run as a script, this file is the server: `python warm_python.py MODULE...` preloads the modules
(an entry `FILE.py:FUNCTION` loads that file and calls the function: tests/test_readme.py builds
torch's operator registry so) and reads one JSON request per line on stdin; it answers with the child's pid, then its exit code
and CPU seconds.
"""
from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any


def _child(source: str, cwd: str, out: str, err: str) -> int:
    """In the forked process: the source as `python -` runs it; returns the exit code."""
    import atexit
    import threading
    import traceback
    import types

    os.chdir(cwd)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    for fd, path in ((1, out), (2, err)):
        f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(f, fd)
        os.close(f)
    sys.stdin = open(0, closefd=False)
    sys.stdout = open(1, "w", buffering=1, closefd=False)
    sys.stderr = open(2, "w", buffering=1, closefd=False)
    sys.argv = ["-"]
    sys.path[0] = ""
    main = types.ModuleType("__main__")
    main.__file__ = "<stdin>"
    main.__builtins__ = __builtins__  # type: ignore[attr-defined]
    sys.modules["__main__"] = main
    code = 0
    try:
        exec(compile(source, "<stdin>", "exec"), main.__dict__)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if not isinstance(e.code, int) and e.code is not None:
            print(e.code, file=sys.stderr)
    except BaseException as e:  # as the interpreter prints it: from the source's own frame on
        traceback.print_exception(type(e), e, e.__traceback__.tb_next if e.__traceback__ else None)
        code = 1
    try:
        threading._shutdown()  # type: ignore[attr-defined]
        atexit._run_exitfuncs()
    except BaseException:
        traceback.print_exc()
        code = code or 1
    return code


def _preload(name: str) -> None:
    """Import a module by name; or, for `FILE.py:FUNCTION`, load that file (one outside the runs'
    path, such as tests/export_cache.py) and call the function once, before any fork."""
    import importlib
    import importlib.util

    if ":" not in name:
        importlib.import_module(name)
        return
    path, function = name.rsplit(":", 1)
    spec = importlib.util.spec_from_file_location(Path(path).stem, path)
    assert spec is not None and spec.loader is not None, path
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses and pickling look a module up there
    spec.loader.exec_module(module)
    getattr(module, function)()


def _serve(modules: list[str]) -> None:
    for name in modules:
        _preload(name)
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                code = _child(req["source"], req["cwd"], req["stdout"], req["stderr"])
            finally:
                try:
                    sys.stdout.flush()
                    sys.stderr.flush()
                finally:
                    os._exit(code)
        print(json.dumps({"pid": pid}), flush=True)
        _, status, usage = os.wait4(pid, 0)
        print(json.dumps({"returncode": os.waitstatus_to_exitcode(status), "cpu": usage.ru_utime + usage.ru_stime}),
              flush=True)


class WarmPython:
    """A server process, started on first use; `run` is `subprocess.run([python, "-"], input=source, ...)`."""

    def __init__(self, modules: list[str], env: dict[str, str]) -> None:
        self.modules, self.env = modules, env
        self.proc: subprocess.Popen[str] | None = None
        self.tmp = Path(tempfile.mkdtemp(prefix="warm-python-"))
        self.preload_err = ""
        self.cpu = 0.0

    def _start(self) -> subprocess.Popen[str]:
        if self.proc is None:
            err = self.tmp / "server.stderr"
            with open(err, "w") as f:
                self.proc = subprocess.Popen([sys.executable, __file__, *self.modules], stdin=subprocess.PIPE,
                                             stdout=subprocess.PIPE, stderr=f, text=True, env=self.env,
                                             cwd=self.tmp)
            ready = self._read(600)
            if not ready or not ready.get("ready"):
                raise RuntimeError(f"the warm python server did not start:\n{err.read_text()[-4000:]}")
            self.preload_err = err.read_text()
        return self.proc

    def _read(self, timeout: float) -> dict[str, Any] | None:
        assert self.proc is not None and self.proc.stdout is not None
        if not select.select([self.proc.stdout], [], [], timeout)[0]:
            return None
        line = self.proc.stdout.readline()
        return json.loads(line) if line else None

    def run(self, source: str, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess[str]:
        proc = self._start()
        assert proc.stdin is not None
        out, err = self.tmp / "stdout", self.tmp / "stderr"
        proc.stdin.write(json.dumps(dict(source=source, cwd=str(cwd), stdout=str(out), stderr=str(err))) + "\n")
        proc.stdin.flush()
        started = self._read(60)
        if started is None:
            raise RuntimeError("the warm python server did not fork")
        done = self._read(timeout)
        if done is None:
            os.kill(started["pid"], signal.SIGKILL)
            self._read(60)
            raise subprocess.TimeoutExpired([sys.executable, "-"], timeout)
        r = subprocess.CompletedProcess([sys.executable, "-"], done["returncode"], out.read_text(errors="replace"),
                                        self.preload_err + err.read_text(errors="replace"))
        self.cpu = done["cpu"]  # the run's CPU seconds (user + system), its own children's included
        return r

    def close(self) -> None:
        if self.proc is not None:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            self.proc.wait(60)
            self.proc = None
        shutil.rmtree(self.tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.path[0] = ""  # not this file's folder: the runs see what `python -` sees
    _serve(sys.argv[1:])
