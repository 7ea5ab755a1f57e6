"""Paired comparisons of sweep rows: what a difference over a few seeds does and does not show.

Cells of a sweep are paired by seed: seed s gives the same data order (and, where the networks
share a layer, nothing else) in every row, so row a's score minus row b's under seed s is one
paired difference d_s. For the n differences of a comparison this module gives

- the mean difference and its 95 % confidence interval, mean ± t(0.975, n-1) sd / sqrt(n);
- the paired t-test's two-sided p-value (= `scipy.stats.ttest_rel(a, b)`);
- the exact sign-flip permutation p-value (all 2^n sign patterns of d, two-sided on |mean|;
  its smallest possible value is 2 / 2^n: 0.25 with 3 seeds, so 3 seeds can never reach 5 %);
- Holm's step-down adjustment over a family of comparisons (family-wise error 5 %);
- the smallest difference the design could detect, two-sided 5 % per comparison and 80 %
  power: (t(0.975, n-1) + t(0.8, n-1)) sd / sqrt(n), and the number of seeds that detection of
  the observed mean difference would take at the observed spread (the same formula solved for n);
- a verdict in words that follows from the Holm-adjusted p-value and, where a claim expects a
  direction (the paper's), whether the data go with it or against it.
"""

from __future__ import annotations

import itertools
import math
from typing import Sequence

import numpy as np
from scipy import stats as scipy_stats

ALPHA = 0.05  # two-sided, per family after Holm's adjustment
POWER = 0.8  # for the detectable difference and the seeds needed
MAX_PERMUTATION_SEEDS = 16  # 2^16 sign patterns; above this the permutation p is not enumerated
MAX_SEEDS_SEARCHED = 10_000


def paired_difference(a: Sequence[float], b: Sequence[float]) -> dict:
    """Statistics of the paired differences a_s - b_s (module docstring).

    Returns {"n", "differences", "mean", "std", "ci95" ([low, high]), "p_t", "p_sign_flip",
    "detectable", "seeds_needed"}; fields that need more seeds than there are are None (the
    spread needs n >= 2; a zero spread gives p 0 or 1 and no detectable-difference estimate).
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired_difference: {a.shape} and {b.shape} are not two equal-length lists")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("paired_difference: non-finite score (pair the seeds that have both)")
    d = a - b
    n = len(d)
    out = {"n": n, "differences": d.tolist(), "mean": float(d.mean()) if n else None, "std": None,
           "ci95": None, "p_t": None, "p_sign_flip": sign_flip_p(d) if 0 < n <= MAX_PERMUTATION_SEEDS else None,
           "detectable": None, "seeds_needed": None}
    if n < 2:
        return out
    sd = float(d.std(ddof=1))
    out["std"] = sd
    t_crit = float(scipy_stats.t.ppf(1 - ALPHA / 2, n - 1))
    half = t_crit * sd / math.sqrt(n)
    out["ci95"] = [out["mean"] - half, out["mean"] + half]
    if sd == 0.0:
        out["p_t"] = 1.0 if out["mean"] == 0.0 else 0.0
        return out
    out["p_t"] = float(scipy_stats.ttest_rel(a, b).pvalue)
    out["detectable"] = detectable_difference(sd, n)
    out["seeds_needed"] = seeds_needed(abs(out["mean"]), sd)
    return out


def sign_flip_p(d: Sequence[float]) -> float:
    """Exact two-sided sign-flip permutation p of mean(d) = 0: the share of the 2^n sign patterns
    whose |mean| is at least the observed one (the observed pattern counts)."""
    d = np.asarray(d, np.float64)
    n = len(d)
    if n == 0:
        raise ValueError("sign_flip_p: no differences")
    signs = np.asarray(list(itertools.product((1.0, -1.0), repeat=n)))  # (2^n, n)
    means = np.abs(signs @ d) / n
    observed = abs(d.mean())
    # A relative tolerance so that patterns equal to the observed one up to rounding count.
    return float(np.mean(means >= observed * (1 - 1e-12) - 1e-300))


def detectable_difference(sd: float, n: int, alpha: float = ALPHA, power: float = POWER) -> float:
    """Smallest true mean difference a paired t-test on n seeds detects with `power` at
    two-sided `alpha`, for paired spread sd (the usual normal-theory approximation with t
    quantiles)."""
    return float((scipy_stats.t.ppf(1 - alpha / 2, n - 1) + scipy_stats.t.ppf(power, n - 1)) * sd / math.sqrt(n))


def seeds_needed(effect: float, sd: float, alpha: float = ALPHA, power: float = POWER) -> int | None:
    """Seeds whose detectable difference (at spread sd) is at most `effect`; None for no effect
    or beyond MAX_SEEDS_SEARCHED."""
    if effect <= 0.0 or sd <= 0.0:
        return None
    for n in range(2, MAX_SEEDS_SEARCHED + 1):
        if detectable_difference(sd, n, alpha, power) <= effect:
            return n
    return None


def holm(p_values: Sequence[float | None]) -> list[float | None]:
    """Holm's step-down adjusted p-values of a family, in the input order (None stays None and
    is not counted in the family)."""
    present = [(p, i) for i, p in enumerate(p_values) if p is not None]
    m = len(present)
    adjusted: list[float | None] = [None] * len(p_values)
    running = 0.0
    for rank, (p, i) in enumerate(sorted(present)):
        running = max(running, min(1.0, (m - rank) * p))
        adjusted[i] = running
    return adjusted


def verdict(stats: dict, p_holm: float | None, expected: str | None = None,
            expected_by: str = "the paper's") -> str:
    """The comparison in words, from the Holm-adjusted p-value.

    expected: None, or "lower" / "higher": the direction a claim expects of the mean difference
    (e.g. the paper's "F better than E" expects F - E lower on RMSE); expected_by names whose
    expectation it is ("the paper's", "the study's criterion", ...).
    """
    n = stats["n"]
    if p_holm is None or stats["mean"] is None:
        return f"not testable with {n} seed{'s' if n != 1 else ''}"
    direction = "lower" if stats["mean"] < 0 else "higher"
    if p_holm >= ALPHA:
        return f"not distinguishable with {n} seeds (Holm p {p_holm:.2g})"
    if expected is None:
        return f"{direction} at the 5 % family-wise level (Holm p {p_holm:.2g})"
    if direction == expected:
        return f"{direction}, as {expected_by}, at the 5 % family-wise level (Holm p {p_holm:.2g})"
    return f"{direction}: the opposite of {expected_by}, at the 5 % family-wise level (Holm p {p_holm:.2g})"


def compare_family(comparisons: Sequence[dict], p_field: str = "p_t") -> list[dict]:
    """Holm over a family: each comparison is {"a": [...], "b": [...], "expected": None|"lower"|
    "higher", "expected_by": optional, ...}; returns them with "stats", "p_holm" and "verdict"
    added (the rest kept)."""
    out = [{**c, "stats": paired_difference(c["a"], c["b"])} for c in comparisons]
    adjusted = holm([c["stats"][p_field] for c in out])
    for c, p in zip(out, adjusted):
        c["p_holm"] = p
        c["verdict"] = verdict(c["stats"], p, c.get("expected"), c.get("expected_by", "the paper's"))
    return out
