"""Shared by the budget and lever-study tests: the runner script as a module (budget_files.py
writes the files it reads)."""

from __future__ import annotations

import importlib.util
import os

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture
def budget_runner():
    """experiments/variance_budget.py, imported."""
    spec = importlib.util.spec_from_file_location("variance_budget",
                                                  os.path.join(REPO, "experiments", "variance_budget.py"))
    runner = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(runner)
    return runner
