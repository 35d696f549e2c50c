"""The suite's cache of torch dynamo exports, shared by the pytest-xdist workers of one session.

torch.onnx's dynamo exporter spends seconds per model in torch.export and its decompositions, and
the suite exports the same module many times: converters.torch exports every module with its
weights replaced by seeded unique values, so an architecture exported in two tests, or twice in
one, traces to the same graph. `install` wraps the exporter's one tracing step
(`torch.onnx._internal.exporter._core.export`, which torch.onnx.export and converters.torch both
reach): its ONNX output is stored under a hash of everything that determines it, and a later
call with the same hash gets the stored model back as a fresh ONNXProgram. What follows that
step (opset conversion is inside it; ONNXProgram.optimize, renaming dynamic axes, saving) runs
for real either way.

The hash covers the module tree (each submodule's name, class, class source and closures, its
attributes, every parameter and buffer's bytes, hooks), the example inputs' bytes, every exporter
option, the operator registry and optimizer rules, and the torch switches that change a trace
(attention fastpath, grad mode, default dtype). A value it cannot fingerprint (an object with
no plain state) makes that call export uncached: a miss costs time, a false hit would be a wrong
test. Within a session no source changes, so library code is known by its qualified name; a
class or function made inside a function (`<locals>`) is also known by what it closes over, and
code of the tests themselves by the module globals it reads.

Files are written to a temporary name and renamed into place, under a per-entry lock (fcntl), so
a worker never reads a half-written file and two workers never export the same entry at once.
"""
from __future__ import annotations

import contextvars
import enum
import fcntl
import functools
import hashlib
import inspect
import json
import os
import sys
import types
import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

TESTS = Path(__file__).resolve().parent
_MAX_DEPTH = 12
_UNSET = "<unset>"  # what an unset ContextVar holds, for the hash


class Unfingerprintable(Exception):
    """A value whose state the hash cannot see: that export runs uncached."""


class _Hasher:
    """Feeds values into one sha256; each object once (later visits are back-references)."""

    def __init__(self) -> None:
        self.h = hashlib.sha256()
        self.seen: dict[int, int] = {}
        self.keep: list[Any] = []  # holds visited objects so that their ids stay theirs

    def tag(self, *parts: object) -> None:
        for p in parts:
            s = str(p).encode()
            self.h.update(len(s).to_bytes(4, "little") + s)

    def feed(self, v: Any, depth: int = 0) -> None:
        if depth > _MAX_DEPTH:
            raise Unfingerprintable("nested too deep")
        if v is None or isinstance(v, (bool, int, float, complex, str, bytes)):
            self.tag(type(v).__name__, repr(v))
            return
        if id(v) in self.seen:
            self.tag("ref", self.seen[id(v)])
            return
        self.seen[id(v)] = len(self.seen)
        self.keep.append(v)
        self._feed_object(v, depth + 1)

    def _feed_object(self, v: Any, depth: int) -> None:
        import torch

        if isinstance(v, torch.nn.Module):
            self._module(v, depth)
        elif isinstance(v, torch.Tensor):
            t = v.detach().cpu().contiguous()
            self.tag("tensor", t.dtype, tuple(t.shape))
            self.h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        elif isinstance(v, (torch.dtype, torch.device, torch.Size, enum.Enum)):
            self.tag(type(v).__qualname__, repr(v))
        elif isinstance(v, (tuple, list)):
            self.tag(type(v).__qualname__, len(v))
            for x in v:
                self.feed(x, depth)
        elif isinstance(v, dict):
            self.tag(type(v).__qualname__, len(v))
            for k, x in v.items():
                self.feed(k, depth)
                self.feed(x, depth)
        elif isinstance(v, (set, frozenset)):
            self.tag(type(v).__qualname__, sorted(_digest(x) for x in v))
        elif isinstance(v, contextvars.ContextVar):  # its name and the value it holds now
            self.tag("contextvar", v.name)
            self.feed(v.get(_UNSET), depth)
        elif isinstance(v, weakref.ref):  # by what it refers to (an RNN's weak references to its own weights)
            self.tag("weakref")
            self.feed(v(), depth)
        elif isinstance(v, types.ModuleType):
            self.tag("module", v.__name__)
        elif isinstance(v, type):
            self._class(v, depth)
        elif isinstance(v, functools.partial):
            self.tag("partial")
            self.feed((v.func, v.args, v.keywords), depth)
        elif isinstance(v, types.MethodType):
            self.tag("method")
            self.feed((v.__func__, v.__self__), depth)
        elif isinstance(v, types.FunctionType):
            self._function(v, depth)
        elif isinstance(v, (types.BuiltinFunctionType, types.WrapperDescriptorType, types.MethodDescriptorType)):
            self.tag("builtin", getattr(v, "__module__", None), v.__qualname__)
        elif hasattr(v, "__dict__") and not callable(v):
            self._class(type(v), depth)
            self.feed(dict(vars(v)), depth)
        elif " at 0x" not in repr(v):
            self.tag(type(v).__module__, type(v).__qualname__, repr(v))
        else:
            raise Unfingerprintable(f"{type(v).__qualname__} has no plain state")

    def _module(self, m: Any, depth: int) -> None:
        self._class(type(m), depth)
        state = dict(vars(m))
        for slot in ("_parameters", "_buffers", "_modules"):
            self.tag(slot)
            for name, x in state.pop(slot).items():
                self.tag(name)
                self.feed(x, depth)
        for name in sorted(state):
            self.tag(name)
            self.feed(state[name], depth)

    def _class(self, cls: type, depth: int) -> None:
        self.tag("class", cls.__module__, cls.__qualname__, _source_digest(cls))
        if _own_code(cls) or "<locals>" in cls.__qualname__:
            for klass in cls.__mro__:
                if _own_code(klass) or "<locals>" in klass.__qualname__:
                    for name, f in sorted(vars(klass).items()):
                        fn = f.fget if isinstance(f, property) else getattr(f, "__func__", f)
                        if isinstance(fn, types.FunctionType):
                            self.tag(name)
                            self._function(fn, depth)

    def _function(self, f: types.FunctionType, depth: int) -> None:
        self.tag("function", f.__module__, f.__qualname__)
        code = f.__code__
        self.tag(hashlib.sha256(_code_bytes(code)).hexdigest())
        self.feed((f.__defaults__, f.__kwdefaults__), depth)
        for cell in f.__closure__ or ():
            try:
                self.feed(cell.cell_contents, depth)
            except ValueError:  # an empty cell
                self.tag("empty cell")
        if _own_code(f) or "<locals>" in f.__qualname__:  # the globals the tests' own code reads
            g = f.__globals__
            for name in sorted(set(_global_names(code))):
                if name in g:
                    self.tag(name)
                    self.feed(g[name], depth)


def _own_code(obj: Any) -> bool:
    """Defined in the tests' own files (whose globals a test may change), not a library's."""
    mod = sys.modules.get(getattr(obj, "__module__", "") or "")
    path = getattr(mod, "__file__", None)
    return path is not None and Path(path).resolve().is_relative_to(TESTS)


@functools.cache
def _source_digest(cls: type) -> str:
    try:
        return hashlib.sha256(inspect.getsource(cls).encode()).hexdigest()
    except (OSError, TypeError):
        return "no source"


def _code_bytes(code: types.CodeType) -> bytes:
    parts = [code.co_code, repr(code.co_names).encode(), repr(code.co_varnames).encode()]
    for c in code.co_consts:
        parts.append(_code_bytes(c) if isinstance(c, types.CodeType) else repr(c).encode())
    return b"\0".join(parts)


def _global_names(code: types.CodeType) -> Iterator[str]:
    yield from code.co_names
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            yield from _global_names(c)


def _digest(v: Any) -> str:
    h = _Hasher()
    h.feed(v)
    return h.h.hexdigest()


def export_key(model: Any, args: Any, kwargs: Any, options: dict[str, Any]) -> str:
    """The hash of one call of the tracing step, with the torch switches that change its trace."""
    import torch

    h = _Hasher()
    h.tag("torch", torch.__version__)
    h.feed(dict(fastpath=torch.backends.mha.get_fastpath_enabled(), grad=torch.is_grad_enabled(),
                inference=torch.is_inference_mode_enabled(), dtype=torch.get_default_dtype()))
    registry = options.pop("registry", None)
    h.feed(None if registry is None else (registry._opset_version, len(registry.functions)))
    if options.get("optimize", True):
        import onnxscript.rewriter as rw
        h.feed([type(r).__qualname__ + ":" + str(getattr(r, "name", "")) for r in rw._DEFAULT_REWRITE_RULES])
    h.feed((model, args, kwargs, options))
    return h.h.hexdigest()[:32]


def _graphs(model: Any) -> list[Any]:
    """The model's graphs in a fixed order: the main one, its subgraphs, the functions' own."""
    graphs = [model.graph, *model.graph.subgraphs()]
    for _, f in sorted(model.functions.items()):
        graphs += [f.graph, *f.graph.subgraphs()]
    return graphs


def _names_state(model: Any) -> str:
    """What each graph's name authority has counted and handed out: a deserialised model starts
    from the names it holds, and the optimizer would name new values differently from a fresh export."""
    state = [(a._value_counter, a._node_counter, sorted(a._value_names), sorted(a._node_names))
             for a in (g._name_authority for g in _graphs(model))]
    return json.dumps(state)


def _restore_names(model: Any, text: str) -> None:
    for g, (values, nodes, value_names, node_names) in zip(_graphs(model), json.loads(text), strict=True):
        a = g._name_authority
        a._value_counter, a._node_counter = values, nodes
        a._value_names, a._node_names = set(value_names), set(node_names)


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


# this process's hits, misses and calls that could not be hashed (for profiling the suite)
STATS = {"hit": 0, "miss": 0, "uncached": 0}


def cached(export: Callable[..., Any], folder: Path) -> Callable[..., Any]:
    """`export` (the tracing step) with its results kept in `folder`."""
    import onnx

    @functools.wraps(export)
    def wrapper(model: Any, args: Any = (), kwargs: Any = None, **options: Any) -> Any:
        if any(options.get(k) for k in ("report", "verify", "profile", "dump_exported_program")):
            return export(model, args, kwargs, **options)
        try:
            key = export_key(model, args, kwargs, dict(options))
        except Exception:  # Unfingerprintable, or a tensor with no bytes to read (meta, fake)
            STATS["uncached"] += 1
            return export(model, args, kwargs, **options)
        path = folder / f"{key}.onnx"
        with _locked(folder / f"{key}.lock"):
            if not path.exists():
                STATS["miss"] += 1
                program = export(model, args, kwargs, **options)
                (folder / f"{key}.json").write_text(json.dumps(dict(strategy=program._capture_strategy,
                                                                    names=_names_state(program.model))))
                tmp = folder / f"{key}.{os.getpid()}.tmp"
                tmp.write_bytes(program.model_proto.SerializeToString())
                os.replace(tmp, path)  # complete or absent, for a reader that holds no lock
                return program
        STATS["hit"] += 1
        import onnx_ir as ir
        import torch

        meta = json.loads((folder / f"{key}.json").read_text())
        model = ir.serde.deserialize_model(onnx.load_from_string(path.read_bytes()))
        _restore_names(model, meta["names"])
        program = torch.onnx.ONNXProgram(model, None)
        program._capture_strategy = meta["strategy"]
        return program

    wrapper.uncached = export  # type: ignore[attr-defined]
    return wrapper


def _registry_once(registration: Any) -> None:
    """torch.onnx builds its operator registry from torchlib anew for every export (about a third of
    a small model's export): build it once per opset and hand out copies (a copy, because a
    custom translation table would add to it). Idempotent."""
    cls = registration.ONNXRegistry
    if getattr(cls.from_torchlib, "built_once", False):
        return
    build = cls.from_torchlib.__func__
    built: dict[tuple[type, Any], Any] = {}

    def from_torchlib(klass: type, *args: Any, **kwargs: Any) -> Any:
        key = (klass, repr((args, sorted(kwargs.items()))))
        if key not in built:
            built[key] = build(klass, *args, **kwargs)
        one, copy = built[key], klass()
        copy._opset_version, copy.functions = one._opset_version, {k: list(v) for k, v in one.functions.items()}
        return copy

    from_torchlib.built_once = True  # type: ignore[attr-defined]
    cls.from_torchlib = classmethod(from_torchlib)


def _exporter() -> tuple[Any, Any] | None:
    """torch's exporter modules (_core, _registration) as of the pinned torch (constraints.txt), or
    None: another torch runs uncached."""
    try:
        import onnx_ir
        from torch.onnx._internal.exporter import _core, _registration
        assert callable(_core.export) and callable(_registration.ONNXRegistry.from_torchlib)
        assert hasattr(onnx_ir.Graph, "_name_authority")
    except (ImportError, AttributeError, AssertionError):
        return None
    return _core, _registration


def install(folder: Path) -> None:
    """Route this process's dynamo exports through the cache in `folder`, and build the operator
    registry once (idempotent)."""
    exporter = _exporter()
    if exporter is None:
        return
    _core, _registration = exporter
    if getattr(_core.export, "export_cache", None) is not None:
        return
    folder.mkdir(parents=True, exist_ok=True)
    _core.export = cached(_core.export, folder)
    _core.export.export_cache = folder
    _registry_once(_registration)


def warm_registry() -> None:
    """For a process that forks the runs of others (tests/warm_python.py, the README's blocks): the
    operator registry built once per opset, and the two a default export asks for (torch.onnx's
    default opset, and torchlib's own for a lower one) built now, before the fork, so that each
    forked block's export copies them. Only the registry: the blocks' exports trace for real."""
    exporter = _exporter()
    if exporter is None:
        return
    from torch.onnx import _constants
    from torch.onnx._internal.exporter import _constants as exporter_constants

    _registry_once(exporter[1])
    for opset in {_constants.ONNX_DEFAULT_OPSET, exporter_constants.TORCHLIB_OPSET}:
        exporter[1].ONNXRegistry.from_torchlib(opset_version=opset)
