"""The import graph of the package: every import (function-level ones included) goes to a module
of the same or a lower layer, and no chain of imports comes back to where it started."""

from __future__ import annotations

import ast
import os

import pytest

PACKAGE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tofjax")

# Lowest first. A module belongs to the layer that names it, else to the first layer with a prefix
# of its name.
LAYERS = [
    # 0: building blocks without a model or a dataset
    ("tofjax.errors", "tofjax.cpu_flags", "tofjax.logging_utils", "tofjax.parallel", "tofjax.ops"),
    # 1: the network, the data it reads, and what scores it: loss, metrics, classical fills
    ("tofjax.models", "tofjax.data", "tofjax.training.losses", "tofjax.training.preemption",
     "tofjax.evaluation.metrics", "tofjax.evaluation.baselines"),
    # 2: what is built on the data and the network's variables
    ("tofjax.groundtruth", "tofjax.training.checkpointing", "tofjax.evaluation.report",
     "tofjax.data.synthetic_dataset"),  # (the dataset writer: its GT may be a reconstruction)
    # 3: a trained run, restored for prediction
    ("tofjax.inference",),
    # 4: evaluation, then training (which validates with it), then seeds side by side
    ("tofjax.evaluation.evaluate",),
    ("tofjax.training.train",),
    ("tofjax.training.multiseed",),
    # 7: tools built on training, evaluation and inference
    ("tofjax.configs", "tofjax.interop", "tofjax.export", "tofjax.mapping", "tofjax.studies"),
    # 8: the command line
    ("tofjax.commands", "tofjax.cli", "tofjax.__main__"),
]


def _modules() -> dict[str, str]:
    out = {}
    for folder, _, files in os.walk(PACKAGE):
        for f in files:
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(folder, f), os.path.dirname(PACKAGE))[:-3]
                name = rel.replace(os.sep, ".").removesuffix(".__init__")
                out[name] = os.path.join(folder, f)
    return out


# Packages whose __init__ is only a docstring: their modules have their own layers above.
DOCSTRING_PACKAGES = ("tofjax.training", "tofjax.evaluation", "tofjax.studies")
# The root holds what every floor uses, the inference path and the command line; the rest of the
# run lives in its package (models, data, training, evaluation, studies, ...).
ROOT_MODULES = {"tofjax", "tofjax.__main__", "tofjax.cli", "tofjax.cpu_flags", "tofjax.errors",
                "tofjax.inference", "tofjax.logging_utils", "tofjax.parallel"}


def _layer(module: str) -> int:
    if module in DOCSTRING_PACKAGES:
        return 0
    for i, prefixes in enumerate(LAYERS):  # a module named itself wins over its package's layer
        if module in prefixes:
            return i
    for i, prefixes in enumerate(LAYERS):
        if any(module.startswith(p + ".") for p in prefixes):
            return i
    raise AssertionError(f"{module} is in no layer of tests/test_layering.py: place it")


def _imports(name: str, path: str, known: dict) -> set[str]:
    tree = ast.parse(open(path).read(), path)
    package = name if path.endswith("__init__.py") else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1] + ([base] if base else []))
            # `from tofjax import train` imports the module tofjax.training.train
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t.startswith("tofjax") and t != "tofjax" and t != name:
                found.add(t)
    return found


GRAPH = None


def _graph() -> dict[str, set[str]]:
    global GRAPH
    if GRAPH is None:
        known = _modules()
        GRAPH = {m: _imports(m, p, known) for m, p in known.items()}
    return GRAPH


def test_no_upward_import():
    upward = [f"{m} (layer {_layer(m)}) imports {t} (layer {_layer(t)})"
              for m, targets in sorted(_graph().items()) for t in sorted(targets) if _layer(t) > _layer(m)]
    assert not upward, "\n".join(upward)


def test_no_import_cycle():
    graph, state, cycles = _graph(), {}, []

    def visit(m, path):
        state[m] = "open"
        for t in sorted(graph.get(m, ())):
            if state.get(t) == "open":
                cycles.append(" -> ".join(path[path.index(t):] + [t]))
            elif t not in state:
                visit(t, path + [t])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "\n".join(cycles)


def test_the_root_shows_the_spine():
    root = {m for m in _graph() if m.count(".") <= 1 and m.rpartition(".")[2] not in _packages()}
    assert root == ROOT_MODULES, f"root modules {sorted(root - ROOT_MODULES)} belong in a package"


def _packages() -> set[str]:
    return {d for d in os.listdir(PACKAGE) if os.path.isfile(os.path.join(PACKAGE, d, "__init__.py"))}


def test_docstring_packages_import_nothing():
    for package in DOCSTRING_PACKAGES:
        assert not _graph()[package], f"{package}/__init__.py imports {_graph()[package]}"


@pytest.mark.parametrize("module", ["tofjax.data.make_data", "tofjax.groundtruth.cli", "tofjax.data.show_sample"])
def test_entry_points_live_with_the_commands(module):
    assert module not in _graph(), f"{module}: command-line entry points belong in tofjax/commands/"
