"""Safe loading and atomic saving.

Loading never follows external data outside the model's own folder and checks
every external tensor's offset and length against the file before reading it.
Saving writes beside the destination and renames into place, so a crash leaves
either no output or a complete one; it refuses to write over an input. External data
gets a file name of its own on every write (see _publish).
"""
from __future__ import annotations

import errno
import os
import re
import secrets
import stat
import tempfile
from pathlib import Path

import numpy as np
import onnx
from google.protobuf.message import DecodeError
from onnx import external_data_helper as ext

from .attributes import check_attributes
from .errors import SurgeryError

PROTOBUF_LIMIT = 2**31 - 1
DEFAULT_MAX_BYTES_FRACTION = 0.8  # of physical memory


def machine_memory_bytes() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return 16 * 2**30


EXTERNAL_KEYS = ("location", "offset", "length", "checksum")


def _external_info(tensor, model_path: Path) -> dict[str, str]:
    info: dict[str, str] = {}
    for e in tensor.external_data:
        if e.key not in EXTERNAL_KEYS:
            raise SurgeryError(f"{model_path}: tensor {tensor.name!r}: unknown external data key {e.key[:40]!r} "
                               f"(allowed: {', '.join(EXTERNAL_KEYS)})")
        if e.key in info:
            raise SurgeryError(f"{model_path}: tensor {tensor.name!r}: external data key {e.key!r} is given twice")
        info[e.key] = e.value
    return info


def _safe_external_path(base: Path, location: str, model_path: Path, tensor: str) -> Path:
    where = f"{model_path}: tensor {tensor!r}"
    if "\0" in location:
        raise SurgeryError(f"{where}: external data location {location!r} holds a NUL byte; refused")
    if not location or os.path.isabs(location) or location.startswith(("/", "\\")) or ":" in location[:3]:
        raise SurgeryError(f"{where}: external data location {location!r} must be a relative path inside the model's folder")
    parts = Path(location).parts
    if any(p in ("..", "") for p in parts):
        raise SurgeryError(f"{where}: external data location {location!r} leaves the model's folder ('..' is refused)")
    path = base / location
    try:
        real_base = base.resolve()
        real = path.resolve()
        if real_base not in real.parents and real != real_base:
            raise SurgeryError(f"{where}: external data {location!r} resolves outside the model's folder (symlink); refused")
        if not real.exists():
            raise SurgeryError(f"{where}: external data file {location!r} is missing beside the model")
        st = real.stat()
    except (OSError, RuntimeError) as exc:  # RuntimeError: a symlink loop (pathlib)
        raise SurgeryError(f"{where}: external data location {location[:80]!r}: {getattr(exc, 'strerror', None) or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SurgeryError(f"{where}: external data {location!r} is not a regular file")
    if st.st_nlink > 1:
        raise SurgeryError(f"{where}: external data file {location!r} has several hard links; copy it into the model's folder first")
    return real


_T = onnx.TensorProto
# element sizes in bits of the types ONNX packs below a byte
_SUB_BYTE_BITS = {getattr(_T, n): b for n, b in (("INT4", 4), ("UINT4", 4), ("FLOAT4E2M1", 4), ("INT2", 2), ("UINT2", 2),
                                                 ("FLOAT6E2M3", 6), ("FLOAT6E3M2", 6)) if hasattr(_T, n)}


def _elem_bits(data_type: int) -> int | None:
    """Bits per element of a tensor data type, None for a type this onnx does not know (or UNDEFINED)."""
    if data_type in _SUB_BYTE_BITS:
        return _SUB_BYTE_BITS[data_type]
    try:
        return 8 * np.dtype(onnx.helper.tensor_dtype_to_np_dtype(data_type)).itemsize
    except (KeyError, TypeError, ValueError):
        return None


def _elem_size(data_type: int) -> int:
    bits = _elem_bits(data_type)
    return max(1, (bits or 8) // 8)


def tensor_numel(tensor) -> int:
    n = 1
    for d in tensor.dims:
        n *= int(d)
    return n


def tensor_nbytes(tensor) -> int:
    """Bytes the tensor's values take in raw_data or external data (sub-byte types packed)."""
    n = tensor_numel(tensor)
    bits = _elem_bits(tensor.data_type)
    if bits is None:
        return n
    return (n * bits + 7) // 8 if tensor.data_type in _SUB_BYTE_BITS else n * (bits // 8)


def _load_external(model: onnx.ModelProto, model_path: Path, max_bytes: int, mapped: "MappedData | None" = None) -> None:
    """Check every external tensor, then read its bytes into raw_data, or with `mapped`, memory-map them."""
    base = model_path.parent
    total = 0
    found = []
    for tensor in ext._get_all_tensors(model):
        if not ext.uses_external_data(tensor):
            continue
        info = _external_info(tensor, model_path)
        path = _safe_external_path(base, info.get("location", ""), model_path, tensor.name)
        _EXTERNAL_FILES.setdefault(_key(model_path), set()).add(path)
        size = path.stat().st_size
        try:
            offset = int(info.get("offset", 0))
            length = int(info["length"]) if "length" in info else size - offset
        except ValueError:
            raise SurgeryError(f"{model_path}: tensor {tensor.name!r}: external data offset/length are not integers") from None
        need = tensor_nbytes(tensor)
        if offset < 0 or length < 0 or offset + length > size:
            raise SurgeryError(
                f"{model_path}: tensor {tensor.name!r}: external data asks for bytes {offset}..{offset + length} "
                f"but {path.name} has {size}")
        if length != need:
            raise SurgeryError(f"{model_path}: tensor {tensor.name!r}: shape needs {need} bytes, external data holds {length}")
        total += length
        if total > max_bytes:
            raise SurgeryError(f"{model_path}: tensors need more than --max-bytes {max_bytes} bytes; raise --max-bytes if this is intended")
        found.append((tensor, path, offset, length))
    if found and mapped is not None:
        try:
            _map_external(model, base, found, mapped)
        except (OSError, ValueError) as exc:
            raise SurgeryError(f"{model_path}: cannot read external data: {_first_line(exc)}") from None
    elif total:
        try:
            ext.load_external_data_for_model(model, str(base))
        except Exception as exc:  # onnx's own checks (it re-checks what we checked) or a file changed meanwhile
            raise SurgeryError(f"{model_path}: cannot read external data: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None


# external data files read by load(), by model file: check_output_path never lets the output replace one
_EXTERNAL_FILES: dict[str, set[Path]] = {}


def _key(path) -> str:
    try:
        return str(Path(path).resolve())
    except (OSError, ValueError, RuntimeError):
        return str(path)


def _check_tensor_headers(model: onnx.ModelProto, where: str) -> None:
    """Data types and dims of every tensor, before any size is computed from them."""
    for tensor in ext._get_all_tensors(model):
        label = f"{where}: tensor {tensor.name[:80]!r}"
        if _elem_bits(tensor.data_type) is None:
            raise SurgeryError(f"{label}: unknown data type {tensor.data_type}")
        if any(d < 0 for d in tensor.dims):
            raise SurgeryError(f"{label}: negative dimension in shape {list(tensor.dims)}")
        if tensor.HasField("segment"):
            raise SurgeryError(f"{label}: segmented tensors are not supported")


def _values_held(tensor) -> tuple[int, int]:
    """(values the shape needs, values the tensor holds) in its typed data field."""
    n = tensor_numel(tensor)
    field = onnx.helper.tensor_dtype_to_field(tensor.data_type)
    if tensor.data_type in (_T.COMPLEX64, _T.COMPLEX128):
        n *= 2
    elif tensor.data_type in _SUB_BYTE_BITS:
        n = (n * _SUB_BYTE_BITS[tensor.data_type] + 7) // 8
    return n, len(getattr(tensor, field))


def _check_inline_sizes(model: onnx.ModelProto, where: str, max_bytes: int, mapped: "MappedData | None" = None) -> None:
    total = 0
    for tensor in ext._get_all_tensors(model):
        if ext.uses_external_data(tensor):
            continue
        need = tensor_nbytes(tensor)
        total += need
        label = f"{where}: tensor {tensor.name[:80]!r}"
        if tensor.data_type == _T.STRING:
            if tensor.HasField("raw_data"):
                raise SurgeryError(f"{label}: a string tensor cannot hold raw_data")
            if len(tensor.string_data) != tensor_numel(tensor):
                raise SurgeryError(f"{label}: shape {list(tensor.dims)} needs {tensor_numel(tensor)} strings, the file holds {len(tensor.string_data)}")
        elif mapped is not None and tensor.name in mapped and not tensor.HasField("raw_data"):
            pass  # memory-mapped: its length was checked against the shape when it was mapped
        elif tensor.HasField("raw_data"):
            if len(tensor.raw_data) != need:
                raise SurgeryError(f"{label}: shape {list(tensor.dims)} needs {need} bytes, the file holds {len(tensor.raw_data)}")
        else:
            want, held = _values_held(tensor)
            if want != held:
                raise SurgeryError(f"{label}: shape {list(tensor.dims)} needs {want} values, the file holds {held}")
    if total > max_bytes:
        raise SurgeryError(f"{where}: tensors need {total} bytes, over --max-bytes {max_bytes}; raise --max-bytes if this is intended")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0][:200] if text else type(exc).__name__


def _string_fields(desc) -> tuple[list, list]:
    """(string fields, message fields) of a message type, cached."""
    if desc not in _FIELDS:
        fd = desc.fields[0].__class__
        strings = [f.name for f in desc.fields if f.type == fd.TYPE_STRING]
        messages = [(f.name, f.is_repeated) for f in desc.fields if f.type == fd.TYPE_MESSAGE]
        _FIELDS[desc] = (strings, messages)
    return _FIELDS[desc]


_FIELDS: dict = {}


class _BadText(Exception):
    pass


def _check_text(msg) -> None:
    """Read every string field: protobuf parses proto2 strings without checking their UTF-8 and hands a bad
    one back as bytes (or raises UnicodeDecodeError) wherever it is first read. Bytes fields (tensor data)
    are not touched."""
    strings, messages = _string_fields(msg.DESCRIPTOR)
    for name in strings:
        value = getattr(msg, name)
        for v in ([value] if isinstance(value, (str, bytes)) else value):
            if not isinstance(v, str):
                raise _BadText(f"{msg.DESCRIPTOR.name}.{name} {bytes(v)[:40]!r}")
    for name, repeated in messages:
        if repeated:
            for sub in getattr(msg, name):
                _check_text(sub)
        elif msg.HasField(name):
            _check_text(getattr(msg, name))


def _check_structure(model: onnx.ModelProto, where: str) -> None:
    try:
        _check_text(model)
    except UnicodeDecodeError as exc:
        raise SurgeryError(f"{where}: holds a name or text that is not valid UTF-8 ({exc.reason} at byte {exc.start})") from None
    except _BadText as exc:
        raise SurgeryError(f"{where}: holds a name or text that is not valid UTF-8 ({exc})") from None
    if not model.HasField("graph") or (len(model.graph.node) == 0 and len(model.graph.initializer) == 0):
        raise SurgeryError(f"{where}: holds no graph; is this an ONNX model?")
    if not model.opset_import:
        raise SurgeryError(f"{where}: declares no opset; not a usable ONNX model")
    check_header(model, where)
    _check_tensor_headers(model, where)


# operator domains a model may use besides ONNX's own: onnxruntime's contrib ops, and the model's local functions
RUNTIME_DOMAINS = ("com.microsoft", "com.microsoft.nchwc", "com.ms.internal.nhwc", "com.microsoft.experimental")


def _known_domains() -> dict[str, int]:
    """ONNX's domains with the newest opset this onnx knows."""
    out: dict[str, int] = {}
    for (domain, version) in onnx.helper.OP_SET_ID_VERSION_MAP:
        out[domain] = max(out.get(domain, 0), version)
    out["ai.onnx"] = out[""] = max(out.get("ai.onnx", 0), onnx.defs.onnx_opset_version())
    return out


def _subgraphs(node):
    for a in node.attribute:
        if a.HasField("g"):
            yield a.g
        yield from a.graphs


def _has_sparse(graph) -> bool:
    if len(graph.sparse_initializer):
        return True
    for node in graph.node:
        for a in node.attribute:
            if a.HasField("sparse_tensor") or len(a.sparse_tensors):
                return True
        if any(_has_sparse(g) for g in _subgraphs(node)):
            return True
    return False


def _with_domain(node, domain: str):
    copy = onnx.NodeProto()
    copy.CopyFrom(node)
    copy.domain = domain
    return copy


def check_header(model: onnx.ModelProto, where: str) -> None:
    """IR version, opsets, operator domains and operators: refuse what neither ONNX nor onnxruntime knows."""
    if model.ir_version > onnx.IR_VERSION:
        raise SurgeryError(f"{where}: IR version {model.ir_version} is newer than this onnx reads ({onnx.IR_VERSION}); "
                           "export with an older opset or upgrade onnx")
    if model.ir_version < 3:
        raise SurgeryError(f"{where}: IR version {model.ir_version} is missing or too old (at least 3 is needed)")
    known = _known_domains()
    local = {f.domain for f in model.functions}
    opsets: dict[str, int] = {}
    for op in model.opset_import:
        domain = "" if op.domain == "ai.onnx" else op.domain
        if domain in opsets:
            raise SurgeryError(f"{where}: declares the opset of domain {op.domain or 'ai.onnx'!r} twice")
        opsets[domain] = op.version
        if domain in known and not 1 <= op.version <= known[domain]:
            raise SurgeryError(f"{where}: opset {op.version} of domain {op.domain or 'ai.onnx'!r} is unknown "
                               f"(this onnx knows 1..{known[domain]})")
    if "" not in opsets:
        raise SurgeryError(f"{where}: declares no opset for the ONNX domain")
    if _has_sparse(model.graph) or any(_has_sparse(g) for f in model.functions for n in f.node for g in _subgraphs(n)):
        raise SurgeryError(f"{where}: holds sparse tensors, which onnx-surgery does not support")
    funcs = {(f.domain, f.name) for f in model.functions}
    schema_error = getattr(onnx.defs, "SchemaError", Exception)
    ctx = onnx.checker.C.CheckerContext()
    ctx.ir_version = model.ir_version
    ctx.opset_imports = {**opsets, "ai.onnx": opsets[""]}   # the two names of ONNX's domain

    def check_nodes(nodes, scope: str) -> None:
        for node in nodes:
            domain = "" if node.domain == "ai.onnx" else node.domain
            label = f"{where}: {scope}node {(node.name or node.op_type)[:80]!r} ({node.op_type[:80]})"
            if domain not in opsets and domain not in local:
                raise SurgeryError(f"{label} uses operator domain {node.domain!r}, which the model does not declare in its opsets")
            if (node.domain, node.op_type) in funcs:
                pass
            elif domain in known:
                try:
                    onnx.defs.get_schema(node.op_type, opsets[domain], domain)
                except schema_error:
                    raise SurgeryError(f"{label}: {node.op_type[:80]!r} is not an operator of opset {opsets[domain]} "
                                       f"of domain {node.domain or 'ai.onnx'!r}") from None
                if not any(True for _ in _subgraphs(node)):  # attributes and input counts against the schema
                    try:
                        if node.domain == "ai.onnx":   # the checker knows ONNX's schemas under "" only
                            node = _with_domain(node, "")
                        onnx.checker.check_node(node, ctx)
                    except onnx.checker.ValidationError as exc:
                        raise SurgeryError(f"{label}: {_first_line(exc)}") from None
            elif domain not in RUNTIME_DOMAINS:
                raise SurgeryError(f"{label} uses operator domain {node.domain!r}, which neither ONNX nor onnxruntime defines "
                                   "and no local function provides")
            for g in _subgraphs(node):
                check_nodes(g.node, f"{scope}{node.op_type} body: ")

    check_attributes(model, where)   # before onnx's checker: its messages name neither expected nor found type
    check_nodes(model.graph.node, "")
    inits = {t.name for t in model.graph.initializer}
    for kind, ports in (("input", model.graph.input), ("output", model.graph.output)):
        for vi in ports:
            if kind == "input" and vi.name in inits:
                continue
            if not vi.type.HasField("tensor_type"):
                raise SurgeryError(f"{where}: {kind} {vi.name[:80]!r} is not a tensor (sequences and maps are not supported)")
            elem = vi.type.tensor_type.elem_type
            if _elem_bits(elem) is None:
                raise SurgeryError(f"{where}: {kind} {vi.name[:80]!r} has unknown element type {elem}")
    for kind, infos in (("input", model.graph.input), ("output", model.graph.output), ("value_info", model.graph.value_info)):
        for vi in infos:
            if vi.type.HasField("tensor_type") and any(d.HasField("dim_value") and d.dim_value < 0
                                                       for d in vi.type.tensor_type.shape.dim):
                raise SurgeryError(f"{where}: {kind} {vi.name[:80]!r} declares a negative dimension "
                                   f"{[d.dim_value if d.HasField('dim_value') else d.dim_param for d in vi.type.tensor_type.shape.dim]}")


def load(source, *, what: str = "model", max_bytes: int | None = None, mapped: "MappedData | None" = None) -> onnx.ModelProto:
    """Load a model from a path (safely) or accept a ModelProto as it is.

    With `mapped` (a MappedData), the payloads of large tensors are not parsed: they stay in
    the files, memory-mapped, as read-only arrays in `mapped` (the model holds their headers)."""
    if max_bytes is None:
        max_bytes = int(machine_memory_bytes() * DEFAULT_MAX_BYTES_FRACTION)
    if isinstance(source, onnx.ModelProto):
        model = source
        where = f"{what} model"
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
        if size > PROTOBUF_LIMIT:
            raise SurgeryError(f"{path}: file is over 2 GB; protobuf cannot hold it (save the weights as external data)")
        model = _parse_mapped(path, mapped, where) if mapped is not None else None
        if model is None:
            model = _parse_whole(path)
        _check_structure(model, where)
        _load_external(model, path, max_bytes, mapped)
    if isinstance(source, onnx.ModelProto):
        _check_structure(model, where)
        for tensor in ext._get_all_tensors(model):
            if ext.uses_external_data(tensor):
                raise SurgeryError(f"{where}: tensor {tensor.name!r} keeps its data in an external file; "
                                   "pass the model's path, or load it with its external data first")
    _check_inline_sizes(model, where, max_bytes, mapped)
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
        raise SurgeryError(f"{path}: not an ONNX model (cannot parse: {_first_line(exc)})") from None
    except Exception as exc:  # protobuf raises assorted types on garbage
        raise SurgeryError(f"{path}: not an ONNX model (cannot parse: {type(exc).__name__})") from None
    return model


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_output_path(out: Path, inputs: list) -> None:
    """Refuse an output that is missing its folder, is a folder, or would replace an input or an input's external data."""
    out = Path(out)
    try:
        _check_output_path(out, inputs)
    except (OSError, ValueError, RuntimeError) as exc:  # a name the system cannot take (NUL byte, too long, a symlink loop)
        raise SurgeryError(f"{out}: cannot write there: {getattr(exc, 'strerror', None) or exc}") from None


def _check_output_path(out: Path, inputs: list) -> None:
    folder = out.parent if str(out.parent) else Path(".")
    if not folder.exists():
        raise SurgeryError(f"{out}: destination folder {folder} does not exist")
    if not folder.is_dir():
        raise SurgeryError(f"{out}: destination {folder} is not a folder")
    if not out.name or out.name in (".", ".."):
        raise SurgeryError(f"{out}: give a file name for the output")
    if out.exists() and out.is_dir():
        raise SurgeryError(f"{out}: is a directory; give a file name for the output")
    for src in inputs:
        if src is None or isinstance(src, onnx.ModelProto):
            continue
        src = Path(src)
        if _same_file(out, src) or os.path.realpath(out) == os.path.realpath(src):
            raise SurgeryError(f"{out}: is one of the input models; choose another output path")
        for used in _EXTERNAL_FILES.get(_key(src), ()):
            if _same_file(out, used) or os.path.realpath(out) == str(used):
                raise SurgeryError(f"{out}: is the external data of the input model {src}; choose another output path")


# -- external data of an output ------------------------------------------------------------
#
# Each write gives its data file a name of its own, `<output>.<16 hex>.data`, and the model names
# it. The data file is complete and renamed before the model is renamed over the old one, and the
# data files of earlier writes (that name and the older `<output>.data`) are removed only after:
# a kill at any moment leaves a model beside the data it names.

def new_data_name(out: Path) -> str:
    return f"{out.name}.{secrets.token_hex(8)}.data"


def _earlier_data_files(out: Path, folder: Path, keep: str, inputs) -> list[Path]:
    """Data files of earlier writes to `out`, never one an input reads."""
    pattern = re.compile(re.escape(out.name) + r"(\.[0-9a-f]{16})?\.data")
    protected = set()
    for src in inputs:
        if src is not None and not isinstance(src, onnx.ModelProto):
            protected |= {str(p) for p in _EXTERNAL_FILES.get(_key(src), ())}
            protected.add(os.path.realpath(src))
    try:
        names = os.listdir(folder)
    except OSError:
        return []
    return [folder / n for n in names if n != keep and pattern.fullmatch(n)
            and os.path.realpath(folder / n) not in protected and (folder / n).is_file()]


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:  # pragma: no cover - a system without folder fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some file systems refuse fsync on folders
        pass
    finally:
        os.close(fd)


def _publish(out: Path, folder: Path, tmp_model: str, tmp_data: str | None, data_name: str | None, inputs) -> None:
    """Rename the written temp files into place: the data first, the model last, then drop older data files."""
    if tmp_data:
        os.replace(tmp_data, folder / data_name)
        _fsync_folder(folder)
    os.replace(tmp_model, out)
    _fsync_folder(folder)
    for stale in _earlier_data_files(out, folder, data_name if tmp_data else "", inputs):
        try:
            stale.unlink()
        except OSError:  # pragma: no cover - left behind, harmless: nothing names it
            pass


def _fsync_write(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]
    os.fsync(fd)


def save(model: onnx.ModelProto, path, *, inputs: list = (), data: dict | None = None, progress=None,
         external: bool | None = None) -> Path:
    """Write atomically. Models over 2 GB put their tensors in `<name>.<16 hex>.data` beside the output.

    `data` maps initializer names to their values (arrays, or objects with nbytes and
    iter_chunks(limit)): those are written from there, tensor by tensor, whatever the model holds;
    with it, external=True writes external data whatever the size."""
    out = Path(path)
    check_output_path(out, list(inputs))
    folder = out.parent if str(out.parent) else Path(".")
    if data is not None:
        return _save_streaming(model, out, folder, data, progress, external, inputs)
    size = model.ByteSize()
    tmp_model = None
    tmp_data = data_name = None
    try:
        if size > PROTOBUF_LIMIT - 2**20:
            data_name = new_data_name(out)
            fd, tmp_data = tempfile.mkstemp(prefix=".onnx-surgery-", suffix=".data.tmp", dir=folder)
            offset = 0
            with os.fdopen(fd, "wb") as fh:
                for tensor in ext._get_all_tensors(model):
                    if not tensor.HasField("raw_data") or len(tensor.raw_data) < 1024:
                        continue
                    pad = (-offset) % 4096
                    fh.write(b"\0" * pad)
                    offset += pad
                    raw = tensor.raw_data
                    fh.write(raw)
                    ext.set_external_data(tensor, location=data_name, offset=offset, length=len(raw))
                    tensor.data_location = onnx.TensorProto.EXTERNAL
                    tensor.ClearField("raw_data")
                    offset += len(raw)
                fh.flush()
                os.fsync(fh.fileno())
        fd, tmp_model = tempfile.mkstemp(prefix=".onnx-surgery-", suffix=".onnx.tmp", dir=folder)
        try:
            _fsync_write(fd, model.SerializeToString())
        finally:
            os.close(fd)
        _publish(out, folder, tmp_model, tmp_data, data_name, inputs)
        tmp_model = tmp_data = None
    finally:
        for leftover in (tmp_model, tmp_data):
            if leftover and os.path.exists(leftover):
                os.unlink(leftover)
    return out


def atomic_write_text(path: Path, text: str, inputs: list = ()) -> None:
    check_output_path(path, list(inputs))
    folder = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=".onnx-surgery-", suffix=".tmp", dir=folder)
    try:
        try:
            _fsync_write(fd, text.encode())
        finally:
            os.close(fd)
        os.replace(tmp, path)
        tmp = None
    finally:
        if tmp and os.path.exists(tmp):
            os.unlink(tmp)


# -- memory-mapped tensors and tensor-by-tensor writing ----------------------------------------
#
# A surgery reads two models and writes one. Parsing a file with protobuf copies every
# tensor into the message, and every read of `raw_data` copies it again; writing serialises
# the whole model into one more buffer. Instead, load(..., mapped=MappedData()) scans the
# file's wire format, parses only the small parts (graph, nodes, tensor headers) and leaves
# the payload of each large tensor where it is: a read-only numpy view of the memory-mapped
# file (the .onnx file itself, or its external data file, after the same safety checks).
# save(..., data={...}) writes the tensors it is given straight from such arrays, chunk by
# chunk, so no whole-model buffer is ever built.

import mmap as _mmap  # noqa: E402

MAP_MIN_BYTES = 1 << 16   # tensors at least this large are mapped; smaller ones are parsed as usual
CHUNK_BYTES = 1 << 25     # bytes per write when streaming a tensor
EXTERNAL_MIN_BYTES = 1024  # in an external-data output, smaller tensors stay inline

_MAPPABLE = {getattr(_T, n) for n in ("FLOAT", "DOUBLE", "FLOAT16", "INT8", "UINT8", "INT16", "UINT16", "INT32",
                                      "UINT32", "INT64", "UINT64", "BOOL")}


def _np_dtype(data_type: int) -> np.dtype:
    return np.dtype(onnx.helper.tensor_dtype_to_np_dtype(data_type)).newbyteorder("<")


class MappedData:
    """Read-only arrays over memory-mapped model files, by tensor name.

    Pages are read from the file (page cache) when touched; release(name) drops a tensor's
    pages from the process again, so a model larger than memory can be walked tensor by tensor."""

    def __init__(self):
        self.arrays: dict[str, np.ndarray] = {}
        self._maps: dict[str, _mmap.mmap] = {}
        self._where: dict[str, tuple[_mmap.mmap, int, int]] = {}
        self._files: dict[str, tuple[Path, int, int]] = {}

    def _map(self, path: Path) -> _mmap.mmap:
        key = str(path)
        if key not in self._maps:
            with open(path, "rb") as fh:
                self._maps[key] = _mmap.mmap(fh.fileno(), 0, access=_mmap.ACCESS_READ)
        return self._maps[key]

    def add(self, tensor, path: Path, offset: int, length: int) -> None:
        mm = self._map(path)
        dtype = _np_dtype(tensor.data_type)
        arr = np.frombuffer(mm, dtype=dtype, count=length // dtype.itemsize, offset=offset)
        self.arrays[tensor.name] = arr.reshape(tuple(int(d) for d in tensor.dims))
        self._where[tensor.name] = (mm, offset, length)
        self._files[tensor.name] = (Path(path), offset, length)

    def file_range(self, name: str) -> tuple[Path, int, int] | None:
        """(file, offset, length) of a mapped tensor's bytes: the writer copies them inside the kernel."""
        return self._files.get(name)

    def __contains__(self, name) -> bool:
        return name in self.arrays

    def __getitem__(self, name) -> np.ndarray:
        return self.arrays[name]

    def release(self, name: str) -> None:
        """Let the kernel drop the pages of `name` from this process (they stay in the page cache)."""
        advice = getattr(_mmap, "MADV_DONTNEED", None)
        if name not in self._where or advice is None:
            return
        mm, offset, length = self._where[name]
        page = _mmap.PAGESIZE
        start = offset - offset % page
        try:
            mm.madvise(advice, start, min(len(mm), offset + length) - start)
        except (OSError, ValueError):  # pragma: no cover - an old kernel: the pages simply stay
            pass

    def prefetch(self, name: str) -> None:
        """Ask the kernel to read a tensor's pages ahead (large reads, not one page fault at a time)."""
        advice = getattr(_mmap, "MADV_WILLNEED", None)
        if name not in self._where or advice is None:
            return
        mm, offset, length = self._where[name]
        start = offset - offset % _mmap.PAGESIZE
        try:
            mm.madvise(advice, start, min(len(mm), offset + length) - start)
        except (OSError, ValueError):  # pragma: no cover - advice only
            pass

    def nbytes(self) -> int:
        return sum(length for _, _, length in self._where.values())


def _varint(buf, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def _fields(buf, start: int, end: int):
    """(field number, wire type, field start, value start, value end) of each field in buf[start:end]."""
    pos = start
    while pos < end:
        fstart = pos
        key, pos = _varint(buf, pos)
        num, wt = key >> 3, key & 7
        vstart = pos
        if wt == 0:
            _, pos = _varint(buf, pos)
        elif wt == 1:
            pos += 8
        elif wt == 2:
            n, vstart = _varint(buf, pos)
            pos = vstart + n
        elif wt == 5:
            pos += 4
        else:
            raise ValueError(f"wire type {wt}")
        if pos > end or num == 0:
            raise ValueError("truncated")
        yield num, wt, fstart, vstart, pos


_MODEL_GRAPH, _GRAPH_INITIALIZER, _TENSOR_RAW_DATA = 7, 5, 9


def _parse_mapped(path: Path, mapped: MappedData, where: str) -> onnx.ModelProto | None:
    """Parse the model without the payloads of its large initializers, which are mapped instead.
    None when the file is not laid out as expected: the caller then parses it as usual."""
    try:
        mm = mapped._map(path)
    except (OSError, ValueError):
        return None
    try:
        top, graph, inits = [], [], []
        graphs = 0
        for num, wt, fs, vs, ve in _fields(mm, 0, len(mm)):
            if num == _MODEL_GRAPH and wt == 2:
                graphs += 1
                for gnum, gwt, gfs, gvs, gve in _fields(mm, vs, ve):
                    if gnum == _GRAPH_INITIALIZER and gwt == 2:
                        inits.append((gvs, gve))
                    else:
                        graph.append(mm[gfs:gve])
            else:
                top.append(mm[fs:ve])
        if graphs != 1:
            return None
        model = onnx.ModelProto.FromString(b"".join(top))
        model.graph.MergeFromString(b"".join(graph))
        found = []
        for s, e in inits:
            keep, raw = [], None
            for num, wt, fs, vs, ve in _fields(mm, s, e):
                if num == _TENSOR_RAW_DATA and wt == 2:
                    raw = (fs, vs, ve)   # the last one wins, as in protobuf
                else:
                    keep.append(mm[fs:ve])
            t = model.graph.initializer.add()
            t.MergeFromString(b"".join(keep))
            if raw is None:
                continue
            if raw[2] - raw[1] >= MAP_MIN_BYTES and t.data_type in _MAPPABLE and not t.external_data:
                found.append((t, raw[1], raw[2] - raw[1]))
            else:
                t.raw_data = mm[raw[1]:raw[2]]
    except (DecodeError, RuntimeError, ValueError, IndexError, UnicodeDecodeError):
        return None
    for t, offset, length in found:
        if any(d < 0 for d in t.dims) or length != tensor_nbytes(t):
            t.raw_data = mm[offset:offset + length]   # left to the usual checks, which refuse it
            continue
        mapped.add(t, path, offset, length)
    return model


def _map_external(model: onnx.ModelProto, base: Path, found: list, mapped: MappedData) -> None:
    """Checked external tensors: large ones are mapped, small ones read into raw_data (shape inference needs them)."""
    for tensor, path, offset, length in found:
        if length >= MAP_MIN_BYTES and tensor.data_type in _MAPPABLE:
            mapped.add(tensor, path, offset, length)
        else:
            with open(path, "rb") as fh:
                fh.seek(offset)
                tensor.raw_data = fh.read(length)
            del tensor.external_data[:]
            tensor.data_location = onnx.TensorProto.DEFAULT


def _copy_except(src, dst, skip: set[str]) -> None:
    """Copy the fields of a message but those named in `skip` (without copying the skipped ones)."""
    for fd, value in src.ListFields():
        if fd.name in skip:
            continue
        try:
            if fd.is_repeated:
                getattr(dst, fd.name).extend(value)
            elif fd.message_type is not None:
                getattr(dst, fd.name).CopyFrom(value)
            else:
                setattr(dst, fd.name, value)
        except (UnicodeDecodeError, TypeError, ValueError) as exc:
            raise SurgeryError(f"field {fd.name!r} of the model cannot be copied ({_first_line(exc)}); is its text valid UTF-8?") from None


_DATA_FIELDS = {"raw_data", "external_data", "data_location", "float_data", "int32_data", "int64_data", "double_data",
                "uint64_data", "string_data"}


def tensor_header(tensor: onnx.TensorProto) -> onnx.TensorProto:
    """The tensor without its values (name, type, dims, doc, metadata)."""
    t = onnx.TensorProto()
    _copy_except(tensor, t, _DATA_FIELDS)
    return t


def _set_external(tensor: onnx.TensorProto, location: str, offset: int, length: int) -> None:
    del tensor.external_data[:]
    tensor.ClearField("raw_data")
    tensor.data_location = onnx.TensorProto.EXTERNAL
    for k, v in (("location", location), ("offset", str(offset)), ("length", str(length))):
        e = tensor.external_data.add()
        e.key, e.value = k, v


def _key_len(field: int, n: int) -> bytes:
    return _enc_varint((field << 3) | 2) + _enc_varint(n)


def _enc_varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _chunks(value, limit: int):
    """C-order byte chunks of a tensor value: an array, or an object with iter_chunks(limit)."""
    if hasattr(value, "iter_chunks"):
        yield from value.iter_chunks(limit)
        return
    flat = np.ascontiguousarray(value).reshape(-1)
    step = max(1, limit // max(1, flat.itemsize))
    for lo in range(0, flat.size, step):
        yield flat[lo:lo + step]


class _Copier:
    """Writes a value whose bytes lie in a file as they are (an untouched tensor of either model) inside
    the kernel: os.copy_file_range, else os.sendfile; False when neither is possible (the caller then
    writes the value's chunks)."""

    STEP = 1 << 30

    def __init__(self):
        self.fds: dict[Path, int] = {}
        self.ok = hasattr(os, "copy_file_range") or hasattr(os, "sendfile")

    def copy(self, fh, value, wb, progress) -> bool:
        where = getattr(value, "file_range", None)
        where = where() if where is not None and self.ok else None
        if where is None:
            return False
        path, offset, length = where
        if length != _value_nbytes(value):
            return False
        if path not in self.fds:
            self.fds[path] = os.open(path, os.O_RDONLY)
        src, dst = self.fds[path], fh.fileno()
        start, done = os.lseek(dst, 0, os.SEEK_CUR), 0
        try:
            while done < length:
                n = self._step(src, dst, offset + done, min(self.STEP, length - done))
                if n <= 0:
                    raise OSError("no progress")
                done += n
                wb.wrote(n)
                if progress is not None:
                    progress.advance(n)
        except OSError:   # another file system, an old kernel: write from user space instead
            if progress is not None and done:
                progress.advance(-done)
            os.lseek(dst, start, os.SEEK_SET)
            os.ftruncate(dst, start)
            self.ok = False
            return False
        return True

    @staticmethod
    def _step(src: int, dst: int, offset: int, count: int) -> int:
        if hasattr(os, "copy_file_range"):
            try:
                return os.copy_file_range(src, dst, count, offset)
            except OSError as exc:
                if exc.errno not in (errno.EXDEV, errno.ENOSYS, errno.EOPNOTSUPP, errno.EINVAL) or not hasattr(os, "sendfile"):
                    raise
        return os.sendfile(dst, src, offset, count)

    def close(self) -> None:
        for fd in self.fds.values():
            os.close(fd)
        self.fds.clear()


def _write_value(fh, value, wb, progress, copier: _Copier) -> None:
    """One tensor's bytes at the file's position: copied inside the kernel when they lie in a file."""
    if copier.copy(fh, value, wb, progress):
        return
    for chunk in _chunks(value, CHUNK_BYTES):
        _write_all(fh, chunk)
        wb.wrote(chunk.nbytes)
        if progress is not None:
            progress.advance(chunk.nbytes)


def _value_nbytes(value) -> int:
    return int(value.nbytes)


def _write_all(fh, chunk) -> None:
    view = memoryview(np.ascontiguousarray(chunk).reshape(-1).view(np.uint8))   # bytes: also for bfloat16 (ml_dtypes)
    while view:
        n = fh.write(view)
        view = view[n:]


WRITEBACK_BYTES = 1 << 28


class _Writeback:
    """Start writing back what was written so far every WRITEBACK_BYTES (posix_fadvise DONTNEED starts
    the writeback of dirty pages), so that the disk works while the next tensors are computed and the
    final fsync has little left to wait for."""

    def __init__(self, fh):
        self.fh, self.start, self.pending = fh, 0, 0

    def wrote(self, n: int) -> None:
        self.pending += n
        if self.pending >= WRITEBACK_BYTES and hasattr(os, "posix_fadvise"):
            try:
                os.posix_fadvise(self.fh.fileno(), self.start, self.pending, os.POSIX_FADV_DONTNEED)
            except OSError:  # pragma: no cover - advice only
                pass
            self.start += self.pending
            self.pending = 0


def _save_streaming(model: onnx.ModelProto, out: Path, folder: Path, data: dict, progress, external=None,
                    inputs=()) -> Path:
    """Write `model` with the values of the tensors in `data` taken from there, tensor by tensor.
    Up to 2 GB in one file; above, in `<name>.<16 hex>.data` beside it (4 KiB aligned)."""
    graph = model.graph
    for t in graph.initializer:
        if t.name not in data and ext.uses_external_data(t):
            raise SurgeryError(f"tensor {t.name!r} refers to external data that was not loaded; nothing written")
    sizes = {name: _value_nbytes(v) for name, v in data.items()}
    head = onnx.ModelProto()
    _copy_except(model, head, {"graph"})
    g = onnx.GraphProto()
    _copy_except(graph, g, {"initializer"})
    headers = []
    inline_total = head.ByteSize() + g.ByteSize()
    for t in graph.initializer:
        h = tensor_header(t) if t.name in data else t
        headers.append(h)
        inline_total += h.ByteSize() + sizes.get(t.name, 0) + 16
    external = bool(external) or inline_total > PROTOBUF_LIMIT - 2**20
    data_name = new_data_name(out)
    total = sum(sizes.values())
    if progress is not None:
        progress.start("writing", total, len(data))
    tmp_model = tmp_data = None
    copier = _Copier()
    try:
        if external:
            fd, tmp_data = tempfile.mkstemp(prefix=".onnx-surgery-", suffix=".data.tmp", dir=folder)
            offset = 0
            with os.fdopen(fd, "wb", buffering=0) as fh:
                wb = _Writeback(fh)
                for i, t in enumerate(graph.initializer):
                    h = headers[i]
                    n = sizes.get(t.name)
                    if n is None and (not t.HasField("raw_data") or len(t.raw_data) < EXTERNAL_MIN_BYTES):
                        continue
                    if n is None:   # an inline tensor of the model itself
                        value, n = np.frombuffer(t.raw_data, np.uint8), len(t.raw_data)
                        h = tensor_header(t)
                    else:
                        value = data[t.name]
                    pad = (-offset) % 4096
                    if pad:
                        fh.write(b"\0" * pad)
                        offset += pad
                        wb.wrote(pad)
                    _write_value(fh, value, wb, progress, copier)
                    _set_external(h, data_name, offset, n)
                    headers[i] = h
                    offset += n
                    if progress is not None:
                        progress.tensor_done(t.name)
                    sizes[t.name] = -1   # written externally
                os.fsync(fh.fileno())
        fd, tmp_model = tempfile.mkstemp(prefix=".onnx-surgery-", suffix=".onnx.tmp", dir=folder)
        with os.fdopen(fd, "wb", buffering=0) as fh:
            wb = _Writeback(fh)
            _write_all(fh, np.frombuffer(head.SerializeToString(), np.uint8))
            pieces = []
            for t, h in zip(graph.initializer, headers):
                n = sizes.get(t.name)
                if n is None or n < 0:
                    body = h.SerializeToString()
                    pieces.append((_key_len(_GRAPH_INITIALIZER, len(body)) + body, None, 0))
                else:
                    body = h.SerializeToString()
                    inner = len(body) + len(_key_len(_TENSOR_RAW_DATA, n)) + n
                    pieces.append((_key_len(_GRAPH_INITIALIZER, inner) + body + _key_len(_TENSOR_RAW_DATA, n), t.name, n))
            g_bytes = g.SerializeToString()
            g_len = len(g_bytes) + sum(len(p) + n for p, _, n in pieces)
            _write_all(fh, np.frombuffer(_key_len(_MODEL_GRAPH, g_len) + g_bytes, np.uint8))
            for prefix, name, n in pieces:
                _write_all(fh, np.frombuffer(prefix, np.uint8))
                if name is None:
                    continue
                _write_value(fh, data[name], wb, progress, copier)
                if progress is not None:
                    progress.tensor_done(name)
            os.fsync(fh.fileno())
        _publish(out, folder, tmp_model, tmp_data, data_name, inputs)
        tmp_model = tmp_data = None
    finally:
        copier.close()
        if progress is not None:
            progress.finish()
        for leftover in (tmp_model, tmp_data):
            if leftover and os.path.exists(leftover):
                os.unlink(leftover)
    return out
