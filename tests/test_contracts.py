"""docs/CONTRACTS.md is current: every model field and every loader argument is named in it."""

import inspect
import os
import re

from tofjax.data import pipeline
from tofjax.models.toformer import model_config

CONTRACTS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "CONTRACTS.md")


def _section(title_start: str) -> str:
    text = open(CONTRACTS, encoding="utf-8").read()
    parts = re.split(r"^## ", text, flags=re.M)
    found = [p for p in parts if p.startswith(title_start)]
    assert found, f"docs/CONTRACTS.md has no section '## {title_start}...'"
    return found[0]


def _named(section: str, name: str) -> bool:
    return re.search(rf"(?<![\w.]){re.escape(name)}(?![\w])", section) is not None


def test_every_model_field_is_in_the_contract():
    section = _section("Model")
    missing = [f for f in model_config() if not _named(section, f)]
    assert not missing, f"docs/CONTRACTS.md, Model: add {missing}"


def test_every_loader_argument_is_in_the_contract():
    section = _section("Data loading")
    names = [n for n, p in inspect.signature(pipeline.make_loader).parameters.items()
             if p.kind is p.KEYWORD_ONLY or p.kind is p.POSITIONAL_OR_KEYWORD]
    # make_loader passes its other keywords to make_dataset (augment_cfg is built from `augment`).
    names += [n for n, p in inspect.signature(pipeline.make_dataset).parameters.items()
              if p.kind is p.KEYWORD_ONLY and n != "augment_cfg"]
    missing = sorted({n for n in names if not _named(section, n)})
    assert not missing, f"docs/CONTRACTS.md, Data loading: add {missing}"
