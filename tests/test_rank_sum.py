"""The two rank-sum p-values of the report (dgtorch.report): the exact test and the paper's."""

import itertools
import math

import numpy as np
import pytest

stats = pytest.importorskip("scipy.stats")

from dgtorch.report import paper_rank_sum_p, rank_sum_p  # noqa: E402


def brute_force_p(a, b) -> float:
    """Every split of the pooled values into len(a) and len(b), midranks for ties."""
    pooled = np.concatenate([a, b])
    ranks = stats.rankdata(pooled)
    centre = len(a) * (len(pooled) + 1) / 2
    observed = abs(ranks[:len(a)].sum() - centre)
    sums = [ranks[list(split)].sum() for split in itertools.combinations(range(len(pooled)), len(a))]
    return sum(abs(s - centre) >= observed - 1e-9 for s in sums) / math.comb(len(pooled), len(a))


@pytest.mark.parametrize("sizes", [(3, 4), (5, 5), (4, 6), (6, 3), (1, 5)])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("spread", [3, 6, None])  # integers in a small range (ties) or continuous
def test_rank_sum_p_counts_every_split(sizes, seed, spread):
    rng = np.random.default_rng(seed)
    draw = (lambda k: rng.integers(0, spread, k).astype(float)) if spread else (lambda k: rng.normal(size=k))
    a, b = draw(sizes[0]), draw(sizes[1]) + (0 if spread else 0.5)
    assert rank_sum_p(a, b) == pytest.approx(brute_force_p(a, b), rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_rank_sum_p_without_ties_is_scipy_exact(seed):
    rng = np.random.default_rng(seed)
    n, m = rng.integers(3, 12, 2)
    a, b = rng.normal(size=n), rng.normal(size=m) + rng.uniform(0, 2)
    expected = stats.mannwhitneyu(a, b, alternative="two-sided", method="exact").pvalue
    assert rank_sum_p(a, b) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("n", [6, 10, 50])
def test_complete_separation_is_two_splits(n):
    expected = 2 / math.comb(2 * n, n)  # 0.0021645, 1.08e-5, 1.98e-29
    low, high = np.arange(float(n)), np.arange(float(n)) + 1000
    assert rank_sum_p(low, high) == pytest.approx(expected, rel=1e-12)
    assert rank_sum_p(high, low) == pytest.approx(expected, rel=1e-12)
    # ties inside a group do not cross the boundary: still two splits as extreme
    assert rank_sum_p(np.full(n, 3.0), high) == pytest.approx(expected, rel=1e-12)
    tied = np.repeat(np.arange(n // 2, dtype=float), 2)
    assert rank_sum_p(tied, tied + 1000) == pytest.approx(expected, rel=1e-12)
    assert rank_sum_p(np.full(n, 3.0), np.full(n, 4.0)) == pytest.approx(expected, rel=1e-12)
    assert (2 / 924, 2 / 184756, 2 / math.comb(100, 50))[(6, 10, 50).index(n)] == pytest.approx(expected)


def test_closed_form_values():
    assert 2 / math.comb(12, 6) == pytest.approx(0.0021645, rel=1e-4)
    assert 2 / math.comb(20, 10) == pytest.approx(1.08e-5, rel=1e-2)
    assert 2 / math.comb(100, 50) == pytest.approx(1.98e-29, rel=1e-2)


def test_rank_sum_p_of_50_against_50_with_ties_is_near_the_normal_approximation():
    rng = np.random.default_rng(3)
    a, b = rng.integers(0, 20, 50).astype(float), rng.integers(0, 20, 50).astype(float)
    assert rank_sum_p(a, b) == pytest.approx(stats.mannwhitneyu(a, b, method="asymptotic").pvalue, abs=0.02)


def test_rank_sum_p_symmetric_and_identical():
    rng = np.random.default_rng(5)
    for n, m in [(5, 5), (7, 4), (12, 12)]:
        a, b = rng.integers(0, 5, n).astype(float), rng.integers(0, 5, m).astype(float)
        assert rank_sum_p(a, b) == pytest.approx(rank_sum_p(b, a), rel=1e-14)
    same = rng.normal(size=8)
    assert rank_sum_p(same, same) == 1.0
    assert rank_sum_p(np.ones(4), np.ones(6)) == 1.0
    assert math.isnan(rank_sum_p(np.array([1.0, math.nan]), np.array([2.0, 3.0])))
    with pytest.raises(ValueError):
        rank_sum_p(np.array([]), np.array([1.0]))


def test_large_samples_fall_back_to_the_normal_approximation():
    a = np.repeat(np.arange(120.0), 2)
    b = a + 0.5
    expected = stats.mannwhitneyu(a, b, alternative="two-sided", method="asymptotic").pvalue
    assert rank_sum_p(a, b) == pytest.approx(expected, rel=1e-12)


def test_paper_rank_sum_p_is_scipy_ranksums():
    rng = np.random.default_rng(7)
    for n, m in [(6, 6), (10, 8), (30, 30)]:
        a, b = rng.integers(0, 6, n).astype(float), rng.normal(2, 2, m)
        assert paper_rank_sum_p(a, b) == pytest.approx(stats.ranksums(a, b).pvalue, rel=1e-12)


@pytest.mark.parametrize("n, floor", [(6, 0.0039), (10, 0.00016), (50, 6.9e-18)])
def test_paper_rank_sum_p_floor_under_complete_separation(n, floor):
    w_max = n * (3 * n + 1) / 2  # ranks n + 1 .. 2n
    mean, sd = n * (2 * n + 1) / 2, math.sqrt(n * n * (2 * n + 1) / 12)
    formula = 2 * (1 - stats.norm.cdf((w_max - mean) / sd)) if n < 30 else 2 * stats.norm.sf((w_max - mean) / sd)
    assert float(f"{formula:.2g}") == floor  # two significant digits
    p = paper_rank_sum_p(np.arange(float(n)) + 100, np.arange(float(n)))
    assert p == pytest.approx(formula, rel=1e-9)
    assert p > rank_sum_p(np.arange(float(n)) + 100, np.arange(float(n)))  # the exact test goes lower
