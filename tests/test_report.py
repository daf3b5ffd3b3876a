"""The report's statistics (dgtorch.report)."""

import numpy as np
import pytest


def test_rank_sum_p_is_exact_for_small_samples_without_ties():
    import itertools
    import math

    from dgtorch.report import rank_sum_p
    # Complete separation of 6 against 6: two of the C(12, 6) = 924 splits are as extreme.
    assert rank_sum_p(np.arange(6.0), np.arange(6.0) + 10) == pytest.approx(2 / 924)
    # Against every split of the pooled values (the exact test by enumeration).
    a, b = np.array([0.3, 1.2, 2.5, 0.9]), np.array([1.9, 3.1, 2.2, 4.0, 0.1])
    pooled = np.concatenate([a, b])
    ranks = pooled.argsort().argsort() + 1.0
    observed = ranks[:4].sum()
    centre = 4 * (len(pooled) + 1) / 2
    sums = [ranks[list(split)].sum() for split in itertools.combinations(range(9), 4)]
    expected = sum(abs(s - centre) >= abs(observed - centre) - 1e-9 for s in sums) / math.comb(9, 4)
    assert rank_sum_p(a, b) == pytest.approx(expected)
    # Ties: every split enumerated, ranks shared (complete separation stays 2 / 924).
    tied = np.array([5.0, 5.0, 6.0, 7.0, 7.0, 8.0])
    assert rank_sum_p(tied, tied + 100) == pytest.approx(2 / 924)
    a, b = np.array([1.0, 1.0, 2.0]), np.array([1.0, 3.0, 4.0])
    pooled = np.concatenate([a, b])
    ranks = np.array([np.mean(np.flatnonzero(np.sort(pooled) == v)) + 1 for v in pooled])
    centre = 3 * 7 / 2
    sums = [ranks[list(split)].sum() for split in itertools.combinations(range(6), 3)]
    expected = sum(abs(s - centre) >= abs(ranks[:3].sum() - centre) - 1e-9 for s in sums) / 20
    assert rank_sum_p(a, b) == pytest.approx(expected)
    # Too many splits with ties: the normal approximation.
    big = rank_sum_p(np.repeat(np.arange(30.0), 2), np.repeat(np.arange(30.0), 2) + 0.5)
    assert 0.5 < big <= 1.0
