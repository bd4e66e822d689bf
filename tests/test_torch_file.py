"""anymate_data.export.torch_file against the installed torch: what it writes, torch.load reads back
exactly (with and without weights_only, memory-mapped too), and it never imports torch itself."""

from __future__ import annotations

import subprocess
import sys
import zipfile

import numpy as np
import pytest

from anymate_data.export import torch_file

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch


def _records():
    rng = np.random.default_rng(3)
    return [
        {
            "name": "first",
            "pc": rng.normal(size=(8192, 6)).astype(np.float32),
            "vox": np.argwhere(rng.random((6, 7, 8)) < 0.3).astype(np.int8),  # argwhere: not C-contiguous
            "half": rng.random((5, 4)).astype(np.float16),
            "wide": rng.integers(-2**40, 2**40, size=(3, 2, 2)),
            "small": np.array([1, -3], dtype=np.int16),
            "int32": np.arange(6, dtype=np.int32).reshape(2, 3)[:, ::2],  # a strided view
            "bytes": np.array([0, 255], dtype=np.uint8),
            "mask": np.array([True, False, True]),
            "double": np.array([[np.pi]]),
            "empty": np.zeros((0, 3), dtype=np.float32),
            "count": 7,
            "ratio": 0.25,
            "flag": False,
            "nothing": None,
            "pair": (1, "a"),
            "list": [np.ones(2, dtype=np.float32), "b"],
        },
        {"name": "second", "pc": np.zeros((2, 6), dtype=np.float32), "count": 0},
    ]


def _equal(loaded, expected) -> bool:
    if isinstance(expected, np.ndarray):
        return (isinstance(loaded, torch.Tensor) and loaded.dtype == torch.from_numpy(expected).dtype
                and tuple(loaded.shape) == expected.shape and loaded.is_contiguous()
                and np.array_equal(loaded.numpy(), expected))
    if isinstance(expected, dict):
        return isinstance(loaded, dict) and loaded.keys() == expected.keys() and all(
            _equal(loaded[k], v) for k, v in expected.items())
    if isinstance(expected, (list, tuple)):
        return type(loaded) is type(expected) and len(loaded) == len(expected) and all(
            _equal(a, b) for a, b in zip(loaded, expected))
    return type(loaded) is type(expected) and loaded == expected


@pytest.mark.parametrize("weights_only", [True, False])
def test_torch_loads_what_it_wrote(tmp_path, weights_only):
    records = _records()
    path = tmp_path / "records.pt"
    torch_file.save(records, path)
    assert _equal(torch.load(path, weights_only=weights_only), records)
    assert _equal(torch.load(path, weights_only=True, mmap=True), records)


def test_same_content_as_torch_save(tmp_path):
    """Entry for entry the archive holds what torch.save writes for the same tensors (our storages are
    C-contiguous copies, so only a non-contiguous array's bytes may be laid out differently)."""
    records = [{k: v for k, v in _records()[0].items() if k not in ("vox", "int32", "list")}]
    ours, theirs = tmp_path / "ours.pt", tmp_path / "theirs.pt"
    torch_file.save(records, ours)
    as_tensors = [{k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in r.items()} for r in records]
    torch.save(as_tensors, theirs)

    def entries(path):
        with zipfile.ZipFile(path) as archive:
            return {name.split("/", 1)[1]: archive.read(name) for name in archive.namelist()}

    a, b = entries(ours), entries(theirs)
    b.pop(".data/serialization_id", None)  # torch's own bookkeeping; its loader does not need it
    assert a.keys() == b.keys()
    assert all(a[name] == b[name] for name in a if name != "data.pkl")
    assert _equal(torch.load(ours), records) and _equal(torch.load(theirs), records)


def test_entries_are_aligned(tmp_path):
    path = tmp_path / "a.pt"
    torch_file.save(_records(), path)
    with zipfile.ZipFile(path) as archive, open(path, "rb") as raw:
        for info in archive.infolist():
            raw.seek(info.header_offset + 26)
            name_length, extra_length = np.frombuffer(raw.read(4), dtype="<u2")
            start = info.header_offset + 30 + int(name_length) + int(extra_length)
            assert start % torch_file.ALIGNMENT == 0, info.filename
            raw.seek(start)
            assert raw.read(info.file_size) == archive.read(info.filename)


def test_zip64_entries_stay_aligned(tmp_path, monkeypatch):
    """Entries past zipfile's zip64 limit get a zip64 header field; data still starts aligned and torch
    reads it (the limit is lowered here so that small arrays cross it)."""
    monkeypatch.setattr(zipfile, "ZIP64_LIMIT", 1000)
    records = _records()
    path = tmp_path / "big.pt"
    torch_file.save(records, path)
    with zipfile.ZipFile(path) as archive:
        assert any(info.file_size > 1000 for info in archive.infolist())
    assert _equal(torch.load(path, weights_only=True, mmap=True), records)


def test_writing_does_not_import_torch(tmp_path):
    code = ("import sys, numpy as np; from anymate_data.export import torch_file; "
            f"torch_file.save([{{'a': np.ones(3, np.float32)}}], {str(tmp_path / 'x.pt')!r}); "
            "assert 'torch' not in sys.modules, 'torch was imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
    assert _equal(torch.load(tmp_path / "x.pt"), [{"a": np.ones(3, np.float32)}])


def test_unsupported_dtype_is_refused(tmp_path):
    with pytest.raises(TypeError, match="complex"):
        torch_file.save([np.zeros(2, dtype=np.complex64)], tmp_path / "c.pt")
