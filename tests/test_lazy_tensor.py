"""io.LazyTensor: every value a surgery leaves in Result.data is an array or a LazyTensor, and a
lazy one gives the same values whichever way it is asked (whole, kept, in chunks)."""
from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

import onnx_surgery
from onnx_surgery import apply as apply_mod
from onnx_surgery import io as sio
from onnx_surgery.io import LazyTensor


def mlp(sizes: list[int], seed: int) -> onnx.ModelProto:
    rng = np.random.default_rng(seed)
    nodes, inits, x = [], [], "obs"
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        inits.append(numpy_helper.from_array(rng.standard_normal((b, a)).astype(np.float32), f"fc{i}.weight"))
        inits.append(numpy_helper.from_array(rng.standard_normal(b).astype(np.float32), f"fc{i}.bias"))
        y = "q" if i == len(sizes) - 2 else f"h{i}"
        nodes.append(helper.make_node("Gemm", [x, f"fc{i}.weight", f"fc{i}.bias"], [y], name=f"/fc{i}/Gemm", transB=1))
        if y != "q":
            nodes.append(helper.make_node("Relu", [y], [f"a{i}"], name=f"/fc{i}/Relu"))
            x = f"a{i}"
    g = helper.make_graph(nodes, "mlp", [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["b", sizes[0]])],
                          [helper.make_tensor_value_info("q", TensorProto.FLOAT, ["b", sizes[-1]])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_operatorsetid("", 17)])
    m.ir_version = 8
    return m


def save_external(model: onnx.ModelProto, path: Path) -> Path:
    path.parent.mkdir(parents=True)
    onnx.save_model(model, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                    location=path.name + ".data", size_threshold=0)
    return path


def test_result_values_are_arrays_or_lazy_tensors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sio, "MAP_MIN_BYTES", 512)      # map every weight of these small models
    monkeypatch.setattr(apply_mod, "LAZY_BYTES", 1024)  # and remap the large ones when written
    old = save_external(mlp([4, 64, 64, 3], 1), tmp_path / "o" / "old.onnx")
    new = save_external(mlp([6, 64, 64, 3], 2), tmp_path / "n" / "new.onnx")
    r = onnx_surgery.surgery(str(old), str(new), verify=False)
    lazy = {k: v for k, v in r.data.items() if isinstance(v, LazyTensor)}
    assert all(isinstance(v, np.ndarray) for k, v in r.data.items() if k not in lazy)
    assert not isinstance(np.zeros(3), LazyTensor)
    kinds = {type(v).__name__ for v in lazy.values()}
    assert kinds == {"RemappedTensor", "UnchangedTensor"}, kinds     # remapped when written; untouched, read when written
    for name, v in lazy.items():
        whole = v.array()
        assert np.asarray(v).tobytes() == whole.tobytes(), name
        assert b"".join(c.tobytes() for c in v.iter_chunks(256)) == whole.tobytes(), name
        assert v.nbytes == whole.nbytes, name
        assert v.keep().tobytes() == whole.tobytes(), name
        v.drop()
        where = v.file_range()
        assert where is None or where[2] == whole.nbytes, name
