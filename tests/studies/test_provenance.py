"""tofjax.studies.provenance: what a sweep cell records about where it ran."""

import jax

from tofjax.studies import tables
from tofjax.studies.provenance import git_state, provenance


def test_provenance_names_code_libraries_flags_and_machine(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")
    p = provenance()
    assert p["libraries"]["jax"] == jax.__version__ and p["libraries"]["flax"]
    assert p["xla_flags"] == "--xla_cpu_use_fusion_emitters=false"
    assert p["device_count"] == jax.device_count() and p["process_count"] == 1 and p["cpu"]
    assert "vector ISA" in p["cpu_isa"]
    state = git_state()  # the tests run from a checkout
    assert len(state["commit"]) == 40 and isinstance(state["dirty"], bool)
    assert git_state("/") == {"commit": None, "dirty": None}


def test_provenance_line_counts_commits_and_flags():
    def record(commit, dirty, flags):
        return {"git": {"commit": commit, "dirty": dirty}, "libraries": {"jax": "0.10.2", "flax": "0.12.8",
                "optax": "0.2.9"}, "xla_flags": flags, "device_kind": "cpu", "device_count": 1,
                "process_count": 1, "cpu": "x86"}

    cells = [{"provenance": {"train": [record("a" * 40, False, "")], "evaluate": record("a" * 40, False, "")}},
             {"provenance": {"train": [record("b" * 40, True, "-x")], "evaluate": record("a" * 40, False, "")}}]
    line = tables.provenance_line({"cells": cells})
    assert "commits aaaaaaaaaa (3); bbbbbbbbbb dirty (1)" in line
    assert "XLA_FLAGS '' (3); '-x' (1)" in line and "over 2 cells" in line
    assert tables.provenance_line({"cells": [{"results": {}}]}).startswith("Provenance: not recorded")


def test_provenance_line_warns_when_cells_trained_on_several_cpus():
    def cell(cpu):
        rec = {"git": {"commit": "a" * 40, "dirty": False}, "libraries": {"jax": "0.10.2", "flax": "0.12.8",
               "optax": "0.2.9"}, "xla_flags": "", "device_kind": "cpu", "device_count": 1, "process_count": 1,
               "cpu": cpu}
        return {"provenance": {"train": [rec], "evaluate": rec}}

    assert "kinds of CPU" not in tables.provenance_line({"cells": [cell("AMD EPYC"), cell("AMD EPYC")]})
    line = tables.provenance_line({"cells": [cell("AMD EPYC"), cell("Intel(R) Xeon(R) Processor")]})
    assert "Cells were trained on 2 kinds of CPU" in line
