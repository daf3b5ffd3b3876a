"""Mutation operators and the noise model against closed forms."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

from dgtorch.noise import NoisyEvaluator
from dgtorch.task import Evaluation
from dgtorch.variation import (
    GaussianMutation,
    PolynomialMutation,
    bernoulli_positions,
    make_mutation,
    polynomial_mutation,
)


def test_polynomial_mutation_matches_the_formula_for_given_draws():
    g = torch.Generator().manual_seed(0)
    genotypes = torch.rand(200, 5, generator=g)
    twin = torch.Generator().set_state(g.get_state())
    mask = torch.rand(genotypes.shape, generator=twin) < 0.3
    u = torch.rand(genotypes.shape, generator=twin)
    out = polynomial_mutation(genotypes, 0.3, eta=10.0, generator=g)
    for value, gene, m, uu in zip(out.view(-1).tolist(), genotypes.view(-1).tolist(),
                                  mask.view(-1).tolist(), u.view(-1).tolist()):
        if not m:
            assert value == gene
            continue
        delta = (2 * uu) ** (1 / 11) - 1 if uu < 0.5 else 1 - (2 * (1 - uu)) ** (1 / 11)
        assert value == pytest.approx(min(1.0, max(0.0, gene + delta)), abs=1e-6)


def test_polynomial_mutation_distribution_closed_form():
    # At g = 0.5 the mutated gene has CDF (y+0.5)^11/2 below 0.5 and 1-(1.5-y)^11/2 above.
    n = 40000
    out = polynomial_mutation(torch.full((n, 1), 0.5), 1.0, 10.0, torch.Generator().manual_seed(1)).squeeze(1)

    def cdf(y):
        y = np.clip(y, 0.0, 1.0)
        return np.where(y < 0.5, (y + 0.5) ** 11 / 2, 1 - (1.5 - y) ** 11 / 2)

    assert stats.kstest(out.double().numpy(), cdf).pvalue > 1e-3
    assert out.min() >= 0 and out.max() <= 1


def test_mutation_rate_is_the_per_gene_probability():
    g = torch.Generator().manual_seed(2)
    genotypes = torch.full((4000, 6), 0.5)
    changed = (PolynomialMutation(0.05)(genotypes, g) != genotypes).sum().item()
    assert stats.binomtest(changed, 24000, 0.05).pvalue > 1e-3
    assert torch.equal(PolynomialMutation(0.0)(genotypes, g), genotypes)


def test_gaussian_mutation():
    g = torch.Generator().manual_seed(3)
    out = GaussianMutation(0.01)(torch.full((20000, 1), 0.5), g)
    assert out.mean().item() == pytest.approx(0.5, abs=5e-4)
    assert out.std().item() == pytest.approx(0.01, rel=0.03)
    wide = GaussianMutation(10.0)(torch.rand(1000, 3, generator=g), g)
    assert wide.min() == 0.0 and wide.max() == 1.0  # clipped to the genotype box
    half = GaussianMutation(0.1, rate=0.5)(torch.full((10000, 1), 0.5), g)
    assert stats.binomtest(int((half != 0.5).sum()), 10000, 0.5).pvalue > 1e-3


def test_mutation_errors():
    with pytest.raises(ValueError, match="rate"):
        PolynomialMutation(1.5)
    with pytest.raises(ValueError, match="sigma"):
        GaussianMutation(-1)
    with pytest.raises(ValueError, match="unknown mutation"):
        make_mutation("cauchy", 0.1)


class ConstantTask:
    """f = -225 (normalises to 0.5 on (-450, 0)), descriptors (0.3, 0.999)."""

    name = "constant"
    genotype_dim = 2
    descriptor_dim = 2
    fitness_range = (-450.0, 0.0)

    def phenotype(self, genotypes):
        return genotypes

    def evaluate(self, x):
        n = x.shape[0]
        bd = torch.tensor([0.3, 0.999], dtype=x.dtype).repeat(n, 1)
        return Evaluation(torch.full((n,), -225.0, dtype=x.dtype), bd, torch.ones(n, dtype=torch.bool))


def test_noise_model_normalises_then_adds_the_paper_noise():
    g = torch.Generator().manual_seed(4)
    evaluator = NoisyEvaluator(ConstantTask(), fitness_noise=0.05, descriptor_noise=0.01)
    ev = evaluator(torch.zeros(50000, 2), g)
    assert ev.fitness.mean().item() == pytest.approx(0.5, abs=1e-3)
    assert ev.fitness.std().item() == pytest.approx(0.05, rel=0.02)
    assert stats.kstest(((ev.fitness - 0.5) / 0.05).numpy(), "norm").pvalue > 1e-3
    x = ev.descriptors[:, 0]
    assert x.std().item() == pytest.approx(0.01, rel=0.02)
    y = ev.descriptors[:, 1]
    assert y.max().item() == 1.0  # clipped to [0, 1]
    assert (y == 1.0).float().mean().item() == pytest.approx(1 - stats.norm.cdf(0.1), abs=0.01)


def test_noise_free_evaluator_is_deterministic():
    evaluator = NoisyEvaluator(ConstantTask(), 0.0, 0.0)
    ev = evaluator(torch.zeros(10, 2))
    assert torch.all(ev.fitness == 0.5) and torch.all(ev.descriptors[:, 0] == 0.3)
    assert not evaluator.noisy


class BrokenTask(ConstantTask):
    def __init__(self, mode):
        self.mode = mode

    def evaluate(self, x):
        ev = super().evaluate(x)
        if self.mode == "nan":
            f = ev.fitness.clone()
            f[0] = math.nan
            bd = ev.descriptors.clone()
            bd[1, 0] = math.inf
            return Evaluation(f, bd, ev.valid)
        if self.mode == "shape":
            return Evaluation(ev.fitness[:, None], ev.descriptors, ev.valid)
        return (ev.fitness, ev.descriptors)


def test_bad_task_output():
    ev = NoisyEvaluator(BrokenTask("nan"))(torch.zeros(4, 2), torch.Generator().manual_seed(0))
    assert ev.valid.tolist() == [False, False, True, True]
    with pytest.raises(ValueError, match=r"constant fitness must be a float tensor of shape \(4,\)"):
        NoisyEvaluator(BrokenTask("shape"))(torch.zeros(4, 2))
    with pytest.raises(TypeError, match="must return an Evaluation"):
        NoisyEvaluator(BrokenTask("tuple"))(torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"genotypes must have shape \(B, 2\)"):
        NoisyEvaluator(ConstantTask())(torch.zeros(4, 3))
    with pytest.raises(ValueError, match=">= 0"):
        NoisyEvaluator(ConstantTask(), fitness_noise=-1)


def test_keyed_noise_is_a_fixed_function_of_its_key_and_standard_normal():
    from dgtorch.noise import key_of, keyed_normal, splitmix64

    assert splitmix64(torch.tensor([0])).item() == -2152535657050944081  # splitmix64(0) = 0xE220A8397B1DCDAF
    uids = torch.arange(60000)
    first = keyed_normal(key_of(99, uids, 0), 3, torch.float64)
    again = keyed_normal(key_of(99, uids.flip(0), 0), 3, torch.float64).flip(0)
    assert torch.equal(first, again)  # the order of computation does not matter
    for column in range(3):
        assert stats.kstest(first[:, column].numpy(), "norm").pvalue > 1e-3
    second = keyed_normal(key_of(99, uids, 1), 3, torch.float64)
    other_seed = keyed_normal(key_of(98, uids, 0), 3, torch.float64)
    for a, b in ((first[:, 0], second[:, 0]), (first[:, 0], first[:, 1]), (first[:, 0], other_seed[:, 0]),
                 (first[:-1, 2], first[1:, 2])):
        assert abs(stats.pearsonr(a.numpy(), b.numpy()).statistic) < 0.02


def test_evaluator_with_keys_uses_keyed_noise():
    from dgtorch.noise import key_of

    evaluator = NoisyEvaluator(ConstantTask(), 0.05, 0.01)
    keys = key_of(5, torch.arange(8), 3)
    a = evaluator(torch.zeros(8, 2), torch.Generator().manual_seed(0), keys=keys)
    b = evaluator(torch.zeros(8, 2), torch.Generator().manual_seed(1), keys=keys)
    assert torch.equal(a.fitness, b.fitness) and torch.equal(a.descriptors, b.descriptors)
    assert len(set(a.fitness.tolist())) == 8


def test_large_batches_mutate_the_positions_drawn_as_geometric_gaps():
    # Large CPU batches draw the mutated positions (bernoulli_positions), then one u each.
    genotypes = torch.rand(3000, 6, generator=torch.Generator().manual_seed(7))
    g, twin = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    out = polynomial_mutation(genotypes, 0.1, 10.0, g)
    positions = bernoulli_positions(genotypes.numel(), 0.1, twin)
    u = torch.rand(positions.shape, generator=twin)
    flat, expected = genotypes.view(-1), genotypes.clone().view(-1)
    for p, uu in zip(positions.tolist(), u.tolist()):
        delta = (2 * uu) ** (1 / 11) - 1 if uu < 0.5 else 1 - (2 * (1 - uu)) ** (1 / 11)
        expected[p] = min(1.0, max(0.0, flat[p].item() + delta))
    torch.testing.assert_close(out.view(-1), expected, atol=1e-6, rtol=0)
    changed = torch.nonzero(out.view(-1) != flat).squeeze(1)
    assert set(changed.tolist()) <= set(positions.tolist()) and changed.numel() > 0.9 * positions.numel()


@pytest.mark.parametrize("margin", [6.0, -8.0])  # -8: blocks of 16 gaps, usually 2-3 of them
def test_bernoulli_positions_are_independent_trials(margin, monkeypatch):
    import dgtorch.variation as variation

    monkeypatch.setattr(variation, "_MARGIN_SIGMAS", margin)
    g = torch.Generator().manual_seed(11)
    n, rate, runs = 400, 0.05, 3000
    hits = torch.zeros(n)
    totals, pairs = [], 0
    for _ in range(runs):
        p = bernoulli_positions(n, rate, g)
        assert p.dtype == torch.long and bool((p[1:] > p[:-1]).all())
        assert p.numel() == 0 or (0 <= p.min() and p.max() < n)
        hits[p] += 1
        totals.append(p.numel())
        mask = torch.zeros(n, dtype=torch.bool).index_fill_(0, p, True)
        pairs += int((mask[:-1] & mask[1:]).sum())
    # Each position is a success with probability rate (chi-square over 400 positions) ...
    expected = runs * rate
    chi2 = float(((hits - expected) ** 2 / (expected * (1 - rate))).sum())
    assert stats.chi2.sf(chi2, n) > 1e-3, chi2
    # ... the number of successes is Binomial(n, rate) ...
    counts = np.bincount(totals, minlength=60)[:60]
    probs = stats.binom.pmf(np.arange(60), n, rate)
    keep = probs * runs > 5
    observed = np.append(counts[keep], runs - counts[keep].sum())
    predicted = np.append(probs[keep] * runs, runs * (1 - probs[keep].sum()))
    assert stats.chisquare(observed, predicted).pvalue > 1e-3
    # ... and neighbours are independent (adjacent pairs at rate^2).
    assert stats.binomtest(pairs, runs * (n - 1), rate ** 2).pvalue > 1e-3


def test_bernoulli_positions_edge_rates():
    g = torch.Generator().manual_seed(2)
    assert bernoulli_positions(1000, 1e-15, g).numel() == 0
    assert bernoulli_positions(5, 0.999999, g).tolist() == [0, 1, 2, 3, 4]
    for bad in (0.0, 1.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="rate"):
            bernoulli_positions(10, bad, g)


def test_small_and_large_batches_mutate_alike():
    # The dense (mask) and sparse (gap) draws: same per-gene rate and same distribution.
    g = torch.Generator().manual_seed(5)
    small = torch.cat([polynomial_mutation(torch.full((1000, 6), 0.5), 0.05, 10.0, g) for _ in range(20)])
    large = polynomial_mutation(torch.full((20000, 6), 0.5), 0.05, 10.0, g)
    changed_small, changed_large = small[small != 0.5], large[large != 0.5]
    assert stats.binomtest(changed_large.numel(), large.numel(), 0.05).pvalue > 1e-3
    assert stats.binomtest(changed_small.numel(), small.numel(), 0.05).pvalue > 1e-3
    assert stats.ks_2samp(changed_small.numpy(), changed_large.numpy()).pvalue > 1e-3
