"""Files that `torch.load` reads as lists of dicts of tensors, written without importing torch.

The official Anymate loader opens `torch.save`d files. Importing torch costs seconds of CPU (more than
building the demo's records) only to serialize arrays we already hold, so this module writes the same
format itself; `tests/test_torch_file.py` checks it against the installed torch, loading and saving.

The format (torch's zip serialization, the one `torch.save` has written by default since torch 1.6):
an uncompressed zip archive whose entries all sit in one top folder (any name: the loader takes it from
the first entry):

* ``data.pkl``: a pickle (protocol 2) of the object, in which every tensor is the call
  ``torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks)`` and every
  storage a persistent id ``("storage", torch.<Type>Storage, key, "cpu", numel)``; its bytes are the
  entry ``data/<key>``, raw, in the machine's byte order;
* ``.format_version`` ("1": storages numbered in order), ``.storage_alignment`` ("64"),
  ``byteorder`` ("little"), ``version`` ("3"): what the loader checks;
* each entry's data starts at a multiple of 64 bytes in the file (the zip header's extra field pads
  it), which lets torch memory-map the storages.
"""

from __future__ import annotations

import collections
import io
import os
import pickle
import struct
import sys
import zipfile
from pathlib import Path

import numpy as np

#: numpy dtype -> the name of torch's typed storage of that element type.
STORAGE_TYPES = {
    np.dtype(np.float64): "DoubleStorage",
    np.dtype(np.float32): "FloatStorage",
    np.dtype(np.float16): "HalfStorage",
    np.dtype(np.int64): "LongStorage",
    np.dtype(np.int32): "IntStorage",
    np.dtype(np.int16): "ShortStorage",
    np.dtype(np.int8): "CharStorage",
    np.dtype(np.uint8): "ByteStorage",
    np.dtype(np.bool_): "BoolStorage",
}
ALIGNMENT = 64
FORMAT_VERSION = "1"
ARCHIVE_VERSION = "3\n"
#: The zip header's extra-field id that torch uses for the alignment padding.
PADDING_FIELD = b"FB"


class _Global:
    """A module attribute that the pickle names (``GLOBAL module name``) without importing it."""

    def __init__(self, module: str, name: str):
        self.module, self.name = module, name

    def __call__(self, *args):  # the pickler requires a REDUCE's function to be callable
        raise TypeError(f"{self.module}.{self.name} is only named here, never called")


_REBUILD_TENSOR = _Global("torch._utils", "_rebuild_tensor_v2")
_STORAGE_GLOBALS = {dtype: _Global("torch", name) for dtype, name in STORAGE_TYPES.items()}


class _Storage:
    def __init__(self, key: str, array: np.ndarray):
        self.key, self.array = key, array


class _Tensor:
    """A C-contiguous array, pickled as torch pickles a tensor over a storage of its own."""

    def __init__(self, storage: _Storage):
        self.storage = storage

    def __reduce__(self):
        array = self.storage.array
        stride = tuple(s // array.itemsize for s in array.strides) if array.size else _contiguous(array.shape)
        return _REBUILD_TENSOR, (self.storage, 0, array.shape, stride, False, collections.OrderedDict())


def _contiguous(shape: tuple[int, ...]) -> tuple[int, ...]:
    stride, step = [], 1
    for n in reversed(shape):
        stride.append(step)
        step *= max(n, 1)
    return tuple(reversed(stride))


class _Pickler(pickle._Pickler):
    """The pure-Python pickler (its dispatch table is open), writing `_Global`s as GLOBAL opcodes and
    `_Storage`s as persistent ids."""

    dispatch = dict(pickle._Pickler.dispatch)

    def save_named_global(self, obj: _Global) -> None:
        self.write(pickle.GLOBAL + f"{obj.module}\n{obj.name}\n".encode("utf-8"))
        self.memoize(obj)

    dispatch[_Global] = save_named_global

    def persistent_id(self, obj):
        if isinstance(obj, _Storage):
            return ("storage", _STORAGE_GLOBALS[obj.array.dtype], obj.key, "cpu", int(obj.array.size))
        return None


def _with_tensors(value, storages: list[_Storage]):
    """`value` with each numpy array replaced by a `_Tensor` over a new storage (appended to `storages`)."""
    if isinstance(value, np.ndarray):
        if value.dtype not in STORAGE_TYPES:
            raise TypeError(f"no torch storage holds {value.dtype}")
        storage = _Storage(str(len(storages)), np.ascontiguousarray(value))
        storages.append(storage)
        return _Tensor(storage)
    if isinstance(value, dict):
        # Keys are interned: equal keys are one object, which the pickle writes once and refers back to.
        return {sys.intern(k) if isinstance(k, str) else k: _with_tensors(v, storages) for k, v in value.items()}
    if isinstance(value, list):
        return [_with_tensors(v, storages) for v in value]
    if isinstance(value, tuple):
        return tuple(_with_tensors(v, storages) for v in value)
    return value


def save(obj, path: Path) -> None:
    """Write `obj` (lists, tuples, dicts, str, int, float, bool, None and numpy arrays, which become
    tensors) to `path` as `torch.save(obj, path)` would, for `torch.load` to read."""
    if sys.byteorder != "little":
        raise RuntimeError("torch files are written little-endian here")
    storages: list[_Storage] = []
    tree = _with_tensors(obj, storages)
    buffer = io.BytesIO()
    _Pickler(buffer, protocol=2).dump(tree)
    folder = Path(path).stem or "archive"
    records = [("data.pkl", buffer.getvalue()), (".format_version", FORMAT_VERSION.encode()),
               (".storage_alignment", str(ALIGNMENT).encode()), ("byteorder", b"little")]
    records += [(f"data/{s.key}", memoryview(s.array.reshape(-1)).cast("B")) for s in storages]
    records.append(("version", ARCHIVE_VERSION.encode()))
    with open(path, "wb") as stream, zipfile.ZipFile(stream, "w", zipfile.ZIP_STORED) as archive:
        for name, data in records:
            info = zipfile.ZipInfo(f"{folder}/{name}", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_STORED
            info.extra = _padding(stream.tell(), len(info.filename.encode("utf-8")), len(data))
            archive.writestr(info, data)


def _padding(offset: int, name_length: int, size: int) -> bytes:
    """The extra field that makes an entry's data, after its local header at `offset`, start at a
    multiple of ALIGNMENT (zipfile adds a 20-byte zip64 field of its own to large entries)."""
    zip64 = 20 if size * 1.05 > zipfile.ZIP64_LIMIT else 0
    header = offset + 30 + name_length + zip64 + 4  # 30: the fixed header; 4: our field's id and length
    pad = -header % ALIGNMENT
    return PADDING_FIELD + struct.pack("<H", pad) + b"\0" * pad


def save_atomic(obj, path: Path) -> str:
    """`save` into a temporary file next to `path`, then renamed onto it."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.tmp")
    save(obj, temporary)
    os.replace(temporary, path)
    return str(path)
