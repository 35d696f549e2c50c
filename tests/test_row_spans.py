"""Remapped tensors whose rows (or the start of each row) are an old tensor's rows as they lie in its
file are written by copying those bytes inside the kernel (remapped.RemappedTensor.pieces, io.FileSpan):
the output is the same, byte for byte, as when every slab is computed, NaN/Inf in the copied rows are
still counted, and where the kernel cannot copy, the spans are read and written from user space."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from onnx import numpy_helper
from test_external_data import arrays, mlp, save_external  # the same small MLP, saved with external data

import onnx_surgery
from onnx_surgery import apply as apply_mod
from onnx_surgery import io as sio
from onnx_surgery import remapped
from onnx_surgery.io import streaming


PIECES = remapped.RemappedTensor.pieces  # before any test wraps it


@pytest.fixture(autouse=True)
def lazy_small(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sio, "MAP_MIN_BYTES", 512)  # every weight mapped from its file
    monkeypatch.setattr(apply_mod, "LAZY_BYTES", 1024)  # the remapped ones computed when written
    monkeypatch.setattr(sio, "CHUNK_BYTES", 4096)  # in slabs of a few rows


@pytest.fixture
def pair(tmp_path: Path) -> tuple[Path, Path]:
    # fc1 [64,64] -> [80,64]: whole old rows, then new ones; fc2 [8,64] -> [8,80]: rows that start
    # old and end new; one NaN and one Inf in rows that are copied whole
    old_m = mlp([4, 64, 64, 8], 1)
    w = next(t for t in old_m.graph.initializer if t.name == "fc1.weight")
    a = numpy_helper.to_array(w).copy()
    a[5, 7], a[40, 0] = np.nan, np.inf
    w.CopyFrom(numpy_helper.from_array(a, w.name))
    old = save_external(old_m, tmp_path / "o" / "old.onnx")
    new = save_external(mlp([4, 64, 80, 8], 2), tmp_path / "n" / "new.onnx")
    return old, new


def _save(pair, out: Path, monkeypatch: pytest.MonkeyPatch, min_span: int) -> tuple[dict, list, list]:
    monkeypatch.setattr(remapped, "MIN_SPAN_BYTES", min_span)
    spans: list = []
    real = PIECES

    def pieces(self, limit):
        for piece in real(self, limit):
            if isinstance(piece, sio.FileSpan):
                spans.append(piece.length)
            yield piece

    monkeypatch.setattr(remapped.RemappedTensor, "pieces", pieces)
    r = onnx_surgery.surgery(str(pair[0]), str(pair[1]), verify=False)
    return arrays(r.save(out)), spans, r.notes


def test_spans_write_the_same_bytes_as_computed_slabs(pair, tmp_path, monkeypatch):
    computed, none, notes_c = _save(pair, tmp_path / "c.onnx", monkeypatch, 1 << 60)
    spanned, spans, notes_s = _save(pair, tmp_path / "s.onnx", monkeypatch, 64)
    assert not none  # with spans off, no remapped tensor is copied in the kernel
    assert computed.keys() == spanned.keys()
    for k in computed:
        assert computed[k].tobytes() == spanned[k].tobytes(), k
    # fc1's 64 old rows in one span (256 B each); fc2's 8 rows each start with 64 old values (256 B)
    assert sorted(spans) == [256] * 8 + [64 * 256], spans
    assert any("'fc1.weight' holds 2 NaN or Inf" in n for n in notes_s), notes_s
    assert [n for n in notes_s if "NaN" in n] == [n for n in notes_c if "NaN" in n]
    got = spanned["fc1.weight"]
    assert np.isnan(got[5, 7]) and got[40, 0] == np.inf


def test_spans_fall_back_to_reads_where_the_kernel_cannot_copy(pair, tmp_path, monkeypatch):
    computed, _, _ = _save(pair, tmp_path / "c.onnx", monkeypatch, 1 << 60)
    monkeypatch.setattr(remapped, "MIN_SPAN_BYTES", 64)
    read: list = []
    real_read = streaming.Copier.read_span
    monkeypatch.setattr(streaming.Copier, "copy_span", lambda self, fh, span, wb, p: False)
    monkeypatch.setattr(streaming.Copier, "read_span", lambda self, span: read.append(span) or real_read(self, span))
    r = onnx_surgery.surgery(str(pair[0]), str(pair[1]), verify=False)
    spanned = arrays(r.save(tmp_path / "f.onnx"))
    assert read  # the spans went through preadv
    for k in computed:
        assert computed[k].tobytes() == spanned[k].tobytes(), k


def test_pieces_join_to_the_whole_tensor(pair, monkeypatch):
    monkeypatch.setattr(remapped, "MIN_SPAN_BYTES", 64)
    r = onnx_surgery.surgery(str(pair[0]), str(pair[1]), verify=False)
    lazy = {k: v for k, v in r.data.items() if isinstance(v, remapped.RemappedTensor)}
    assert {"fc1.weight", "fc2.weight"} <= lazy.keys(), lazy.keys()
    for name, v in lazy.items():
        parts = []
        for piece in v.pieces(4096):
            if isinstance(piece, sio.FileSpan):
                with open(piece.path, "rb") as fh:
                    fh.seek(piece.offset)
                    parts.append(fh.read(piece.length))
            else:
                parts.append(piece.tobytes())
        assert b"".join(parts) == v.array().tobytes(), name
