"""Valid example models and a corpus of hostile or broken inputs for onnx-surgery.

Nothing is downloaded: every case is generated with onnx.helper into a folder
given on the command line (or by the tests, a tmp dir):

    python tests/hostile/make_corpus.py DEST        # writes DEST/<case>/... and prints the cases

Each case is one run of the command: `onnx-surgery OLD NEW -o OUT [args]`, the
exit code it must give and a regular expression its one-line error must match.
Files outside a case's folder (`outside/`) stand for what an attacker would like
to read or overwrite; the tests check they are never touched.
"""
from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
from onnx import AttributeProto, TensorProto, helper, numpy_helper

OPSET = 17

# --------------------------------------------------------------------------
# valid example models


def _np(dtype) -> np.dtype:
    return np.dtype(helper.tensor_dtype_to_np_dtype(dtype)) if isinstance(dtype, int) else np.dtype(dtype)


def _tensor(values: np.ndarray, name: str, elem: int) -> TensorProto:
    """A tensor of any float type with raw_data in ONNX's own layout (bfloat16 included)."""
    if elem == TensorProto.BFLOAT16:
        bits = np.asarray(values, dtype=np.float32).view(np.uint32)
        raw = ((bits + 0x7FFF + ((bits >> 16) & 1)) >> 16).astype("<u2")  # round to nearest even
        t = helper.make_tensor(name, elem, values.shape, raw.tobytes(), raw=True)
        return t
    return numpy_helper.from_array(np.asarray(values, dtype=_np(elem)), name)


def mlp(n_in: int = 2, hidden: int = 8, n_out: int = 2, *, op: str = "gemm", elem: int = TensorProto.FLOAT,
        seed: int = 0, inp: str = "obs", out: str = "q", layers: tuple[str, ...] = ("fc1", "fc2"),
        layer_ids: dict[str, str] | None = None, units: dict[str, list] | None = None,
        opset: int = OPSET) -> onnx.ModelProto:
    """A small MLP: n_in -> hidden (Relu) -> ... -> n_out, as Gemm (transB=1, torch's layout) or MatMul + Add.

    Weights are named like torch's (`fc1.weight`), so the default layer ids are the layer names;
    `layer_ids` writes explicit onnx_surgery.layer_id metadata, `units` the unit ids of ports."""
    rng = np.random.default_rng(seed)
    sizes = [n_in] + [hidden] * (len(layers) - 1) + [n_out]
    nodes, inits = [], []
    x = inp
    for i, name in enumerate(layers):
        a, b = sizes[i], sizes[i + 1]
        w = rng.standard_normal((b, a) if op == "gemm" else (a, b)).astype(np.float32) * 0.5
        bias = rng.standard_normal(b).astype(np.float32) * 0.1
        inits += [_tensor(w, f"{name}.weight", elem), _tensor(bias, f"{name}.bias", elem)]
        y = out if i == len(layers) - 1 else f"{name}_out"
        pre = y if i == len(layers) - 1 else f"{name}_pre"
        if op == "gemm":
            node = helper.make_node("Gemm", [x, f"{name}.weight", f"{name}.bias"], [pre], name=f"/{name}/Gemm", transB=1)
            nodes.append(node)
        else:
            node = helper.make_node("MatMul", [x, f"{name}.weight"], [f"{name}_mm"], name=f"/{name}/MatMul")
            nodes += [node, helper.make_node("Add", [f"{name}_mm", f"{name}.bias"], [pre], name=f"/{name}/Add")]
        if layer_ids and name in layer_ids:
            _set_meta(node, "onnx_surgery.layer_id", layer_ids[name])
        if i < len(layers) - 1:
            nodes.append(helper.make_node("Relu", [pre], [y], name=f"/{name}/Relu"))
        x = y
    graph = helper.make_graph(nodes, "mlp", [helper.make_tensor_value_info(inp, elem, ["batch", n_in])],
                              [helper.make_tensor_value_info(out, elem, ["batch", n_out])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="onnx-surgery-tests")
    model.ir_version = 8
    for tensor, ids in (units or {}).items():
        _set_meta(model, f"onnx_surgery.units.{tensor}", ids if isinstance(ids, str) else json.dumps(ids))
    return model


def _set_meta(proto, key: str, value: str) -> None:
    for p in proto.metadata_props:
        if p.key == key:
            p.value = value
            return
    e = proto.metadata_props.add()
    e.key, e.value = key, value


def example_pair(op: str = "gemm", elem: int = TensorProto.FLOAT) -> tuple[onnx.ModelProto, onnx.ModelProto]:
    """The task's pair: old 2 -> 8 -> 2, new 4 -> 8 -> 3 (two new observations, one new action)."""
    return mlp(2, 8, 2, op=op, elem=elem, seed=0), mlp(4, 8, 3, op=op, elem=elem, seed=1)


def big_pair(hidden: int = 5000, n_in: int = 2, n_out: int = 2) -> tuple[onnx.ModelProto, onnx.ModelProto]:
    """A wide 3-layer MLP whose hidden layer holds hidden**2 floats (5000 -> 100 MB): writing takes a moment."""
    layers = ("fc1", "fc2", "fc3")
    return (mlp(n_in, hidden, n_out, layers=layers, seed=0), mlp(n_in + 2, hidden, n_out + 1, layers=layers, seed=1))


def save(model: onnx.ModelProto, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(model.SerializeToString())
    return path


# --------------------------------------------------------------------------
# the corpus


@dataclass
class Case:
    name: str
    old: Path
    new: Path
    out: Path
    expect: int                   # exit code
    pattern: str                  # regex the one-line error (or, exit 0, the output) must match
    names: list[Path] = field(default_factory=list)   # files the message must name
    args: list[str] = field(default_factory=list)
    why: str = ""

    def argv(self) -> list[str]:
        return [str(self.old), str(self.new), "-o", str(self.out), *self.args]


def external(model: onnx.ModelProto, tensor: str, location: str, *, offset: int | None = 0,
              length: int | None = None, keep: bool = False) -> onnx.ModelProto:
    """Point one initializer at external data (without writing any)."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    for t in m.graph.initializer:
        if t.name == tensor:
            raw = numpy_helper.to_array(t).tobytes()
            n = len(raw) if length is None else length
            if not keep:
                t.ClearField("raw_data")
                t.ClearField("float_data")
            t.data_location = TensorProto.EXTERNAL
            del t.external_data[:]
            for k, v in (("location", location), ("offset", offset), ("length", n)):
                if v is not None:
                    e = t.external_data.add()
                    e.key, e.value = k, str(v)
            return m
    raise KeyError(tensor)


def weight_bytes(model, tensor="fc1.weight") -> bytes:
    for t in model.graph.initializer:
        if t.name == tensor:
            return numpy_helper.to_array(t).tobytes()
    raise KeyError(tensor)


def _set_init(model, name, **fields):
    for t in model.graph.initializer:
        if t.name == name:
            for k, v in fields.items():
                if k == "dims":
                    del t.dims[:]
                    t.dims.extend(v)
                else:
                    setattr(t, k, v)
            return model
    raise KeyError(name)


def _copy(m):
    c = onnx.ModelProto()
    c.CopyFrom(m)
    return c


def _node_meta(model, node_name, key, value):
    for n in model.graph.node:
        if n.name == node_name:
            _set_meta(n, key, value)
            return model
    raise KeyError(node_name)


def build(dest) -> list[Case]:
    """Write every case below `dest` and return them."""
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    if any(dest.iterdir()):
        raise SystemExit(f"make_corpus: {dest} is not empty; give a new or empty folder")
    old_m, new_m = example_pair()
    cases: list[Case] = []

    def case(name, *, old=None, new=None, expect=2, pattern, bad="old", args=(), why="", names=None):
        d = dest / name
        d.mkdir(parents=True, exist_ok=True)
        (d / "outside").mkdir(exist_ok=True)
        old_p, new_p = d / "old.onnx", d / "new.onnx"
        for p, m in ((old_p, old), (new_p, new)):
            if m is None:
                continue
            if isinstance(m, (bytes, str)):
                p.write_bytes(m.encode() if isinstance(m, str) else m)
            elif isinstance(m, onnx.ModelProto):
                save(m, p)
        if old is None and not old_p.exists() and not old_p.is_symlink():
            save(old_m, old_p)
        if new is None and not new_p.exists() and not new_p.is_symlink():
            save(new_m, new_p)
        named = {"old": [old_p], "new": [new_p], "both": [old_p, new_p], "out": []}[bad] if names is None else names
        c = Case(name, old_p, new_p, d / "result.onnx", expect, pattern, named, list(args), why)
        if bad == "out":
            c.names = [c.out]
        cases.append(c)
        return d

    # -- not a model at all ----------------------------------------------------
    case("empty_file", old=b"", pattern=r"empty")
    case("truncated", old=old_m.SerializeToString()[:-37], pattern=r"not an ONNX model|cannot parse|truncated")
    case("random_bytes", old=np.random.default_rng(1).bytes(4096), pattern=r"not an ONNX model|cannot parse")
    case("text_file", old="graph {\n  node { op_type: 'Gemm' }\n}\nthis is not a protobuf\n",
         pattern=r"not an ONNX model|cannot parse")
    case("json_file", new=json.dumps({"graph": {"node": []}}), bad="new", pattern=r"not an ONNX model|cannot parse")
    d = case("directory_as_model", old=None, pattern=r"directory")
    (d / "old.onnx").unlink()
    (d / "old.onnx").mkdir()
    case("missing_file", old=None, pattern=r"no such file")
    (dest / "missing_file" / "old.onnx").unlink()
    case("no_graph", old=onnx.ModelProto(ir_version=8, opset_import=[helper.make_opsetid("", OPSET)]).SerializeToString(),
         pattern=r"no graph")
    m = _copy(old_m)
    del m.opset_import[:]
    case("no_opset", old=m, pattern=r"opset")
    d = case("fifo_as_model", old=None, pattern=r"not a regular file|empty|special")
    (d / "old.onnx").unlink()
    os.mkfifo(d / "old.onnx")

    # -- external data: path traversal (CVE-2022-25882, CVE-2024-27318) --------------------
    secret_bytes = weight_bytes(old_m)  # exactly the size the tensor needs: only the path is wrong

    def secret(d):
        (d / "outside" / "secret.bin").write_bytes(secret_bytes)

    def in_model_dir(name, model, **kw):
        """A case whose old model lives in <case>/model/ and whose attack target is <case>/outside/."""
        d = dest / name
        (d / "model").mkdir(parents=True, exist_ok=True)
        (d / "outside").mkdir(parents=True, exist_ok=True)
        secret(d)
        p = save(model, d / "model" / "old.onnx")
        case(name, old=None, **kw)
        cases[-1].old = p
        cases[-1].names = [p]
        return d

    in_model_dir("ext_dotdot", external(old_m, "fc1.weight", "../outside/secret.bin"), pattern=r"\.\.|leaves the model's folder")
    in_model_dir("ext_dotdot_nested", external(old_m, "fc1.weight", "sub/../../outside/secret.bin"),
                 pattern=r"\.\.|leaves the model's folder")
    d = dest / "ext_absolute"
    in_model_dir("ext_absolute", external(old_m, "fc1.weight", str((d / "outside" / "secret.bin").resolve())),
                 pattern=r"relative path|absolute")
    in_model_dir("ext_etc_passwd", external(old_m, "fc1.weight", "/etc/passwd"), pattern=r"relative path|absolute")
    d = in_model_dir("ext_symlink_out", external(old_m, "fc1.weight", "w.bin"), pattern=r"symlink|outside")
    os.symlink("../outside/secret.bin", d / "model" / "w.bin")
    d = in_model_dir("ext_symlinked_dir", external(old_m, "fc1.weight", "data/w.bin"), pattern=r"symlink|outside")
    os.symlink("../outside", d / "model" / "data")
    (d / "outside" / "w.bin").write_bytes(secret_bytes)
    d = in_model_dir("ext_hardlink_out", external(old_m, "fc1.weight", "w.bin"), pattern=r"hard link")
    os.link(d / "outside" / "secret.bin", d / "model" / "w.bin")
    in_model_dir("ext_missing", external(old_m, "fc1.weight", "nothing_here.bin"), pattern=r"missing")
    d = in_model_dir("ext_is_directory", external(old_m, "fc1.weight", "wdir"), pattern=r"missing|not a regular file")
    (d / "model" / "wdir").mkdir()
    d = in_model_dir("ext_fifo", external(old_m, "fc1.weight", "w.fifo"), pattern=r"missing|not a regular file")
    os.mkfifo(d / "model" / "w.fifo")
    in_model_dir("ext_null_byte", external(old_m, "fc1.weight", "w.bin\0../../outside/secret.bin"),
                 pattern=r"location|NUL|null")
    in_model_dir("ext_empty_location", external(old_m, "fc1.weight", ""), pattern=r"location")
    in_model_dir("ext_windows_drive", external(old_m, "fc1.weight", "C:\\Windows\\win.ini"), pattern=r"relative path|absolute")
    in_model_dir("ext_long_name", external(old_m, "fc1.weight", "a" * 5000), pattern=r"location|missing|too long")
    # offsets and lengths checked against the file
    d = in_model_dir("ext_offset_past_end", external(old_m, "fc1.weight", "w.bin", offset=10**6), pattern=r"bytes .* has")
    (d / "model" / "w.bin").write_bytes(secret_bytes)
    d = in_model_dir("ext_negative_offset", external(old_m, "fc1.weight", "w.bin", offset=-64), pattern=r"bytes|offset")
    (d / "model" / "w.bin").write_bytes(secret_bytes)
    d = in_model_dir("ext_length_short", external(old_m, "fc1.weight", "w.bin", length=8), pattern=r"needs \d+ bytes")
    (d / "model" / "w.bin").write_bytes(secret_bytes)
    d = in_model_dir("ext_length_huge", external(old_m, "fc1.weight", "w.bin", length=2**62), pattern=r"bytes .* has")
    (d / "model" / "w.bin").write_bytes(secret_bytes)
    d = in_model_dir("ext_offset_not_int", external(old_m, "fc1.weight", "w.bin", offset="0x10"), pattern=r"not (an )?integer")
    (d / "model" / "w.bin").write_bytes(secret_bytes)
    d = in_model_dir("ext_file_too_small", external(old_m, "fc1.weight", "w.bin", length=None, offset=None),
                     pattern=r"needs \d+ bytes|has \d+")
    (d / "model" / "w.bin").write_bytes(secret_bytes[:20])

    # -- declared sizes --------------------------------------------------------------
    case("raw_data_short", old=_set_init(_copy(old_m), "fc1.weight", raw_data=b"\0" * 12), pattern=r"needs \d+ bytes")
    case("dims_huge", old=_set_init(_copy(old_m), "fc1.weight", dims=[2**31, 2**31]), pattern=r"bytes")
    case("dims_negative", old=_set_init(_copy(old_m), "fc1.weight", dims=[-8, -2]), pattern=r"negative|dimension|dims")
    case("dims_no_data", old=_set_init(_copy(old_m), "fc1.weight", raw_data=b"", dims=[8, 2]),
         pattern=r"needs \d+|holds|values")
    m = _copy(old_m)
    t = m.graph.initializer[0]
    t.ClearField("raw_data")
    t.float_data.extend([1.0, 2.0, 3.0])
    case("float_data_short", old=m, pattern=r"values|needs")
    case("data_type_unknown", old=_set_init(_copy(old_m), "fc1.weight", data_type=99), pattern=r"data type")
    case("data_type_undefined", old=_set_init(_copy(old_m), "fc1.weight", data_type=0), pattern=r"data type")
    case("max_bytes_budget", args=["--max-bytes", "100"], bad="old", pattern=r"max-bytes")

    # -- graph structure ------------------------------------------------------------
    m = _copy(old_m)
    m.graph.node[0].input[0] = "q"   # the first layer reads the last one's output
    case("cycle", old=m, pattern=r"cycle")
    m = _copy(old_m)
    m.graph.node[1].input[0] = "ghost"
    case("dangling_input", old=m, pattern=r"nothing produces")
    m = _copy(old_m)
    m.graph.node[1].output[0] = "fc1_pre"  # Relu writes the Gemm's output name
    case("duplicate_tensor_name", old=m, pattern=r"produced twice|twice")
    m = _copy(old_m)
    m.graph.initializer.append(_copy_tensor(m.graph.initializer[0]))
    case("duplicate_initializer", old=m, pattern=r"defined twice|twice")
    m = _copy(old_m)
    m.opset_import.append(helper.make_opsetid("com.example.evil", 1))
    m.graph.node[1].domain = "com.example.evil"
    case("unknown_domain", old=m, pattern=r"domain")
    m = _copy(old_m)
    m.graph.node[1].domain = "com.example.undeclared"
    case("undeclared_domain", old=m, pattern=r"domain")
    m = _copy(old_m)
    m.opset_import[0].version = 999
    case("unknown_opset_version", old=m, pattern=r"opset")
    m = _copy(old_m)
    m.ir_version = 999
    case("unknown_ir_version", old=m, pattern=r"IR version|ir_version")
    m = _copy(old_m)
    m.graph.node[0].op_type = "NoSuchOp"
    case("unknown_op", old=m, pattern=r"NoSuchOp")

    # -- what the tool does not transfer -------------------------------------------------
    case("if_subgraph_weights", old=_if_model(), pattern=r"If|subgraph|inside")
    case("loop_subgraph_weights", old=_loop_model(), pattern=r"Loop|subgraph|inside")
    case("function_weights", old=_function_model(), pattern=r"function")
    case("qlinear_matmul", old=_quant_model("QLinearMatMul"), pattern=r"quantized")
    case("matmul_integer", old=_quant_model("MatMulInteger"), pattern=r"quantized|integer")
    case("qlinear_conv", old=_quant_model("QLinearConv"), pattern=r"quantized")
    case("qdq_weights", old=_quant_model("DequantizeLinear"), pattern=r"quantized")

    # -- the annotation contract --------------------------------------------------------
    case("units_wrong_length", old=mlp(2, 8, 2, units={"obs": ["x"]}), pattern=r"unit list has 1 ids")
    case("units_duplicates", old=mlp(2, 8, 2, units={"obs": ["x", "x"]}), pattern=r"listed twice")
    case("units_invalid_json", old=mlp(2, 8, 2, units={"obs": "[x, y"}), pattern=r"not valid JSON")
    case("units_not_a_list", new=mlp(4, 8, 3, seed=1, units={"obs": '{"a": 1}'}), bad="new", pattern=r"JSON list")
    case("units_output_wrong_length", new=mlp(4, 8, 3, seed=1, units={"q": ["a", "b"]}), bad="new", pattern=r"unit list has 2 ids")
    case("duplicate_layer_id", old=mlp(2, 8, 2, layer_ids={"fc1": "enc", "fc2": "enc"}), pattern=r"given to two layers")
    # ids of their own (a user's, not default names, which structural pairing would pair)
    case("no_layer_in_common", new=mlp(4, 8, 3, seed=1, layer_ids={"fc1": "dense_a", "fc2": "dense_b"}), bad="both",
         pattern=r"no layer in common")
    case("no_dense_layer", old=_no_layer_model(), pattern=r"no layer")

    # -- where the output goes -----------------------------------------------------------
    d = case("output_is_old", bad="out", pattern=r"one of the input models")
    cases[-1].out = cases[-1].old
    cases[-1].names = [cases[-1].old]
    d = case("output_symlink_to_new", bad="out", pattern=r"one of the input models")
    os.symlink("new.onnx", d / "link.onnx")
    cases[-1].out = d / "link.onnx"
    cases[-1].names = [d / "link.onnx"]
    d = case("output_hardlink_to_old", bad="out", pattern=r"one of the input models")
    os.link(d / "old.onnx", d / "old_again.onnx")
    cases[-1].out = d / "old_again.onnx"
    cases[-1].names = [d / "old_again.onnx"]
    d = case("output_folder_missing", bad="out", pattern=r"does not exist")
    cases[-1].out = d / "no" / "such" / "dir" / "result.onnx"
    cases[-1].names = [cases[-1].out]
    d = case("output_is_directory", bad="out", pattern=r"directory")
    (d / "result.onnx").mkdir()
    cases[-1].names = [d / "result.onnx"]
    d = case("report_is_old", bad="old", pattern=r"one of the input models")
    cases[-1].args = ["--report", str(cases[-1].old)]
    d = case("output_parent_is_a_file", bad="out", pattern=r"not a folder")
    (d / "plain.txt").write_text("a file, not a folder")
    cases[-1].out = d / "plain.txt" / "result.onnx"
    cases[-1].names = [cases[-1].out]
    d = in_model_dir("output_is_external_data_of_old", external(old_m, "fc1.weight", "w.bin"), bad="out",
                     pattern=r"external data of the input")
    (d / "model" / "w.bin").write_bytes(secret_bytes)
    cases[-1].out = d / "model" / "w.bin"
    cases[-1].names = [cases[-1].out]

    # -- more broken fields ------------------------------------------------------------------
    raw = old_m.SerializeToString().replace(b"/fc1/Gemm", b"/fc1/G\xffmm")
    case("invalid_utf8_name", old=raw, pattern=r"UTF-8")
    case("units_deep_json", old=mlp(2, 8, 2, units={"obs": "[" * 100000}), pattern=r"nested too deeply|not valid JSON")
    m = _copy(old_m)
    sp = helper.make_sparse_tensor(helper.make_tensor("sv", TensorProto.FLOAT, [1], [1.0]),
                                   helper.make_tensor("si", TensorProto.INT64, [1], [3]), [4])
    m.graph.sparse_initializer.append(sp)
    case("sparse_initializer", old=m, pattern=r"sparse")
    m = external(old_m, "fc1.weight", "w.bin")
    e = m.graph.initializer[0].external_data.add()
    e.key, e.value = "basepath", "/etc"
    d = case("ext_unknown_key", old=m, pattern=r"external data key")
    (d / "w.bin").write_bytes(secret_bytes)
    m = _copy(old_m)
    m.graph.input[0].type.ClearField("tensor_type")
    case("input_not_a_tensor", old=m, pattern=r"not a tensor")
    m = _copy(new_m)
    m.graph.input[0].type.tensor_type.shape.dim[1].dim_value = 2**40
    case("input_dim_huge", new=m, bad="new", pattern=r"units on one axis|more than")
    m = _copy(new_m)
    m.graph.input[0].type.tensor_type.shape.dim[0].dim_value = 2**33
    case("verification_feed_huge", new=m, bad="new", pattern=r"verification samples")
    m = _copy(old_m)
    m.graph.node[0].attribute.append(helper.make_attribute("transB", 0))
    case("attribute_twice", old=m, pattern=r"transB")
    m = _copy(old_m)
    del m.graph.node[0].attribute[:]
    m.graph.node[0].attribute.append(helper.make_attribute("transB", [1, 2]))
    case("attribute_wrong_type", old=m, pattern=r"transB|attribute")
    m = _copy(old_m)
    m.graph.node[0].input.extend(["fc1.bias", "fc1.bias"])
    case("too_many_inputs", old=m, pattern=r"input size|inputs")
    lstm_bad = lstm_model()
    _set_init(lstm_bad, "lstm.bias", dims=[32], raw_data=weight_bytes(lstm_bad, "lstm.bias"))
    case("lstm_bias_shape", old=lstm_bad, new=lstm_model(4, 6, 3, seed=1), pattern=r"bias .* has shape")
    conv_bad = conv_model()
    _set_init(conv_bad, "conv1.bias", dims=[1, 4, 1], raw_data=weight_bytes(conv_bad, "conv1.bias"))
    case("conv_bias_shape", old=conv_bad, new=conv_model(4, 5, 3, seed=1), pattern=r"bias .* has shape")
    m = _copy(new_m)
    m.graph.value_info.append(helper.make_tensor_value_info("fc1_out", TensorProto.FLOAT, ["batch", -8]))
    case("value_info_negative_dim", new=m, bad="new", pattern=r"negative dimension")
    m = _copy(new_m)
    _set_meta(m, "onnx_surgery.rename.obs", "obs\n\x0cforged line\r")   # control characters from the model
    case("rename_with_control_chars", new=m, bad="both", pattern=r"rename obs=obs\\n\\x0cforged line\\r")
    d = case("symlink_loop_as_model", old=None, pattern=r"cannot read|symbolic links")
    (d / "old.onnx").unlink()
    os.symlink("old.onnx", d / "old.onnx")
    _fuzz_found(case, old_m, new_m)
    _attribute_cases(case, old_m, new_m)
    return cases


def _set_attr(model, node_index: int, attribute: AttributeProto) -> onnx.ModelProto:
    """`model` with the attribute of that name on one node replaced (or added)."""
    m = _copy(model)
    n = m.graph.node[node_index]
    keep = [a for a in n.attribute if a.name != attribute.name]
    del n.attribute[:]
    n.attribute.extend(keep + [attribute])
    return m


def _graph_value() -> onnx.GraphProto:
    return helper.make_graph([helper.make_node("Identity", ["obs"], ["y"])], "g", [],
                             [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)])


def _fuzz_found(case, old_m, new_m) -> None:
    """Every case a fuzzer (tests/test_fuzz.py, scripts/fuzz_long.py) has found, kept as a regression case."""
    # a Gather whose axis is a GRAPH: layers.py crashed on int(GraphProto) (exit 70)
    gather_bad = _set_attr(embed_model(), 0, helper.make_attribute("axis", _graph_value()))
    for args, suffix in (((), ""), (("--no-verify",), "_no_verify")):
        case(f"gather_axis_graph{suffix}", old=gather_bad, new=embed_model(12, 6, 3, seed=1), args=args,
             pattern=r"node '/embed/Gather' \(Gather\): attribute 'axis' must be of type INT, found GRAPH")
    # a Gemm whose transB is a GRAPH: refused only by onnxruntime, written with --no-verify (exit 0)
    gemm_bad = _set_attr(new_m, 0, helper.make_attribute("transB", _graph_value()))
    for args, suffix in (((), ""), (("--no-verify",), "_no_verify")):
        case(f"gemm_transB_graph{suffix}", new=gemm_bad, bad="new", args=args,
             pattern=r"node '/fc1/Gemm' \(Gemm\): attribute 'transB' must be of type INT, found GRAPH")
    # Squeeze axes outside the rank of its input (propagation indexed past the shape)
    m = lstm_model()
    _set_init(m, "axes0", raw_data=np.array([7], np.int64).tobytes())
    case("squeeze_axes_outside_rank", old=m, new=lstm_model(4, 6, 3, seed=1), pattern=r"axes \[7\]|rank")
    # a Reshape target with a dimension below -1
    m = conv_model()
    m.graph.node[2].CopyFrom(helper.make_node("Reshape", ["r", "shape"], ["f"], name="/Reshape"))
    m.graph.initializer.append(numpy_helper.from_array(np.array([-2, 144], np.int64), "shape"))
    case("reshape_target_below_minus_one", old=m, new=conv_model(4, 5, 3, seed=1), pattern=r"-2|target shape|Reshape")
    # a Slice whose bounds are float tensors (fuzz_long seed 1112192: int(0.65) made a step of 0)
    m = embed_model()
    m.graph.node[1].op_type = "Slice"
    case("slice_float_bounds", old=m, new=embed_model(12, 6, 3, seed=1), pattern=r"holds float32 values; Slice takes integers")
    m = embed_model()
    m.graph.node[1].CopyFrom(helper.make_node("Slice", ["e", "s0", "s4", "s1", "s0"], ["n"], name="/slice"))
    m.graph.initializer.extend([numpy_helper.from_array(np.array([v], np.int64), f"s{v}") for v in (0, 1, 4)])
    case("slice_step_zero", old=m, new=embed_model(12, 6, 3, seed=1), pattern=r"slice step of 0")
    # an input declared with a batch of 0 and nodes out of order (shape inference gives up, so the planner runs
    # the model for its shapes): onnxruntime's LSTM aborted the process on the empty batch (fuzz_long --cli seed 2035603)
    m = lstm_model(4, 6, 3, seed=1)
    m.graph.input[0].type.tensor_type.shape.dim[1].dim_value = 0
    nodes = list(m.graph.node)
    del m.graph.node[:]
    m.graph.node.extend([nodes[1], nodes[0], nodes[2]])
    case("lstm_empty_batch_run_for_shapes", old=lstm_model(), new=m, bad="new", pattern=r"differ beyond the unit axis|cannot tell")
    # a rename in the new model's metadata naming no port of the old model
    m = _copy(new_m)
    _set_meta(m, "onnx_surgery.rename.obs", "ghost")
    case("rename_names_no_old_port", new=m, bad="both", pattern=r"no input named 'ghost'")


def _attribute_cases(case, old_m, new_m) -> None:
    """Attributes against the operator schema and the ranges the tool relies on (onnx_surgery/attributes.py)."""
    a = helper.make_attribute("transB", 1)
    a.g.CopyFrom(_graph_value())                 # declared INT, holds a graph too
    case("attribute_holds_another_type", old=_set_attr(old_m, 0, a), pattern=r"'transB' must be of type INT, found a GRAPH value")
    a = helper.make_attribute("transB", 1)
    a.type = AttributeProto.UNDEFINED
    case("attribute_type_undefined", old=_set_attr(old_m, 0, a), pattern=r"'transB' must be of type INT, found UNDEFINED \(its value is INT\)")
    case("gemm_flag_not_0_or_1", old=_set_attr(old_m, 0, helper.make_attribute("transB", 2)), pattern=r"'transB' = 2 must be 0 or 1")
    case("gather_axis_outside_rank", old=_set_attr(embed_model(), 0, helper.make_attribute("axis", 5)),
         new=embed_model(12, 6, 3, seed=1), pattern=r"'axis' = 5 is outside the rank 2")
    case("conv_group_zero", old=_set_attr(conv_model(), 0, helper.make_attribute("group", 0)), new=conv_model(4, 5, 3, seed=1),
         pattern=r"'group' = 0 must be at least 1")
    case("conv_pads_negative", old=_set_attr(conv_model(), 0, helper.make_attribute("pads", [1, -1, 1, 1])),
         new=conv_model(4, 5, 3, seed=1), pattern=r"'pads' = \[1, -1, 1, 1\] must be a list of values of at least 0")
    case("conv_strides_wrong_length", old=_set_attr(conv_model(), 0, helper.make_attribute("strides", [1, 1, 1])),
         new=conv_model(4, 5, 3, seed=1), pattern=r"'strides' .* must be a list of 2 values")
    case("lstm_direction_unknown", old=_set_attr(lstm_model(), 0, helper.make_attribute("direction", b"\xffsideways")),
         new=lstm_model(4, 6, 3, seed=1), pattern=r"'direction' = .* must be one of bidirectional, forward, reverse")
    case("lstm_hidden_size_zero", old=_set_attr(lstm_model(), 0, helper.make_attribute("hidden_size", 0)),
         new=lstm_model(4, 6, 3, seed=1), pattern=r"'hidden_size' = 0 must be at least 1")
    m = _copy(old_m)
    m.graph.node.insert(0, helper.make_node("Transpose", ["obs"], ["obs_t"], name="/T", perm=[0, 0]))
    m.graph.node[1].input[0] = "obs_t"
    case("transpose_perm_not_a_permutation", old=m, pattern=r"'perm' = \[0, 0\] must be a permutation")


# --------------------------------------------------------------------------
# special models


def _copy_tensor(t):
    c = TensorProto()
    c.CopyFrom(t)
    return c


def _if_model() -> onnx.ModelProto:
    """The old model's first layer lives inside both branches of an If, with its own weights."""
    rng = np.random.default_rng(3)
    def branch(name):
        w = numpy_helper.from_array(rng.standard_normal((8, 2)).astype(np.float32), f"{name}.fc1.weight")
        b = numpy_helper.from_array(np.zeros(8, np.float32), f"{name}.fc1.bias")
        g = helper.make_graph([helper.make_node("Gemm", ["obs", w.name, b.name], [f"{name}_h"], transB=1)], name, [],
                              [helper.make_tensor_value_info(f"{name}_h", TensorProto.FLOAT, ["batch", 8])], [w, b])
        return g
    base = mlp(2, 8, 2)
    fc2 = [t for t in base.graph.initializer if t.name.startswith("fc2")]
    cond = numpy_helper.from_array(np.array(True), "cond")
    nodes = [helper.make_node("If", ["cond"], ["h"], then_branch=branch("then"), else_branch=branch("else")),
             helper.make_node("Relu", ["h"], ["hr"]),
             helper.make_node("Gemm", ["hr", "fc2.weight", "fc2.bias"], ["q"], name="/fc2/Gemm", transB=1)]
    g = helper.make_graph(nodes, "if", [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", 2])],
                          [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["batch", 2])], [cond] + fc2)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)])
    m.ir_version = 8
    return m


def _loop_model() -> onnx.ModelProto:
    """A Loop whose body reads a 2-D weight of the outer graph (tf2onnx's Keras GRU)."""
    base = mlp(2, 8, 2)
    trip = numpy_helper.from_array(np.array(1, np.int64), "trip")
    cond = numpy_helper.from_array(np.array(True), "cond")
    body = helper.make_graph(
        [helper.make_node("Gemm", ["obs", "fc1.weight", "fc1.bias"], ["h"], transB=1),
         helper.make_node("Identity", ["c_in"], ["c_out"])],
        "body",
        [helper.make_tensor_value_info("i", TensorProto.INT64, []), helper.make_tensor_value_info("c_in", TensorProto.BOOL, [])],
        [helper.make_tensor_value_info("c_out", TensorProto.BOOL, []),
         helper.make_tensor_value_info("h", TensorProto.FLOAT, ["batch", 8])])
    nodes = [helper.make_node("Loop", ["trip", "cond"], ["hs"], body=body),
             helper.make_node("Squeeze", ["hs", "zero"], ["hsum"]),
             helper.make_node("Relu", ["hsum"], ["hr"]),
             helper.make_node("Gemm", ["hr", "fc2.weight", "fc2.bias"], ["q"], name="/fc2/Gemm", transB=1)]
    zero = numpy_helper.from_array(np.array([0], np.int64), "zero")
    inits = [t for t in base.graph.initializer] + [trip, cond, zero]
    g = helper.make_graph(nodes, "loop", [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", 2])],
                          [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["batch", 2])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)])
    m.ir_version = 8
    return m


def _function_model() -> onnx.ModelProto:
    """The first layer is a call of a model-local function that gets the weights as inputs."""
    base = mlp(2, 8, 2)
    fn = helper.make_function("local.layers", "Dense", ["x", "w", "b"], ["y"],
                              [helper.make_node("Gemm", ["x", "w", "b"], ["y"], transB=1)],
                              [helper.make_opsetid("", OPSET)])
    m = _copy(base)
    m.graph.node[0].CopyFrom(helper.make_node("Dense", ["obs", "fc1.weight", "fc1.bias"], ["fc1_pre"], name="/fc1/Dense",
                                              domain="local.layers"))
    m.functions.append(fn)
    m.opset_import.append(helper.make_opsetid("local.layers", 1))
    return m


def _quant_model(op: str) -> onnx.ModelProto:
    """fc1 quantized: QLinearMatMul, MatMulInteger, QLinearConv, or a QDQ weight (DequantizeLinear -> MatMul)."""
    base = mlp(2, 8, 2, op="matmul")
    m = _copy(base)
    w8 = numpy_helper.from_array(np.random.default_rng(2).integers(-100, 100, (2, 8)).astype(np.int8), "fc1.weight_q")
    sc = numpy_helper.from_array(np.array(0.01, np.float32), "fc1.scale")
    zp = numpy_helper.from_array(np.array(0, np.int8), "fc1.zp")
    uzp = numpy_helper.from_array(np.array(0, np.uint8), "fc1.uzp")
    inits = [w8, sc, zp, uzp]
    nodes = list(m.graph.node)
    if op == "QLinearMatMul":
        pre = [helper.make_node("QuantizeLinear", ["obs", "fc1.scale", "fc1.uzp"], ["obs_q"]),
               helper.make_node("QLinearMatMul", ["obs_q", "fc1.scale", "fc1.uzp", "fc1.weight_q", "fc1.scale", "fc1.zp",
                                                  "fc1.scale", "fc1.uzp"], ["mm_q"], name="/fc1/QLinearMatMul"),
               helper.make_node("DequantizeLinear", ["mm_q", "fc1.scale", "fc1.uzp"], ["fc1_mm"])]
    elif op == "MatMulInteger":
        pre = [helper.make_node("QuantizeLinear", ["obs", "fc1.scale", "fc1.uzp"], ["obs_q"]),
               helper.make_node("MatMulInteger", ["obs_q", "fc1.weight_q", "fc1.uzp", "fc1.zp"], ["mm_i"], name="/fc1/MatMulInteger"),
               helper.make_node("Cast", ["mm_i"], ["fc1_mm"], to=TensorProto.FLOAT)]
    elif op == "QLinearConv":
        w4 = numpy_helper.from_array(np.ones((8, 2, 1, 1), np.int8), "fc1.weight_q")
        inits[0] = w4
        pre = [helper.make_node("Unsqueeze", ["obs", "axes23"], ["obs4"]),
               helper.make_node("QuantizeLinear", ["obs4", "fc1.scale", "fc1.uzp"], ["obs_q"]),
               helper.make_node("QLinearConv", ["obs_q", "fc1.scale", "fc1.uzp", "fc1.weight_q", "fc1.scale", "fc1.zp",
                                                "fc1.scale", "fc1.uzp"], ["c_q"], name="/fc1/QLinearConv"),
               helper.make_node("DequantizeLinear", ["c_q", "fc1.scale", "fc1.uzp"], ["c"]),
               helper.make_node("Squeeze", ["c", "axes23"], ["fc1_mm"])]
        inits.append(numpy_helper.from_array(np.array([2, 3], np.int64), "axes23"))
    else:  # QDQ
        pre = [helper.make_node("DequantizeLinear", ["fc1.weight_q", "fc1.scale", "fc1.zp"], ["fc1.weight_dq"]),
               helper.make_node("MatMul", ["obs", "fc1.weight_dq"], ["fc1_mm"], name="/fc1/MatMul")]
    del m.graph.node[:]
    m.graph.node.extend(pre + nodes[1:])
    keep = [t for t in m.graph.initializer if t.name != "fc1.weight"]
    del m.graph.initializer[:]
    m.graph.initializer.extend(keep + inits)
    return m


def _no_layer_model() -> onnx.ModelProto:
    """Relu and Softmax only: nothing trainable."""
    g = helper.make_graph([helper.make_node("Relu", ["obs"], ["r"]), helper.make_node("Softmax", ["r"], ["q"], axis=-1)], "plain",
                          [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", 2])],
                          [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["batch", 2])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)])
    m.ir_version = 8
    return m


# --------------------------------------------------------------------------
# running the command quickly: children forked from a clean server process


def _cli_child(argv, cwd, out_path, err_path) -> None:
    """In a child of the fork server: the console script's entry point with stdout/stderr in files."""
    code = 1
    try:
        for fd, path in ((1, out_path), (2, err_path)):
            f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            os.dup2(f, fd)
            os.close(f)
        sys.stdout = open(1, "w", closefd=False)
        sys.stderr = open(2, "w", closefd=False)
        sys.argv = ["onnx-surgery", *argv]
        if cwd:
            os.chdir(cwd)
        from onnx_surgery import cli
        try:
            code = cli.main(list(argv))
        except SystemExit as exc:   # argparse
            code = exc.code if isinstance(exc.code, int) else 2
    except BaseException:
        import traceback
        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code if isinstance(code, int) else 1)


_CTX = None


def _context():
    """A forkserver: a fresh interpreter that imports the package once and forks a child per run, so that
    each run is its own process (exit code, stdout, stderr, SIGKILL) without importing onnx again, and
    without inheriting the test process's threads (onnxruntime's)."""
    global _CTX
    if _CTX is None:
        import multiprocessing
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["onnx_surgery.cli", "onnx_surgery.api", "make_corpus"])
        _CTX = ctx
    return _CTX


def start_cli(argv, cwd=None, out_path=os.devnull, err_path=os.devnull):
    """Start `onnx-surgery ARGV` in a forked child; returns the multiprocessing Process (pid, kill, join)."""
    p = _context().Process(target=_cli_child, args=(list(argv), str(cwd) if cwd else None, str(out_path), str(err_path)))
    p.start()
    return p


def run_cli_forked(argv, cwd=None, timeout: float = 60):
    """`onnx-surgery ARGV` in a forked child: a subprocess.CompletedProcess (returncode, stdout, stderr)."""
    import subprocess
    import tempfile
    with tempfile.TemporaryDirectory(prefix="onnx-surgery-run-") as tmp:
        out, err = Path(tmp) / "stdout", Path(tmp) / "stderr"
        p = start_cli(argv, cwd, out, err)
        p.join(timeout)
        if p.is_alive():
            p.kill()
            p.join()
            raise subprocess.TimeoutExpired(["onnx-surgery", *argv], timeout)
        read = lambda f: f.read_text(errors="replace") if f.exists() else ""  # noqa: E731
        return subprocess.CompletedProcess(["onnx-surgery", *argv], p.exitcode, read(out), read(err))


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: make_corpus.py DEST", file=sys.stderr)
        return 2
    for c in build(argv[0]):
        print(f"{c.name:28s} exit {c.expect}  onnx-surgery {' '.join(c.argv())}")
    return 0



# --------------------------------------------------------------------------
# more valid pairs, for the fuzzer to start from (conv, recurrent, norm and embedding layers)


def _model(nodes, inputs, outputs, inits, opset=OPSET):
    g = helper.make_graph(nodes, "seed", inputs, outputs, inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)], producer_name="onnx-surgery-tests")
    m.ir_version = 8
    return m


def conv_model(channels: int = 3, filters: int = 4, n_out: int = 2, side: int = 6, seed: int = 0) -> onnx.ModelProto:
    """Conv 3x3 (same padding) -> Relu -> Flatten -> Gemm."""
    rng = np.random.default_rng(seed)
    w = numpy_helper.from_array(rng.standard_normal((filters, channels, 3, 3)).astype(np.float32) * 0.3, "conv1.weight")
    b = numpy_helper.from_array(rng.standard_normal(filters).astype(np.float32) * 0.1, "conv1.bias")
    fw = numpy_helper.from_array(rng.standard_normal((n_out, filters * side * side)).astype(np.float32) * 0.1, "fc.weight")
    fb = numpy_helper.from_array(np.zeros(n_out, np.float32), "fc.bias")
    nodes = [helper.make_node("Conv", ["img", "conv1.weight", "conv1.bias"], ["c"], name="/conv1/Conv", pads=[1, 1, 1, 1],
                              kernel_shape=[3, 3]),
             helper.make_node("Relu", ["c"], ["r"], name="/conv1/Relu"),
             helper.make_node("Flatten", ["r"], ["f"], name="/Flatten", axis=1),
             helper.make_node("Gemm", ["f", "fc.weight", "fc.bias"], ["q"], name="/fc/Gemm", transB=1)]
    return _model(nodes, [helper.make_tensor_value_info("img", TensorProto.FLOAT, ["batch", channels, side, side])],
                  [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["batch", n_out])], [w, b, fw, fb])


def lstm_model(n_in: int = 3, hidden: int = 4, n_out: int = 2, seed: int = 0) -> onnx.ModelProto:
    """LSTM (sequence first) -> last hidden state -> Gemm."""
    rng = np.random.default_rng(seed)
    W = numpy_helper.from_array(rng.standard_normal((1, 4 * hidden, n_in)).astype(np.float32) * 0.3, "lstm.weight_ih_l0")
    R = numpy_helper.from_array(rng.standard_normal((1, 4 * hidden, hidden)).astype(np.float32) * 0.3, "lstm.weight_hh_l0")
    B = numpy_helper.from_array(rng.standard_normal((1, 8 * hidden)).astype(np.float32) * 0.1, "lstm.bias")
    fw = numpy_helper.from_array(rng.standard_normal((n_out, hidden)).astype(np.float32), "fc.weight")
    fb = numpy_helper.from_array(np.zeros(n_out, np.float32), "fc.bias")
    axes = numpy_helper.from_array(np.array([0], np.int64), "axes0")
    nodes = [helper.make_node("LSTM", ["seq", "lstm.weight_ih_l0", "lstm.weight_hh_l0", "lstm.bias"], ["Y", "Y_h"],
                              name="/lstm/LSTM", hidden_size=hidden),
             helper.make_node("Squeeze", ["Y_h", "axes0"], ["h"], name="/Squeeze"),
             helper.make_node("Gemm", ["h", "fc.weight", "fc.bias"], ["q"], name="/fc/Gemm", transB=1)]
    return _model(nodes, [helper.make_tensor_value_info("seq", TensorProto.FLOAT, [5, "batch", n_in])],
                  [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["batch", n_out])], [W, R, B, fw, fb, axes])


def embed_model(vocab: int = 10, width: int = 4, n_out: int = 2, seed: int = 0) -> onnx.ModelProto:
    """Gather over an embedding table -> BatchNormalization -> Gemm."""
    rng = np.random.default_rng(seed)
    table = numpy_helper.from_array(rng.standard_normal((vocab, width)).astype(np.float32), "embed.weight")
    bn = [numpy_helper.from_array(v.astype(np.float32), f"bn.{k}") for k, v in
          (("weight", rng.random(width) + 0.5), ("bias", rng.standard_normal(width)), ("running_mean", rng.standard_normal(width)),
           ("running_var", rng.random(width) + 0.5))]
    fw = numpy_helper.from_array(rng.standard_normal((n_out, width)).astype(np.float32), "fc.weight")
    fb = numpy_helper.from_array(np.zeros(n_out, np.float32), "fc.bias")
    nodes = [helper.make_node("Gather", ["embed.weight", "tokens"], ["e"], name="/embed/Gather"),
             helper.make_node("BatchNormalization", ["e"] + [t.name for t in bn], ["n"], name="/bn/BatchNormalization"),
             helper.make_node("Gemm", ["n", "fc.weight", "fc.bias"], ["q"], name="/fc/Gemm", transB=1)]
    return _model(nodes, [helper.make_tensor_value_info("tokens", TensorProto.INT64, ["batch"])],
                  [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["batch", n_out])], [table, *bn, fw, fb])


def seed_pairs() -> dict[str, tuple[onnx.ModelProto, onnx.ModelProto]]:
    """Valid (old, new) pairs the fuzzer mutates."""
    ann_old = mlp(2, 8, 2, units={"obs": ["x", "v"], "q": ["left", "right"]}, layer_ids={"fc1": "enc", "fc2": "head"})
    ann_new = mlp(4, 8, 3, seed=1, units={"obs": ["x", "v", "a", "w"], "q": ["left", "right", "noop"]},
                  layer_ids={"fc1": "enc", "fc2": "head"})
    return {
        "gemm": example_pair("gemm"),
        "matmul": example_pair("matmul"),
        "float16": example_pair("gemm", TensorProto.FLOAT16),
        "annotated": (ann_old, ann_new),
        "deeper": (mlp(2, 8, 2), mlp(4, 8, 3, seed=1, layers=("fc1", "fc_mid", "fc2"))),
        "conv": (conv_model(3, 4, 2), conv_model(4, 5, 3, seed=1)),
        "lstm": (lstm_model(3, 4, 2), lstm_model(4, 6, 3, seed=1)),
        "embed": (embed_model(10, 4, 2), embed_model(12, 6, 3, seed=1)),
    }


if __name__ == "__main__":
    sys.exit(main())
