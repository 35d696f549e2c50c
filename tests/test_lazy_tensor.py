"""io.LazyTensor: every value a surgery leaves in Result.data is an array or a LazyTensor, and a
lazy one gives the same values whichever way it is asked (whole, kept, in chunks)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_external_data import mlp, save_external  # the same small MLP, saved with external data

import onnx_surgery
from onnx_surgery import apply as apply_mod
from onnx_surgery import io as sio
from onnx_surgery.io import LazyTensor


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
