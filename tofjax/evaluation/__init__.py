"""Evaluation: the paper's metrics and protocols, the classical fills, the evaluator and its
reports (tofjax.evaluation.evaluate: `Evaluator.run`, `evaluate_workdir`)."""
