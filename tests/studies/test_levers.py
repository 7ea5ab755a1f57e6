"""The lever study (tofjax.studies.levers) on planted cells: each design's paired spread is the
planted one (seed-level spread on the whole test set, seed x scene noise added back on 4-scene
subsets), the design is chosen from the budget alone, a planted effect is claimed in its
direction and a null one is not, and the runner writes its tables from committed records."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tofjax.errors import DataError
from tofjax.studies import levers

from budget_files import write_budget_files

KINDS = ["corridor", "hall", "stairs", "courtyard"]
SCENES = [f"seq{i:03d}_{k}" for i, k in enumerate(KINDS * 10)]
FRAMES = 2
PER_RECORD = [s for s in SCENES for _ in range(FRAMES)]


def _scores(per_scene):
    per_record = [float(per_scene[s]) for s in PER_RECORD]
    return {"test": {"rmse": float(np.mean(per_record))}, "test_per_record": {"rmse": per_record},
            "validation": {"rmse": 1.0}, "validation_per_record": {}}


def _cells(effect, sd_seed, sd_scene, seeds=8, sd_ema=None, rng_seed=0):
    """vary=all records of rows A and F (seed 0 as the budget's base cell): F - A = effect plus a
    per-seed shift (sd_seed; sd_ema for the averaged weights) plus seed x scene noise (sd_scene)."""
    rng = np.random.default_rng(rng_seed)
    level = {s: 3.0 + 0.5 * rng.standard_normal() for s in SCENES}
    out = []
    for seed in range(seeds):
        shift, noise = rng.standard_normal(), {s: sd_scene * rng.standard_normal() for s in SCENES}
        for row in ("A", "F"):
            own = {"A": 0.0, "F": effect}[row]
            model = {s: level[s] + own + (row == "F") * (sd_seed * shift + noise[s]) for s in SCENES}
            ema = {s: level[s] + own + (row == "F") * ((sd_ema or sd_seed) * shift + noise[s]) for s in SCENES}
            out.append({"source": "none" if seed == 0 else "all", "row": row, "seed": seed,
                        "train_seconds": 450.0, "weights": "model", **_scores(model),
                        "by_weights": {"ema": _scores(ema)}})
    return out


def test_the_whole_test_set_shows_the_seed_spread_and_four_scenes_add_the_scene_noise():
    records = _cells(0.0, sd_seed=0.05, sd_scene=0.2, seeds=40)
    ref, other = levers.seed_cells(records, "A"), levers.seed_cells(records, "F")
    assert list(ref) == list(range(40)) and ref[0]["source"] == "none"
    pair = ([ref[s] for s in ref], [other[s] for s in other])
    whole = levers.design_spread(*pair, PER_RECORD, weights="model", test_size=None)
    four = levers.design_spread(*pair, PER_RECORD, weights="model", test_size=4, subsets=100)
    assert whole["scenes"] == 40 and four["scenes"] == 4
    # Var of the 40-scene mean: 0.05^2 + 0.2^2/40; of a 4-scene mean: 0.05^2 + 0.2^2/4.
    assert whole["sd"] == pytest.approx(math.sqrt(0.05 ** 2 + 0.04 / 40), rel=0.3)
    assert four["sd"] == pytest.approx(math.sqrt(0.05 ** 2 + 0.04 / 4), rel=0.3)
    assert four["detectable"] > 1.5 * whole["detectable"]
    assert whole["ci_half_width"] < whole["detectable"]
    with pytest.raises(DataError, match="2 seeds"):
        levers.design_spread(pair[0][:1], pair[1][:1], PER_RECORD, weights="model", test_size=None)


def test_the_design_is_chosen_on_the_budget_and_a_planted_effect_is_claimed():
    def budget_of(var):
        cells = {"A": {"var": var}, "F": {"var": var}}
        return {"rows": ["A", "F"], "sources": {"init": {"difference": {"var": var}, "cells": cells},
                                                "none": {"difference": {"var": 0.0}, "cells": cells}}}

    budget = {"model": budget_of(0.01), "ema": budget_of(0.0025)}
    chosen = levers.choose_design(budget)
    assert chosen["weights"] == "ema" and chosen["why"]["model"] == pytest.approx(0.1)
    real = levers.compare(_cells(-0.1, sd_seed=0.1, sd_scene=0.05, sd_ema=0.02, seeds=5), PER_RECORD,
                          reference="A", row="F", chosen=chosen, expected="lower", bootstrap=500)
    null = levers.compare(_cells(0.0, sd_seed=0.1, sd_scene=0.05, sd_ema=0.02, seeds=5, rng_seed=1), PER_RECORD,
                          reference="A", row="F", chosen=chosen, expected="lower", bootstrap=500)
    assert [d["weights"] for d in real["designs"]] == ["model", "model", "ema", "ema"]
    assert real["chosen"]["weights"] == "ema" and real["chosen"]["n"] == 5
    out = levers.claims([real, null])
    assert out[0]["verdict"].startswith("lower, as the paper's"), out[0]["verdict"]
    assert out[1]["verdict"].startswith("not distinguishable"), out[1]["verdict"]
    assert out[0]["chosen"]["two_level"]["ci95"][1] < 0
    need = levers.seeds_for(0.05, real)
    assert need["seeds"] >= 2 and need["cpu_hours"] == pytest.approx(2 * need["seeds"] * 450 / 3600)
    md = levers.report_markdown(out, {"F": {"n": 5, "std": 0.111, "ci95": [-0.233, 0.042], "detectable": 0.184}},
                                chosen=chosen)
    assert "| F - A | before: committed study, model | 5 | 4 | 111 | 275 | 184 |" in md
    assert "after: ema (chosen) | 5 | 40 |" in md
    with pytest.raises(DataError, match="common seed"):
        levers.compare([r for r in _cells(0.0, 0.1, 0.1) if r["seed"] == 0], PER_RECORD, reference="A", row="F",
                       chosen=chosen)


def _timed(records, seconds):
    return [{**r, "train_seconds": seconds} for r in records]


def test_seeds_against_steps_weighs_the_spread_by_the_cost_of_a_seed():
    """The longer cells win where their variance per seed, over the shorter's, is below the cost
    ratio (their steps: 320 / 640 = 0.5); planted far below and far above."""
    short = _timed(_cells(-0.1, sd_seed=0.1, sd_scene=0.01, seeds=30), 450.0)
    for sd_long, verdict in ((0.02, "the longer cells"), (0.3, "the shorter cells")):
        long_ = _timed(_cells(-0.1, sd_seed=sd_long, sd_scene=0.01, seeds=30, rng_seed=2), 900.0)
        out = levers.seeds_against_steps({320: short, 640: long_}, PER_RECORD, reference="A", row="F",
                                         weights="model")
        d320, d640 = out["designs"]
        assert (d320["steps"], d640["steps"], d320["n"], d640["n"]) == (320, 640, 30, 30)
        assert out["variance_ratio"]["ratio"] == pytest.approx((d640["std"] / d320["std"]) ** 2)
        assert out["break_even"] == pytest.approx(0.5) and out["verdict"] == verdict
        # (costed at the short cells' time per step: 450 s / 320 steps)
        assert d640["cpu_hours_for_effect"] == pytest.approx(2 * d640["seeds_for_effect"] * 640 * 450 / 320 / 3600)
        assert d320["row_scores"]["F"] - d320["row_scores"]["A"] == pytest.approx(d320["mean"])
    few = levers.seeds_against_steps({320: short[:10], 640: long_[:6]}, PER_RECORD, reference="A", row="F",
                                     weights="model")
    assert few["designs"][1]["n"] == 3 and few["variance_ratio"]["df"] == [2, 4]
    md = levers.steps_markdown(few)
    assert "| 3 x 640 steps |" in md and "| 5 x 320 steps |" in md and "F on 2 and 4 df" in md
    with pytest.raises(DataError, match="common seed"):
        levers.seeds_against_steps({640: long_[:2]}, PER_RECORD, reference="A", row="F", weights="model")


def test_between_machines_compares_each_machines_own_pairs_and_pools_them():
    def chosen(d):
        return {"chosen": {"n": len(d), "mean": float(np.mean(d)), "std": float(np.std(d, ddof=1)), "differences": d}}

    out = levers.between_machines({"b": chosen([0.2, 0.3, 0.4]), "a": chosen([0.1, 0.2, 0.3])}, "F")
    sh = out["shift"]
    # Equal spreads (sd 0.1) and sizes: Welch's df is 2 (n - 1) = 4, its se sqrt(2 x 0.01 / 3).
    assert sh["machines"] == ["a", "b"] and sh["mean"] == pytest.approx(0.1) and sh["df"] == pytest.approx(4.0)
    half = 2.7764451 * math.sqrt(2 * 0.01 / 3)
    assert sh["ci95"] == pytest.approx([0.1 - half, 0.1 + half])
    assert out["pooled"]["n"] == 6 and out["pooled"]["mean"] == pytest.approx(0.25)
    assert "| F - A | a: 200 (100), 3; b: 300 (100), 3 |" in levers.machines_markdown([out], "A")


def test_the_runner_writes_the_lever_study_from_committed_records(tmp_path, budget_runner):
    runner = budget_runner
    plan = runner.plan(["init"], 3, 0, all_seeds=2)
    assert plan == [("none", 0), ("all", 1), ("all", 2), ("init", 1), ("init", 2)]
    results, root = tmp_path / "results", tmp_path / "root"
    records = _cells(-0.05, sd_seed=0.03, sd_scene=0.05, seeds=5)
    for r in records[2:]:  # (an init source, for the budget: seeds 1..4 of the same planted cells)
        if r["source"] == "all":
            records.append({**r, "source": "init", "seed": r["seed"]})
    # The study's machine: the most vary=all cells (rows A, D, F), but no budget of its own.
    big = _cells(-0.05, sd_seed=0.03, sd_scene=0.05, seeds=5, rng_seed=4)
    big += [{**r, "row": "D"} for r in _cells(-0.02, sd_seed=0.03, sd_scene=0.05, seeds=5, rng_seed=5)
            if r["row"] == "F"]
    write_budget_files(results, root, {"amd-epyc": records, "big": big}, SCENES, FRAMES)
    # Three seeds of twice the steps, on the study's machine (and two on another, left out).
    longer = _timed(_cells(-0.05, sd_seed=0.02, sd_scene=0.05, seeds=3, rng_seed=3), 900.0)
    write_budget_files(results / "steps_640", tmp_path / "unused", {"big": longer, "other": longer[:2]},
                       SCENES, FRAMES)
    runner.write_levers(str(root), str(results), str(tmp_path / "levers"))
    md = (tmp_path / "levers" / "tables.md").read_text()
    assert "| F - A | before: committed study, model | 5 | 4 | 111 |" in md  # the committed study's F - A
    assert "## Do the sources add?" in md and "| model | 16 [9, 45] (n 5) | 16 |" in md
    study = json.loads((tmp_path / "levers" / "study.json").read_text())
    assert [c["row"] for c in study["comparisons"]] == ["D", "F"]
    assert study["comparisons"][0]["seeds"] == [0, 1, 2, 3, 4] and study["chosen"]["weights"] in levers.WEIGHTS
    # The design is chosen on the machine with a budget; its F - A is a study of its own, and the
    # two machines' F - A are compared.
    assert study["machine"] == "big" and study["chosen"]["budget_machine"] == "amd-epyc"
    assert [c["row"] for c in study["elsewhere"]["amd-epyc"]] == ["F"]
    between = study["between_machines"]
    assert [b["row"] for b in between] == ["F"] and between[0]["pooled"]["n"] == 10
    assert between[0]["shift"]["machines"] == ["amd-epyc", "big"]
    assert "## The same comparisons on amd-epyc, from its own cells" in md and "| F - A | amd-epyc: " in md
    assert (tmp_path / "levers" / "study.png").stat().st_size > 0
    against = study["seeds_against_steps"]["model"]
    assert [(d["steps"], d["n"]) for d in against["designs"]] == [(320, 5), (640, 3)]
    assert "## Seeds against steps" in md and "| 3 x 640 steps |" in md
