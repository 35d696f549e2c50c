"""Fuzzing load, plan, apply and save with mutated example models.

A case takes a valid (old, new) pair from make_corpus.seed_pairs(), mutates one or both models
(protobuf fields: dims, data_type, raw_data, node inputs and outputs, op types, attributes,
metadata, ports, opsets, external data; or the serialized bytes), writes them into a temp folder
and runs the public API on them:

    onnx_surgery.load(path); onnx_surgery.plan(old, new); onnx_surgery.surgery(old, new, verify=False).save(out)

Any exception other than SurgeryError is a failure, so is any file written (opened for writing, renamed, removed, linked) outside the temp folder
(an audit hook watches). The inputs must be byte-identical afterwards.

The mutations draw their choices from a RandomChooser seeded per case: case k is the same case
here and in scripts/fuzz_long.py (`--seed k --cases 1` runs it alone). CI runs a fixed set of
seeds, so the same commit always runs the same cases; the long random runs are fuzz_long's, and
each case they find is kept in the hostile corpus (tests/hostile/make_corpus.py). The tests read no
clock: a hang is fuzz_long's to find (its parent gives each child a time limit).

Slow (about 22 s of CPU, 43 with the counts of before): 1250 mutated cases through load, plan,
surgery and save, and 60 option cases with verification, whose attention pairs are exported with torch
first (about 5 s). tests/fuzz_options.py draws the options and the attention pairs. The counts were
2500 and 120: what each test asserts holds case by case (no case fails; some reach the save; every
kind of option outcome occurs, which the first 60 option seeds reach with room to spare: 8 preserved,
13 differing, 39 refused), so fewer cases find fewer things, and finding them is the long runs' job
(scripts/fuzz_long.py; ONNX_SURGERY_FUZZ_CASES and ONNX_SURGERY_FUZZ_OPTION_CASES raise the counts here).
"""
from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import AttributeProto, TensorProto, helper

import make_corpus  # noqa: E402

from onnx_surgery.cli import one_line  # noqa: E402
from onnx_surgery.errors import SurgeryError  # noqa: E402
import onnx_surgery  # noqa: E402  (the public API: onnx_surgery.load, .plan, .surgery)

CASE_SECONDS = 20          # fuzz_long: a case taking longer than this is a hang (the tests read no clock)


# --------------------------------------------------------------------------
# choices

class RandomChooser:
    def __init__(self, rng: random.Random):
        self.rng = rng

    def int(self, lo: int, hi: int) -> int:
        return self.rng.randint(lo, hi)

    def choice(self, seq):
        seq = list(seq)
        return seq[self.int(0, len(seq) - 1)]

    def bool(self, p: float = 0.5) -> bool:
        return self.rng.random() < p

    def bytes(self, n: int) -> bytes:
        return bytes(self.rng.getrandbits(8) for _ in range(n))


INTS = [-(2**63), -(2**31), -2, -1, 0, 1, 2, 3, 4, 5, 8, 9, 16, 255, 2**31 - 1, 2**31, 2**40, 2**62, 2**63 - 1]
OPS = ["Gemm", "MatMul", "Add", "Mul", "Relu", "Identity", "Conv", "ConvTranspose", "LSTM", "GRU", "RNN",
       "BatchNormalization", "LayerNormalization", "InstanceNormalization", "Gather", "Reshape", "Flatten", "Transpose",
       "Concat", "Split", "Slice", "Squeeze", "Unsqueeze", "Softmax", "ReduceMean", "Pad", "Expand", "Tile", "Cast",
       "Shape", "Constant", "If", "Loop", "Scan", "QLinearMatMul", "MatMulInteger", "DequantizeLinear", "Where", "NoSuchOp"]
ATTRS = ["transA", "transB", "alpha", "beta", "axis", "axes", "perm", "group", "kernel_shape", "pads", "strides",
         "dilations", "auto_pad", "hidden_size", "direction", "layout", "epsilon", "keepdims", "to", "split", "value",
         "linear_before_reset", "noop_with_empty_axes", "body", "then_branch"]
META_KEYS = ["onnx_surgery.units.obs", "onnx_surgery.units.q", "onnx_surgery.units.img", "onnx_surgery.units.seq",
             "onnx_surgery.units.tokens", "onnx_surgery.axis.obs", "onnx_surgery.axis.img", "onnx_surgery.rename.obs",
             "onnx_surgery.rename.q", "onnx_surgery.units.ghost"]
NODE_META = ["onnx_surgery.layer_id", "onnx_surgery.out_units", "pkg.torch.onnx.name_scopes"]


def _meta_value(c) -> str:
    k = c.int(0, 11)
    if k == 0:
        return "[" * c.int(1, 3000)                       # deep nesting
    if k == 1:
        return json.dumps([str(c.int(0, 3)) for _ in range(c.int(0, 6))])    # duplicates likely
    if k == 2:
        return json.dumps(list(range(c.int(0, 10))))
    if k == 3:
        return json.dumps({"a": 1})
    if k == 4:
        return c.bytes(c.int(0, 12)).decode("latin-1")
    if k == 5:
        return str(c.choice(INTS))
    if k == 6:
        return json.dumps([[1], None, True, 1.5])
    if k == 7:
        return "['', 'fc1', " * c.int(1, 3) + "]"           # a broken torch name-scope list
    if k == 8:
        return repr(c.choice([["", "fc1", "x"], 7, "fc1", ("a",), {"a": 1}, [None]]))
    if k == 9:
        return json.dumps(["x", "v", "a", "w"][: c.int(0, 4)])
    if k == 10:
        return c.choice(["fc1", "fc2", "enc", "head", "conv1", "lstm", "embed", "bn", "fc", ""])
    return "x" * c.int(0, 100000)


def _attr(c, name: str) -> AttributeProto:
    k = c.int(0, 8)
    if k == 0:
        return helper.make_attribute(name, c.choice(INTS))
    if k == 1:
        return helper.make_attribute(name, c.choice([0.0, -1.0, 1e-30, 1e30, float("nan"), float("inf")]))
    if k == 2:
        return helper.make_attribute(name, [c.choice(INTS) for _ in range(c.int(1, 6))])
    if k == 3:
        return helper.make_attribute(name, c.choice([b"NOTSET", b"SAME_UPPER", b"VALID", b"reverse", b"bidirectional", b"\xff"]))
    if k == 4:
        return helper.make_attribute(name, [0.5] * c.int(1, 4))
    if k == 5:
        return helper.make_attribute(name, helper.make_tensor("t", TensorProto.FLOAT, [2], [1.0, 2.0]))
    if k == 6:
        body = helper.make_graph([helper.make_node("Identity", ["obs"], ["y"])], "g", [],
                                 [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)])
        return helper.make_attribute(name, body)
    if k == 7:
        a = helper.make_attribute(name, 1)
        a.type = c.int(0, 14)       # a type that does not match the value
        return a
    return helper.make_attribute(name, [b"x", b"y"])


def _names(m: onnx.ModelProto) -> list[str]:
    g = m.graph
    out = [t.name for t in g.initializer] + [i.name for i in g.input] + [o.name for o in g.output]
    for n in g.node:
        out += list(n.input) + list(n.output)
    return out + ["", "ghost", "q", "obs"]


# attribute values of the right type, for mutations that pass the schema check and reach the surgery
TYPED_ATTRS = {"transA": [0, 1], "transB": [0, 1], "alpha": [0.5, 1.0, 2.0], "beta": [0.0, 1.0], "axis": [-2, -1, 0, 1, 2, 3],
               "group": [1, 2, 3, 4], "pads": [[0, 0, 0, 0], [1, 1, 1, 1], [2, 0, 0, 2]], "strides": [[1, 1], [2, 2]],
               "dilations": [[1, 1], [2, 1]], "kernel_shape": [[3, 3], [1, 1], [2, 2]], "epsilon": [1e-5, 0.1, 0.0],
               "direction": [b"forward", b"reverse", b"bidirectional"], "hidden_size": [2, 4, 6, 8], "layout": [0, 1],
               "keepdims": [0, 1], "auto_pad": [b"NOTSET", b"SAME_UPPER", b"VALID"], "perm": [[1, 0], [0, 2, 1], [0, 1]]}
MILD = (9, 10, 11, 14, 21, 22, 23, 23)


def mutate_proto(m: onnx.ModelProto, c, mild: bool = False) -> str:
    """One mutation of a protobuf field, in place. Returns what it did.
    `mild`: only mutations that often survive loading (metadata, shapes, attribute values, numbers)."""
    g = m.graph
    kind = c.choice(MILD) if mild else c.int(0, 23)
    inits = list(g.initializer)
    nodes = list(g.node)
    if kind == 22 and inits:                      # dims changed, the bytes still fit (same element count)
        t = c.choice(inits)
        dims = list(t.dims)
        n = int(np.prod(dims)) if dims else 1
        k = c.int(0, 2)
        new = dims[::-1] if k == 0 else [n] if k == 1 else [d for d in (1, n) if True] + ([1] if c.bool() else [])
        del t.dims[:]
        t.dims.extend(new)
        return f"dims of {t.name}: {dims} -> {new}"
    if kind == 23 and nodes:                      # an attribute value of the right type
        n = c.choice(nodes)
        try:
            allowed = sorted(set(onnx.defs.get_schema(n.op_type, 17, n.domain).attributes) & set(TYPED_ATTRS))
        except Exception:
            allowed = []
        name = c.choice(allowed or sorted(TYPED_ATTRS))
        keep = [a for a in n.attribute if a.name != name]
        del n.attribute[:]
        n.attribute.extend(keep)
        n.attribute.append(helper.make_attribute(name, c.choice(TYPED_ATTRS[name])))
        return f"attribute {name} of {n.name}: {onnx.helper.get_attribute_value(n.attribute[-1])}"
    if kind == 0 and inits:                       # dims
        t = c.choice(inits)
        del t.dims[:]
        t.dims.extend(c.choice(INTS[3:12]) if c.bool(0.8) else c.choice(INTS) for _ in range(c.int(0, 4)))
        return f"dims of {t.name}: {list(t.dims)}"
    if kind == 1 and inits:                       # data_type
        t = c.choice(inits)
        t.data_type = c.int(0, 30)
        return f"data_type of {t.name}: {t.data_type}"
    if kind == 2 and inits:                       # raw_data length
        t = c.choice(inits)
        raw = t.raw_data
        k = c.int(0, 3)
        t.raw_data = raw[: c.int(0, len(raw))] if k == 0 else raw + c.bytes(c.int(1, 9)) if k == 1 else \
            c.bytes(len(raw)) if k == 2 else b""
        return f"raw_data of {t.name}: {len(raw)} -> {len(t.raw_data)} bytes"
    if kind == 3 and inits:                       # typed fields instead of raw
        t = c.choice(inits)
        t.ClearField("raw_data")
        field = c.choice(["float_data", "int32_data", "int64_data", "double_data", "string_data"])
        n = c.int(0, 40)
        if field == "string_data":
            t.string_data.extend(b"s" for _ in range(n))
        else:
            getattr(t, field).extend([1] * n)
        return f"{t.name}: {n} values in {field}"
    if kind == 4 and nodes:                       # node inputs
        n = c.choice(nodes)
        names = _names(m)
        k = c.int(0, 2)
        if k == 0 and len(n.input):
            i = c.int(0, len(n.input) - 1)
            n.input[i] = c.choice(names)
        elif k == 1:
            n.input.append(c.choice(names))
        elif len(n.input):
            del n.input[c.int(0, len(n.input) - 1)]
        return f"inputs of {n.name}: {list(n.input)}"
    if kind == 5 and nodes:                       # node outputs
        n = c.choice(nodes)
        if len(n.output) and c.bool():
            n.output[c.int(0, len(n.output) - 1)] = c.choice(_names(m))
        else:
            n.output.append(c.choice(_names(m)))
        return f"outputs of {n.name}: {list(n.output)}"
    if kind == 6 and nodes:                       # op type
        n = c.choice(nodes)
        n.op_type = c.choice(OPS)
        return f"op of {n.name}: {n.op_type}"
    if kind in (7, 8) and nodes:                  # attributes
        n = c.choice(nodes)
        name = c.choice(ATTRS)
        keep = [a for a in n.attribute if a.name != name]
        del n.attribute[:]
        n.attribute.extend(keep)
        n.attribute.append(_attr(c, name))
        return f"attribute {name} of {n.name}"
    if kind == 9:                                 # model metadata
        e = m.metadata_props.add()
        e.key, e.value = c.choice(META_KEYS), _meta_value(c)
        return f"metadata {e.key}"
    if kind == 10 and nodes:                      # node metadata
        n = c.choice(nodes)
        e = n.metadata_props.add()
        e.key, e.value = c.choice(NODE_META), _meta_value(c)
        return f"node metadata {e.key} of {n.name}"
    if kind == 11:                                # port shapes and types
        vi = c.choice(list(g.input) + list(g.output))
        k = c.int(0, 3)
        if k == 0:
            vi.type.tensor_type.elem_type = c.int(0, 30)
        elif k == 1 and len(vi.type.tensor_type.shape.dim):
            d = c.choice(list(vi.type.tensor_type.shape.dim))
            d.dim_value = c.choice(INTS[3:])
        elif k == 2:
            vi.type.tensor_type.shape.dim.add().dim_value = c.int(0, 5)
        else:
            vi.type.ClearField("tensor_type")
        return f"type of port {vi.name}"
    if kind == 12:                                # remove or duplicate ports
        ports = g.input if c.bool() else g.output
        if len(ports) and c.bool():
            del ports[c.int(0, len(ports) - 1)]
            return "removed a port"
        if len(ports):
            ports.add().CopyFrom(ports[0])
        return "duplicated a port"
    if kind == 13:                                # opsets and IR version
        k = c.int(0, 3)
        if k == 0:
            m.opset_import[0].version = c.choice([1, 6, 9, 11, 13, 17, 21, 28, 29, 999, 0, -1])
        elif k == 1:
            m.ir_version = c.choice([0, 1, 3, 7, 8, 10, 14, 15, 99])
        elif k == 2:
            m.opset_import.add().CopyFrom(helper.make_opsetid(c.choice(["", "ai.onnx.ml", "com.microsoft", "x.y"]), c.int(-1, 30)))
        elif nodes:
            c.choice(nodes).domain = c.choice(["ai.onnx", "com.microsoft", "ai.onnx.ml", "x.y", "local"])
        return "opsets"
    if kind == 14 and nodes:                      # remove, duplicate or swap nodes
        k = c.int(0, 2)
        if k == 0:
            del g.node[c.int(0, len(nodes) - 1)]
        elif k == 1:
            g.node.add().CopyFrom(c.choice(nodes))
        elif len(nodes) > 1:
            i, j = c.int(0, len(nodes) - 1), c.int(0, len(nodes) - 1)
            a, b = onnx.NodeProto(), onnx.NodeProto()
            a.CopyFrom(g.node[i])
            b.CopyFrom(g.node[j])
            g.node[i].CopyFrom(b)
            g.node[j].CopyFrom(a)
        return "nodes reordered"
    if kind == 15 and inits:                      # initializer names
        t = c.choice(inits)
        t.name = c.choice(_names(m))
        return f"initializer renamed {t.name}"
    if kind == 16 and inits:                      # external data fields, without a file (or with a wrong one)
        t = c.choice(inits)
        t.data_location = TensorProto.EXTERNAL
        for key in ("location", "offset", "length", c.choice(["checksum", "basepath", "evil", "location"])):
            e = t.external_data.add()
            e.key = key
            e.value = {"location": c.choice(["w.bin", "../w.bin", "/etc/hostname", "", "a/../../b", "x\0y", "w.bin"]),
                       "offset": str(c.choice(INTS)), "length": str(c.choice(INTS))}.get(key, c.choice(["0", "x", "/tmp"]))
        return f"external data on {t.name}"
    if kind == 17:                                # a Constant node
        value = helper.make_tensor("v", TensorProto.INT64, [2], [c.choice(INTS), c.choice(INTS)])
        node = helper.make_node("Constant", [], [c.choice(_names(m))], value=value)
        g.node.insert(c.int(0, len(nodes)), node)
        return "Constant inserted"
    if kind == 18:                                # a subgraph node holding weights
        body = helper.make_graph([helper.make_node("Identity", [c.choice(_names(m))], ["by"])], "body", [],
                                 [helper.make_tensor_value_info("by", TensorProto.FLOAT, None)],
                                 [onnx.numpy_helper.from_array(np.ones((2, 2), np.float32), "bw")] if c.bool() else [])
        node = helper.make_node("If", [c.choice(_names(m))], [c.choice(_names(m))], then_branch=body, else_branch=body)
        g.node.insert(c.int(0, len(nodes)), node)
        return "If inserted"
    if kind == 19:                                # sparse initializer or value_info junk
        if c.bool():
            sp = helper.make_sparse_tensor(helper.make_tensor("sv", TensorProto.FLOAT, [1], [1.0]),
                                           helper.make_tensor("si", TensorProto.INT64, [1], [c.choice(INTS)]), [4])
            g.sparse_initializer.append(sp)
            return "sparse initializer"
        vi = g.value_info.add()
        vi.CopyFrom(helper.make_tensor_value_info(c.choice(_names(m)), c.int(0, 16), [c.choice(INTS[3:])]))
        return "value_info"
    if kind == 20:                                # a model-local function
        fn = helper.make_function("local", c.choice(["F", "Gemm"]), ["x"], ["y"],
                                  [helper.make_node(c.choice(OPS), ["x"], ["y"])], [helper.make_opsetid("", 17)])
        m.functions.append(fn)
        if nodes and c.bool():
            n = c.choice(nodes)
            n.domain, n.op_type = "local", fn.name
        return "function"
    if inits:                                     # numbers: NaN, Inf, huge
        t = c.choice(inits)
        if t.data_type == TensorProto.FLOAT and len(t.raw_data) >= 4:
            arr = np.frombuffer(t.raw_data, np.float32).copy()
            arr[c.int(0, arr.size - 1)] = c.choice([np.nan, np.inf, -np.inf, 3e38, 0.0])
            t.raw_data = arr.tobytes()
        return f"special values in {t.name}"
    return "nothing"


def mutate_bytes(data: bytes, c) -> bytes:
    k = c.int(0, 4)
    if not data:
        return c.bytes(c.int(0, 64))
    if k == 0:
        return data[: c.int(0, len(data))]
    if k == 1:
        b = bytearray(data)
        for _ in range(c.int(1, 8)):
            b[c.int(0, len(b) - 1)] = c.int(0, 255)
        return bytes(b)
    if k == 2:
        i = c.int(0, len(data))
        return data[:i] + c.bytes(c.int(1, 32)) + data[i:]
    if k == 3:
        i, j = sorted((c.int(0, len(data)), c.int(0, len(data))))
        return data[:i] + data[i:j] * c.int(2, 3) + data[j:]
    i = c.int(0, len(data))
    return data[:i] + data[i + c.int(1, 16):]


# --------------------------------------------------------------------------
# the guard: writes outside the temp folder, time limit

class Escape(AssertionError):
    pass


class Hang(AssertionError):
    pass


class _Guard:
    def __init__(self):
        self.root: str | None = None
        self.bad: list[str] = []

    def inside(self, path) -> bool:
        try:
            p = os.path.realpath(os.fsdecode(path))
        except (TypeError, ValueError):
            return True
        return p == self.root or p.startswith(self.root + os.sep)


GUARD = _Guard()
_WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND


def _audit(event: str, args) -> None:
    root = GUARD.root
    if root is None:
        return
    if event == "open":
        path, mode, flags = (list(args) + [None, None, None])[:3]
        if path is None or isinstance(path, int):
            return
        writes = (isinstance(mode, str) and any(ch in mode for ch in "wax+")) or \
                 (isinstance(flags, int) and flags & _WRITE_FLAGS)
        if writes and not GUARD.inside(path):
            GUARD.bad.append(f"open({path!r}, {mode!r}, {flags!r})")
    elif event in ("os.rename", "os.replace", "os.link", "os.symlink"):
        for p in args[:2]:
            if isinstance(p, (str, bytes, os.PathLike)) and not GUARD.inside(p):
                GUARD.bad.append(f"{event}{args[:2]!r}")
    elif event in ("os.remove", "os.rmdir", "os.mkdir", "os.truncate", "os.chmod", "os.chown", "os.utime", "shutil.rmtree",
                   "shutil.copyfile", "shutil.move"):
        p = args[0] if args else None
        if isinstance(p, (str, bytes, os.PathLike)) and not GUARD.inside(p):
            GUARD.bad.append(f"{event}({p!r})")


sys.addaudithook(_audit)


@contextmanager
def guarded(root: Path, seconds: float | None = None):
    """Record writes outside `root`; with `seconds` (scripts/fuzz_long.py, never a test: a loaded machine
    is not a defect) raise Hang after that long (SIGALRM, main thread only)."""
    import faulthandler
    GUARD.root, GUARD.bad = os.path.realpath(root), []
    cwd = os.getcwd()
    cwd_before = set(os.listdir(cwd))

    def alarm(signum, frame):
        raise Hang(f"no answer after {seconds} s")
    old = signal.signal(signal.SIGALRM, alarm) if seconds and hasattr(signal, "SIGALRM") else None
    if old is not None:
        signal.setitimer(signal.ITIMER_REAL, seconds)
        # a hang inside native code never returns to the SIGALRM handler: then dump the stacks and stop the process
        faulthandler.dump_traceback_later(seconds * 3, exit=True)
    try:
        yield GUARD
    finally:
        if old is not None:
            faulthandler.cancel_dump_traceback_later()
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)
        GUARD.root = None
        new = set(os.listdir(cwd)) - cwd_before   # a relative path written by native code would land here
        if new:
            GUARD.bad.append(f"new files in the working folder {cwd}: {sorted(new)[:3]}")


# --------------------------------------------------------------------------
# one case

SEEDS = make_corpus.seed_pairs()
SEED_BYTES = {k: (a.SerializeToString(), b.SerializeToString()) for k, (a, b) in SEEDS.items()}


def make_case(c, folder: Path) -> tuple[Path, Path, list[str]]:
    """Write a mutated pair into `folder`; returns the paths and what was done."""
    seed = c.choice(sorted(SEEDS))
    raw = list(SEED_BYTES[seed])
    what = [f"seed {seed}"]
    targets = c.choice([[0], [1], [0, 1]])
    mild = c.bool(0.5)
    for i in targets:
        m = onnx.ModelProto()
        m.ParseFromString(raw[i])
        for _ in range(c.int(1, 3)):
            try:
                what.append(f"{'old new'.split()[i]}: {mutate_proto(m, c, mild)}")
            except (ValueError, TypeError, IndexError) as exc:   # helper refused to build the mutation
                what.append(f"mutation not built ({type(exc).__name__})")
        try:
            raw[i] = m.SerializeToString()
        except Exception as exc:  # a mutation protobuf itself refuses to serialise (bad UTF-8 in a string)
            what.append(f"unserialisable ({type(exc).__name__}): seed kept")
        if not mild and c.bool(0.15):
            raw[i] = mutate_bytes(raw[i], c)
            what.append(f"{'old new'.split()[i]}: bytes mutated")
    old, new = folder / "old.onnx", folder / "new.onnx"
    old.write_bytes(raw[0])
    new.write_bytes(raw[1])
    if c.bool(0.2):  # a data file beside the models, for external-data mutations to find
        (folder / "w.bin").write_bytes(c.bytes(c.int(0, 96)))
    return old, new, what


LAST_ERROR = [""]   # the last SurgeryError message (for statistics)


def run_case(old: Path, new: Path, folder: Path, c=None, seconds: float | None = None) -> str:
    """Run the API steps; returns how far it got. Raises on a failure (anything but SurgeryError).
    seconds: a time limit (fuzz_long's; the tests have none)."""
    digests = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.iterdir() if p.is_file()}
    out = folder / "out" / "result.onnx"
    out.parent.mkdir()
    reached = "load"
    with guarded(folder, seconds) as guard:
        try:
            onnx_surgery.load(old)
            onnx_surgery.load(new)
            reached = "plan"
            onnx_surgery.plan(old, new)
            reached = "surgery"
            result = onnx_surgery.surgery(old, new, verify=False)
            reached = "save"
            result.save(out)
            reached = "saved"
        except SurgeryError as exc:
            msg = str(exc)
            LAST_ERROR[0] = msg
            assert msg.strip(), "an error without a message"
            assert "\n" not in one_line(exc)   # as the command prints it (names from the model may hold newlines)
    if guard.bad:   # (checked after the block: it adds what appeared in the working folder)
        raise Escape(f"wrote outside the temp folder: {guard.bad[:3]}")
    for p, d in digests.items():
        assert hashlib.sha256(p.read_bytes()).hexdigest() == d, f"{p.name} changed"
    if reached == "saved":
        onnx.ModelProto().ParseFromString(out.read_bytes())   # the output is a complete protobuf
    leftovers = [p.name for p in out.parent.iterdir() if p.name != "result.onnx" and not p.name.endswith(".data")]
    assert not leftovers, f"temp files left: {leftovers}"
    return reached


def one_case(c, base: Path) -> tuple[str, list[str]]:
    folder = Path(tempfile.mkdtemp(prefix="case-", dir=base))
    old, new, what = make_case(c, folder)
    try:
        return run_case(old, new, folder, c), what
    except BaseException as exc:
        exc.args = (*exc.args, "case: " + "; ".join(what))
        raise


# --------------------------------------------------------------------------
# the tests: a fixed set of seeded cases


@pytest.fixture(autouse=True)
def _own_working_folder(tmp_path, monkeypatch):
    """The guard reports new files in the working folder: one no other test writes to, also when
    pytest-xdist runs other tests beside these in the same checkout."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)

CI_SEEDS = range(int(os.environ.get("ONNX_SURGERY_FUZZ_CASES", "1250")))   # about 12 s of CPU


def test_seeds_are_valid(tmp_path):
    for name, (old, new) in SEEDS.items():
        folder = tmp_path / name
        folder.mkdir()
        o, n = make_corpus.save(old, folder / "old.onnx"), make_corpus.save(new, folder / "new.onnx")
        assert run_case(o, n, folder) == "saved", name


def test_guard_sees_a_write_outside(tmp_path):
    outside = Path(tempfile.mkdtemp())
    try:
        with guarded(tmp_path) as g:
            (outside / "x").write_text("x")
        assert g.bad and "x" in g.bad[0]
        with guarded(tmp_path) as g:
            (tmp_path / "y").write_text("y")
        assert not g.bad
    finally:
        (outside / "x").unlink()
        outside.rmdir()


def test_fuzz_api(tmp_path):
    """Cases 0..N-1 of the mutations, each from its own seed: the same cases on every run."""
    stats: dict[str, int] = {}
    failures = []
    for seed in CI_SEEDS:
        try:
            reached, _ = one_case(RandomChooser(random.Random(seed)), tmp_path)
        except Exception as exc:  # noqa: BLE001 - anything but SurgeryError is a finding (Hang, Escape included)
            failures.append(f"seed {seed}: {type(exc).__name__}: {str(exc)[:300]}")
            continue
        stats[reached] = stats.get(reached, 0) + 1
    print("fuzz cases by the step they reached:", stats)
    assert not failures, f"{len(failures)} of {len(CI_SEEDS)} cases failed (rerun one: scripts/fuzz_long.py --seed S " \
                         "--cases 1 --keep DIR):\n" + "\n".join(failures[:10])
    # the mutations must not all be refused at the door: some cases get to the surgery and the save
    assert stats.get("saved", 0) > len(CI_SEEDS) // 20, stats


OPTION_SEEDS = range(int(os.environ.get("ONNX_SURGERY_FUZZ_OPTION_CASES", "60")))   # about 10 s of CPU


def test_fuzz_options_and_attention(tmp_path):
    """Drawn options (pairs, renames, init levers, noise, sample counts, tolerances; valid and out of range)
    on the MLP seeds and on attention pairs (heads split and merged, a causal mask, a tied table):
    out-of-range values are refused, PRESERVED means something was compared (tests/fuzz_options.py)."""
    import fuzz_options
    stats: dict[str, int] = {}
    failures = []
    for seed in OPTION_SEEDS:
        folder = Path(tempfile.mkdtemp(prefix="case-", dir=tmp_path))
        try:
            happened, _ = fuzz_options.run_options_case(RandomChooser(random.Random(seed)), folder, SEED_BYTES)
        except Exception as exc:  # noqa: BLE001 - anything but SurgeryError is a finding
            failures.append(f"seed {seed}: {type(exc).__name__}: {str(exc)[:300]}")
            continue
        stats[happened] = stats.get(happened, 0) + 1
    print("option cases:", stats)
    assert not failures, f"{len(failures)} of {len(OPTION_SEEDS)} option cases failed (rerun one: scripts/fuzz_long.py " \
                         "--options --seed S --cases 1):\n" + "\n".join(failures[:10])
    # every kind of outcome is reached: refusals of drawn bad values, verified surgeries, differing ones
    assert stats.get("preserved", 0) and stats.get("differs", 0) and sum(v for k, v in stats.items()
                                                                         if k.startswith("refused ")) > 10, stats


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q", "-s"]))
