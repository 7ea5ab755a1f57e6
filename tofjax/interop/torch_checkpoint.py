"""Read a torch checkpoint (`.pt`/`.pth`) as data, never as code, and without torch.

A torch checkpoint is a pickle, and unpickling calls whatever the file names: a `.pt` passed
around between labs can run any command on the machine that loads it with
`torch.load(weights_only=False)`. This reader unpickles with an allowlist of the callables that
the reference's checkpoints hold (`{'net', 'args'}`, and with `save_full` also `'optimizer'`,
`'scheduler'` and `'amp'`):

- tensors: torch's own rebuild functions, whose storages come from the archive's `data/` entries
  and are turned into numpy arrays here (bounds-checked views, then copied);
- the training script's `args`: `argparse.Namespace`;
- containers and scalars that pickle names by module: `collections.OrderedDict` and `Counter`
  (MultiStepLR's milestones), `set`, `frozenset`, `complex`, numpy scalars, dtypes and arrays.

Anything else is refused in one line naming the file and the type. Tensors come back as numpy
arrays (bfloat16 as ml_dtypes.bfloat16); the rest as the plain Python objects they were.

The zip format of torch >= 1.6 is read directly. The legacy format (torch.save with
`_use_new_zipfile_serialization=False`, or files from torch < 1.6) is read with
`torch.load(weights_only=True)` under the same allowlist when torch is installed.
"""

from __future__ import annotations

import argparse
import collections
import io
import pickle
import zipfile

import numpy as np

from tofjax.errors import InputError, MissingExtraError


def _bfloat16():
    import ml_dtypes  # a jax dependency

    return np.dtype(ml_dtypes.bfloat16)


# torch's storage classes (how torch.save names a tensor's element type) -> numpy dtype.
_STORAGE_DTYPES = {
    "DoubleStorage": np.float64, "FloatStorage": np.float32, "HalfStorage": np.float16,
    "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16, "CharStorage": np.int8,
    "ByteStorage": np.uint8, "BoolStorage": np.bool_, "BFloat16Storage": "bfloat16",
    "ComplexDoubleStorage": np.complex128, "ComplexFloatStorage": np.complex64,
}


class _StorageType:
    """Stands for torch.<X>Storage in the pickle: only its element type is used."""

    def __init__(self, name: str):
        dtype = _STORAGE_DTYPES[name]
        self.dtype = _bfloat16() if dtype == "bfloat16" else np.dtype(dtype)


def _rebuild_tensor(storage, storage_offset, size, stride, *_ignored):
    """torch._utils._rebuild_tensor_v2 as numpy: a strided view into the storage, copied."""
    size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
    if len(size) != len(stride) or any(s < 0 for s in size + stride) or storage_offset < 0:
        raise _Refused("a tensor with a malformed size or stride")
    if 0 in size:
        return np.zeros(size, storage.dtype)
    last = int(storage_offset) + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= storage.size:
        raise _Refused(f"a tensor reaching element {last} of a storage of {storage.size}")
    item = storage.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(storage[int(storage_offset):], shape=size,
                                           strides=tuple(s * item for s in stride), writeable=False)
    return np.array(view)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, *_state):
    return data


def _numpy_reconstruct():
    try:
        from numpy._core import multiarray  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core import multiarray
    return multiarray


_ALLOWED = {
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("collections", "Counter"): collections.Counter,
    ("argparse", "Namespace"): argparse.Namespace,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("__builtin__", "set"): set,
    ("__builtin__", "frozenset"): frozenset,
}
_NUMPY = {"_reconstruct", "scalar"}  # numpy.{core,_core}.multiarray
_NUMPY_MODULES = ("numpy.core.multiarray", "numpy._core.multiarray")


class _Refused(Exception):
    """Something the file asks for that this reader does not do (the message says what)."""


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, storages):
        super().__init__(file, encoding="utf-8")
        self._storages = storages

    def find_class(self, module: str, name: str):
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if module in _NUMPY_MODULES and name in _NUMPY:
            return getattr(_numpy_reconstruct(), name)
        if module == "numpy" and name in ("ndarray", "dtype"):
            return getattr(np, name)
        raise _Refused(f"it names {module}.{name}, which a checkpoint of tensors and plain data does not need")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
            raise _Refused(f"an unknown persistent id {str(pid)[:60]!r}")
        storage_type, key = pid[1], str(pid[2])
        if not isinstance(storage_type, _StorageType):
            raise _Refused("a storage of an unknown type")
        return self._storages(key, storage_type.dtype)


def _archive_prefix(names: list[str]) -> str:
    pickles = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
    if not pickles:
        if any(n.endswith("/constants.pkl") for n in names):
            raise _Refused("a TorchScript archive (torch.jit.save), not a checkpoint; save the state dict")
        raise _Refused("a zip archive without the data.pkl of torch.save")
    return pickles[0][: -len("data.pkl")]


def load(path: str):
    """The object torch.save wrote to `path`, tensors as numpy arrays; see the module docstring.

    Raises InputError (one line, naming `path`) for anything that is not data, or is corrupt.
    """
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
        if magic.startswith(b"PK"):  # torch >= 1.6's zip (a truncated one fails in zipfile)
            return _load_zip(path)
        return _load_legacy(path)
    except _Refused as exc:
        raise InputError(f"{path}: refused: {exc} (tofjax reads only tensors and plain data from "
                         "torch checkpoints)") from None
    except (pickle.UnpicklingError, zipfile.BadZipFile, EOFError, KeyError, ValueError, TypeError,
            AttributeError, IndexError, OSError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise InputError(f"{path}: not a readable torch checkpoint (truncated or corrupt? "
                         f"{type(exc).__name__}: {msg[:160]})") from None


def _load_zip(path: str):
    with zipfile.ZipFile(path) as archive:
        prefix = _archive_prefix(archive.namelist())
        names = set(archive.namelist())
        order = "little"
        if f"{prefix}byteorder" in names:
            order = archive.read(f"{prefix}byteorder").decode("ascii", "replace").strip()
            if order not in ("little", "big"):
                raise _Refused(f"byte order {order[:20]!r}")
        loaded: dict[str, np.ndarray] = {}

        def storage(key: str, dtype: np.dtype) -> np.ndarray:
            entry = f"{prefix}data/{key}"
            if entry not in names:
                raise _Refused(f"a storage {key!r} that the archive does not hold")
            if key not in loaded:
                raw = archive.read(entry)
                dt = dtype.newbyteorder("<" if order == "little" else ">") if dtype.itemsize > 1 else dtype
                if len(raw) % dt.itemsize:
                    raise _Refused(f"storage {key!r} of {len(raw)} bytes for {dtype} elements")
                loaded[key] = np.frombuffer(raw, dt).astype(dtype, copy=False)
            return loaded[key]

        return _Unpickler(io.BytesIO(archive.read(f"{prefix}data.pkl")), storage).load()


def _load_legacy(path: str):
    try:
        import torch
    except ImportError:
        raise MissingExtraError(f"{path}: a torch checkpoint in the legacy (pre-1.6, non-zip) format, which only "
                                "torch reads (pip install 'tofjax[torch]'); or re-save it with a current torch, "
                                "or export the state dict to .npz") from None
    try:
        with torch.serialization.safe_globals([argparse.Namespace, collections.OrderedDict, collections.Counter]):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:  # weights_only's refusals
        lines = str(exc).strip().splitlines()
        refused = next((line for line in lines if "GLOBAL" in line or "Unsupported" in line), lines[0] if lines else "")
        raise _Refused(f"torch's weights_only loader: {refused.strip()[:200]}") from None
    except Exception as exc:  # torch's reader raises RuntimeError for a bad file
        raise ValueError(str(exc)) from None
    return _to_numpy(obj)


def _to_numpy(obj):
    """torch tensors anywhere in `obj` -> numpy (torch.load's result, legacy files only)."""
    if hasattr(obj, "detach") and hasattr(obj, "numpy"):
        t = obj.detach().cpu()
        if str(t.dtype) == "torch.bfloat16":
            return t.float().numpy().astype(_bfloat16())
        return t.numpy()
    if isinstance(obj, dict):
        return type(obj)((k, _to_numpy(v)) for k, v in obj.items()) if not isinstance(obj, collections.Counter) else obj
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_numpy(v) for v in obj)
    if isinstance(obj, argparse.Namespace):
        return argparse.Namespace(**{k: _to_numpy(v) for k, v in vars(obj).items()})
    return obj
