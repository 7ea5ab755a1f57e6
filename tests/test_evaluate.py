"""Evaluator (stand-in model and loader): same numbers as direct metric calls, baselines on the
same batches, padding of short batches, and the report files."""

import os

import jax
import numpy as np

from standin import TinyNet, loader_fn_for, make_records, tiny_config
from tofjax.evaluation import metrics, report
from tofjax import parallel
from tofjax.evaluation.evaluate import Evaluator


def test_evaluator_matches_direct_metrics_and_writes_report(tmp_path):
    cfg = tiny_config()
    records = make_records(5, 16, 24, 8, seed=3)  # 5 = one batch of 4 plus a short batch of 1
    model = TinyNet()
    variables = jax.jit(lambda k, b: model.init({"params": k}, b))(jax.random.PRNGKey(1), {
        k: np.stack([r[k] for r in records[:1]]) for k in records[0]})
    ev = Evaluator(cfg, model, loader_fn=loader_fn_for(records))
    results, panels = ev.run(variables, split="test", protocol="tof", methods=("model", "nearest", "idw"),
                             num_panels=2, progress=False)
    batch = {k: np.stack([r[k] for r in records]) for k in records[0]}
    pred = model.apply(variables, batch)["pred"]
    direct = metrics.per_sample_metrics(pred, batch["gt"], cfg.model.max_depth)
    assert results["model"]["num_samples"] == 5
    for name in metrics.METRIC_NAMES:
        np.testing.assert_allclose(results["model"]["metrics"][name], np.mean(direct[name]), rtol=1e-5)
    assert results["nearest"]["metrics"]["rmse"] > 0 and set(results) == {"model", "nearest", "idw"}
    assert panels["gt"].shape == (2, 16, 24, 1) and "pred/idw" in panels
    paths = report.write_eval_report(str(tmp_path), results, panels, title="t", max_depth=40.0)
    for key in ("json", "markdown", "rel_plot"):
        assert os.path.getsize(paths[key]) > 0
    assert len(paths["panels"]) == 2
    assert "| nearest | 5 |" in open(paths["markdown"]).read()

    # Per-record scores, in the split's order (the short last batch's padding left out); a
    # record without valid GT scores None and leaves the means.
    records[2]["gt"][:] = 0.0
    kept, _ = ev.run(variables, split="test", protocol="tof", methods=("model", "idw"), progress=False,
                     keep_samples=True)
    batch = {k: np.stack([r[k] for r in records]) for k in records[0]}
    direct = metrics.per_sample_metrics(model.apply(variables, batch)["pred"], batch["gt"], cfg.model.max_depth)
    assert kept["model"]["num_samples"] == 4
    for name in ("rmse", "rel"):
        per = kept["model"]["per_sample"][name]
        assert len(per) == 5 and per[2] is None
        np.testing.assert_allclose([v for i, v in enumerate(per) if i != 2],
                                   np.delete(np.asarray(direct[name]), 2), rtol=1e-5)
        np.testing.assert_allclose(np.mean([v for v in per if v is not None]), kept["model"]["metrics"][name],
                                   rtol=1e-6)
    assert len(kept["idw"]["per_sample"]["rmse"]) == 5
    assert "per_sample" not in results["model"]  # only when asked


def test_pad_batch_marks_padding():
    batch = {"x": np.arange(3)}
    padded, mask = parallel.pad_batch(batch, 4)
    assert padded["x"].tolist() == [0, 1, 2, 0] and mask.tolist() == [True, True, True, False]
