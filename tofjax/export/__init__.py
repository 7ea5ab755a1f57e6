"""Exported ToFormer artifacts: StableHLO (jax.export), ONNX and IREE, and `load` to run them.

Every artifact is one file holding the whole network with its weights as constants, and
`PATH.json` beside it (see `read_metadata`). Same interface in all three formats:

  inputs   rgb           (B, H, W, 3) float32, colour in [0, 1]
           sparse_depth  (B, H, W, 1) float32, metres, 0 = missing
           points        (B, N, 8)    float32, [v-240, u-320, x, y, z, r, g, b] (docs/CONTRACTS.md)
           point_mask    (B, N)       bool, True = real point
  output   pred          (B, H, W, 1) float32, metres

StableHLO artifacts (`jax.export` serialization, lowered for cpu, cuda and tpu) keep B, and by
default H and W (as 16 x h, 16 x w), symbolic; ONNX and IREE artifacts have the shapes they
were exported with. `load(PATH)` runs any of them; a StableHLO file needs jax alone (no tofjax
model code is imported), ONNX needs onnxruntime and IREE iree-base-runtime (`EXTRAS`).

Building artifacts is `tofjax.export.build` (and the `tofjax export` command).
"""

from __future__ import annotations

import importlib
import json
import os
from typing import Callable

import numpy as np

from tofjax.errors import InputError, MissingExtraError, MissingFileError

INPUT_NAMES = ("rgb", "sparse_depth", "points", "point_mask")
INPUT_DTYPES = {"rgb": np.float32, "sparse_depth": np.float32, "points": np.float32, "point_mask": np.bool_}
OUTPUT_NAME = "pred"
FORMATS = ("stablehlo", "onnx", "iree")

# jax2onnx declares orbax-checkpoint<0.11.37 but never imports orbax; installing it without its
# declared dependencies keeps tofjax's orbax-checkpoint 0.12 (README, "Export").
JAX2ONNX_VERSION = "0.17.1"
PIP_ONNX = f"pip install -e '.[onnx]' && pip install --no-deps jax2onnx=={JAX2ONNX_VERSION}"
PIP_IREE = "pip install -e '.[iree]'"
# (module to import, what needs it, pip command) per optional part.
EXTRAS = {
    "flatbuffers": ("flatbuffers", "StableHLO serialization", "pip install flatbuffers"),
    "jax2onnx": ("jax2onnx", "ONNX export", PIP_ONNX),
    "onnx": ("onnx", "ONNX export", PIP_ONNX),
    "onnxruntime": ("onnxruntime", "running ONNX files", PIP_ONNX),
    "iree.compiler": ("iree.compiler", "IREE export", PIP_IREE),
    "iree.runtime": ("iree.runtime", "running IREE files", PIP_IREE),
}


def require(name: str):
    """Import the optional module `name` (a key of EXTRAS) or raise ImportError naming the pip
    command that installs it."""
    module, purpose, pip = EXTRAS[name]
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtraError(f"{purpose} needs {module}, which is not installed: {pip}") from None


def metadata_path(path: str) -> str:
    """The JSON written beside an artifact: PATH.json."""
    return path + ".json"


def read_metadata(path: str) -> dict:
    """The JSON beside artifact `path`: format, input/output shapes, source checkpoint, tofjax
    version, and per format its details (ONNX: opset and op types; IREE: backend and CPU)."""
    meta = metadata_path(path)
    if not os.path.isfile(meta):
        raise MissingFileError(f"{meta}: no such file (every exported artifact has its JSON beside it)")
    try:
        with open(meta) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(f"{meta}: not valid JSON ({e})") from None


class ExportedModel:
    """A loaded artifact: `model(rgb, sparse_depth, points, point_mask) -> pred` (numpy arrays in
    and out, shapes as in the module docstring). `metadata` is the artifact's JSON."""

    def __init__(self, path: str, metadata: dict, run: Callable[[list[np.ndarray]], np.ndarray]):
        self.path, self.metadata, self._run = path, metadata, run

    @property
    def format(self) -> str:
        return self.metadata["format"]

    def __call__(self, rgb, sparse_depth, points, point_mask) -> np.ndarray:
        given = dict(zip(INPUT_NAMES, (rgb, sparse_depth, points, point_mask)))
        args = [np.ascontiguousarray(np.asarray(given[k]), dtype=INPUT_DTYPES[k]) for k in INPUT_NAMES]
        return np.asarray(self._run(args))

    def __repr__(self) -> str:
        return f"ExportedModel({self.path!r}, format={self.format!r})"


def load(path: str) -> ExportedModel:
    """Open an artifact written by `tofjax export` (the format is read from PATH.json)."""
    if not os.path.isfile(path):
        raise MissingFileError(f"{path}: no such exported artifact")
    metadata = read_metadata(path)
    fmt = metadata.get("format")
    if fmt not in FORMATS:
        raise InputError(f"{metadata_path(path)}: unknown format {fmt!r} (expected one of {', '.join(FORMATS)})")
    run = {"stablehlo": _stablehlo_runner, "onnx": _onnx_runner, "iree": _iree_runner}[fmt](path)
    return ExportedModel(path, metadata, run)


def _stablehlo_runner(path: str):
    import jax
    from jax import export

    require("flatbuffers")
    with open(path, "rb") as f:
        try:
            exported = export.deserialize(bytearray(f.read()))
        except Exception as e:  # flatbuffers raise a variety of types on a damaged file
            raise InputError(f"{path}: not a jax.export artifact ({type(e).__name__})") from None
    call = jax.jit(exported.call)  # one compile per input shape, cached
    return lambda args: call(*args)


def _onnx_runner(path: str):
    ort = require("onnxruntime")
    options = ort.SessionOptions()
    options.log_severity_level = 3  # ORT's notes about unused initializers are noise here
    session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
    return lambda args: session.run([OUTPUT_NAME], dict(zip(INPUT_NAMES, args)))[0]


def _iree_runner(path: str):
    rt = require("iree.runtime")
    context = rt.SystemContext(config=rt.Config("local-task"))
    module = rt.VmModule.mmap(context.instance, path)
    context.add_vm_module(module)
    main = context.modules[module.name]["main"]
    return lambda args: main(*args)  # a DeviceArray; ExportedModel turns it into numpy
