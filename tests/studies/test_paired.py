"""tofjax.studies.paired on made-up cells with known answers, and against scipy."""

import itertools
import math

import numpy as np
import pytest
from scipy import stats as scipy_stats

from tofjax.studies import paired


def test_paired_t_and_interval_equal_scipys():
    rng = np.random.default_rng(0)
    for n in (2, 3, 5, 9):
        a = rng.normal(3.0, 0.3, n)
        b = a + rng.normal(-0.1, 0.05, n)
        st = paired.paired_difference(a, b)
        ref = scipy_stats.ttest_rel(a, b)
        assert st["p_t"] == pytest.approx(ref.pvalue, rel=1e-12)
        assert st["ci95"] == pytest.approx(list(ref.confidence_interval(0.95)), rel=1e-10)
        assert st["mean"] == pytest.approx(np.mean(a - b)) and st["std"] == pytest.approx(np.std(a - b, ddof=1))


def test_known_answers_of_three_seeds():
    # d = 1, 2, 3: mean 2, sd 1, t = 2 sqrt(3), p = 2 * (1 - T2(3.464)) = 0.0742
    st = paired.paired_difference([4.0, 5.0, 6.0], [3.0, 3.0, 3.0])
    assert st["mean"] == 2.0 and st["std"] == 1.0
    assert st["p_t"] == pytest.approx(0.07417990022744853, rel=1e-9)
    half = scipy_stats.t.ppf(0.975, 2) / math.sqrt(3)  # 2.4841
    assert st["ci95"] == pytest.approx([2 - half, 2 + half])
    # all signs alike: the observed pattern and its mirror of 8 -> 0.25, the floor with 3 seeds
    assert st["p_sign_flip"] == 0.25
    assert paired.sign_flip_p([1.0, -2.0, 3.0]) == pytest.approx(6 / 8)  # |sum| 2: six of eight patterns reach it


def test_sign_flip_p_equals_a_plain_loop():
    rng = np.random.default_rng(1)
    for n in (1, 4, 6):
        d = rng.normal(0.2, 1.0, n)
        count = 0
        for signs in itertools.product((1, -1), repeat=n):
            if abs(sum(s * x for s, x in zip(signs, d))) >= abs(sum(d)) - 1e-12:
                count += 1
        assert paired.sign_flip_p(d) == pytest.approx(count / 2 ** n)


def test_holm_known_answer():
    # sorted 0.005, 0.01, 0.03, 0.04 -> 4 x 0.005, 3 x 0.01, 2 x 0.03, max(0.06, 1 x 0.04)
    assert paired.holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert paired.holm([0.5, None, 0.2]) == [0.5, None, 0.4]  # None is not in the family: m = 2


def test_detectable_difference_and_seeds_needed():
    sd = 0.1
    det3 = paired.detectable_difference(sd, 3)
    assert det3 == pytest.approx((scipy_stats.t.ppf(0.975, 2) + scipy_stats.t.ppf(0.8, 2)) * sd / math.sqrt(3))
    n = paired.seeds_needed(0.05, sd)
    assert paired.detectable_difference(sd, n) <= 0.05 < paired.detectable_difference(sd, n - 1)
    assert paired.seeds_needed(0.0, sd) is None


def test_verdicts_follow_from_holm_and_the_expected_direction():
    family = paired.compare_family([
        # a clear, consistent drop, expected by the claim
        {"a": [1.0, 1.1, 0.9, 1.05, 0.95], "b": [2.0, 2.1, 1.95, 2.0, 2.02], "expected": "lower"},
        # a clear rise where the claim expects a drop
        {"a": [3.0, 3.1, 2.9, 3.05, 2.95], "b": [2.0, 2.1, 1.95, 2.0, 2.02], "expected": "lower"},
        # noise
        {"a": [1.0, 2.0, 1.5, 0.7, 1.9], "b": [1.5, 1.1, 1.4, 1.6, 1.2], "expected": None},
    ])
    assert family[0]["verdict"].startswith("lower, as the paper's, at the 5 % family-wise level")
    assert family[1]["verdict"].startswith("higher: the opposite of the paper's")
    assert family[2]["verdict"].startswith("not distinguishable with 5 seeds")
    assert family[0]["p_holm"] == pytest.approx(3 * min(f["stats"]["p_t"] for f in family))
    one = paired.compare_family([{"a": [1.0], "b": [2.0]}])[0]
    assert one["stats"]["ci95"] is None and one["verdict"] == "not testable with 1 seed"


def test_unequal_or_non_finite_cells_are_refused():
    with pytest.raises(ValueError, match="equal-length"):
        paired.paired_difference([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="non-finite"):
        paired.paired_difference([1.0, float("nan")], [1.0, 2.0])
