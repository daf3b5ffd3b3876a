"""DeepGrid.add against the sequential Deep-Grid rule: exactly (same random draws) and in
distribution (exact enumeration of small cases, chi-square at fixed seeds)."""

import itertools
from collections import Counter

import pytest
import torch
from qd_oracles import deep_grid_sequential, identical
from scipy import stats

from dgtorch.containers import DeepGrid
from dgtorch.grids import CartesianGrid

GRID = CartesianGrid((4, 4), binning="floor")


def cell_descriptor(cells):
    """Descriptors ``(B, 2)`` at the centre of GRID cells (row-major ids)."""
    cells = torch.as_tensor(cells)
    return torch.stack([(cells // 4 + 0.5) / 4, (cells % 4 + 0.5) / 4], dim=1).float()


def contents(container, cell, replication=None):
    """Items (fitness values used as ids) in slot order of one cell."""
    counts = container.counts if replication is None else container.counts[replication]
    fitness = container.fitness if replication is None else container.fitness[replication]
    return [round(v) for v in fitness[cell, : int(counts[cell])].tolist()]


def add_items(container, cells, items, generator, replication=None):
    genotypes = torch.tensor(items, dtype=torch.float32)[:, None].repeat(1, container.genotype_dim)
    fitness = torch.tensor(items, dtype=torch.float32)
    return container.add(genotypes, fitness, cell_descriptor(cells), replication, generator=generator)


@pytest.mark.parametrize("depth", [1, 2, 3, 50])
def test_batched_add_equals_sequential_with_the_same_draws(depth):
    g = torch.Generator().manual_seed(depth)
    container = DeepGrid(GRID, depth=depth, genotype_dim=3)
    state, item = {}, 0
    for batch in range(30):
        n = int(torch.randint(1, 3 * depth + 8, (1,), generator=g))
        cells = torch.randint(0, 5, (n,), generator=g).tolist()  # few cells: many overflows
        items = list(range(item, item + n))
        item += n
        # The batched add draws one slot per row first; the oracle uses row j's draw when
        # row j finds its cell full.
        twin = torch.Generator().set_state(g.get_state())
        draws = torch.randint(0, depth, (n,), generator=twin).tolist()
        for cell, it, slot in zip(cells, items, draws):
            state = deep_grid_sequential(state, [(cell, it)], depth, lambda slot=slot: slot)
        result = add_items(container, cells, items, g)
        for cell in range(16):
            assert contents(container, cell) == state.get(cell, []), (batch, cell)
        survivors = {it for members in state.values() for it in members}
        assert result.survived.tolist() == [it in survivors for it in items]
        assert result.inserted.all()


def enumerate_final_states(initial, arrivals, depth):
    """Exact distribution of a cell's final slot tuple, enumerating all replacement draws."""
    overflow = max(0, len(initial) + len(arrivals) - depth)
    distribution = Counter()
    for choice in itertools.product(range(depth), repeat=overflow):
        draws = iter(choice)
        final = deep_grid_sequential({0: initial}, [(0, a) for a in arrivals], depth, lambda: next(draws))
        distribution[tuple(final[0])] += 1
    total = sum(distribution.values())
    return {state: count / total for state, count in distribution.items()}


def sample_final_states(initial, arrivals, depth, replications, seed):
    """Run the same scenario in ``replications`` replications in one batched add."""
    g = torch.Generator().manual_seed(seed)
    container = DeepGrid(GRID, depth=depth, genotype_dim=1, replications=replications)
    reps = torch.arange(replications)
    if initial:
        k = len(initial)
        add_items(container, [0] * (k * replications), initial * replications, g,
                  replication=reps.repeat_interleave(k))
    k = len(arrivals)
    # Interleave the replications' rows at random, each replication's arrivals in order.
    labels = reps.repeat_interleave(k)[torch.randperm(k * replications, generator=g)]
    occurrence = torch.empty_like(labels)
    occurrence[torch.argsort(labels, stable=True)] = torch.arange(k * replications) % k
    items = torch.tensor(arrivals)[occurrence]
    add_items(container, [0] * labels.numel(), items.tolist(), g, replication=labels)
    return Counter(tuple(contents(container, 0, r)) for r in range(replications))


def chi_square_p(observed: Counter, expected: dict, n: int) -> float:
    states = sorted(expected, key=repr)
    assert set(observed) <= set(states), f"impossible states observed: {set(observed) - set(states)}"
    f_obs = [observed.get(s, 0) for s in states]
    f_exp = [expected[s] * n for s in states]
    if len(states) == 1:
        return 1.0
    return stats.chisquare(f_obs, f_exp).pvalue


@pytest.mark.parametrize("depth,initial,arrivals", [
    (1, [], [10, 11, 12]),
    (2, [1], [10, 11, 12]),
    (2, [1, 2], [10, 11]),
    (3, [1, 2], [10, 11, 12, 13]),
])
def test_batched_add_is_distributed_like_sequential_adds(depth, initial, arrivals):
    expected = enumerate_final_states(initial, arrivals, depth)
    n = 6000
    observed = sample_final_states(initial, arrivals, depth, n, seed=depth * 100 + len(arrivals))
    assert sum(observed.values()) == n
    assert chi_square_p(observed, expected, n) > 1e-3


def test_chi_square_detects_a_wrong_rule():
    # Power check: the same statistic rejects a plausible wrong batched rule (arrivals
    # applied newest first), so the distribution tests above can fail.
    depth, initial, arrivals = 2, [1], [10, 11, 12]
    wrong = enumerate_final_states(initial, arrivals[::-1], depth)
    observed = sample_final_states(initial, arrivals, depth, 6000, seed=7)
    states = set(wrong) | set(observed)
    f_obs = [observed.get(s, 0) for s in states]
    f_exp = [wrong.get(s, 1e-9) * 6000 for s in states]
    f_exp = [f * 6000 / sum(f_exp) for f in f_exp]
    assert stats.chisquare(f_obs, f_exp).pvalue < 1e-6


def test_depth_50_survivors_match_the_exact_distribution():
    depth, initial, arrivals = 50, list(range(100, 148)), [10, 11, 12, 13, 14]  # 2 appends, 3 overflows
    exact = Counter()
    for choice in itertools.product(range(depth), repeat=3):
        draws = iter(choice)
        final = deep_grid_sequential({0: initial}, [(0, a) for a in arrivals], depth, lambda: next(draws))
        exact[frozenset(a for a in arrivals if a in final[0])] += 1
    total = sum(exact.values())
    expected = {k: v / total for k, v in exact.items()}
    n = 4000
    sampled = sample_final_states(initial, arrivals, depth, n, seed=50)
    observed = Counter()
    for state, count in sampled.items():
        observed[frozenset(a for a in arrivals if a in state)] += count
    # merge categories with tiny expectations to keep the chi-square valid
    small = {k for k, p in expected.items() if p * n < 5}
    exp_m, obs_m = Counter(), Counter()
    for k, p in expected.items():
        exp_m["rare" if k in small else k] += p
    for k, count in observed.items():
        obs_m["rare" if k in small else k] += count
    assert chi_square_p(obs_m, exp_m, n) > 1e-3


def test_rules_that_must_hold_in_every_batch():
    g = torch.Generator().manual_seed(11)
    depth = 3
    container = DeepGrid(GRID, depth=depth, genotype_dim=1)
    add_items(container, [0, 0], [1, 2], g)  # cell 0 has a free slot
    # Nothing is overwritten while a slot is free: the first newcomer takes slot 2.
    add_items(container, [0], [3], g)
    assert contents(container, 0) == [1, 2, 3]
    for trial in range(50):
        items = list(range(1000 + 10 * trial, 1000 + 10 * trial + 7))  # 7 > D arrivals in one batch
        result = add_items(container, [0] * 7, items, g)
        assert items[-1] in contents(container, 0)  # the last arrival always survives
        assert result.survived[-1]
        assert int(container.counts[0]) == depth
        assert sum(result.survived.tolist()) == len(set(contents(container, 0)) & set(items))


def test_invalid_rows_are_rejected_counted_and_never_written():
    g = torch.Generator().manual_seed(5)
    container = DeepGrid(GRID, depth=2, genotype_dim=2)
    geno = torch.rand(6, 2, generator=g)
    fitness = torch.tensor([0.1, float("nan"), 0.3, float("inf"), 0.5, 0.6])
    bd = torch.tensor([[0.1, 0.1], [0.1, 0.1], [1.5, 0.1], [0.1, 0.1], [0.1, float("nan")], [0.1, 0.1]])
    geno[5, 0] = float("nan")
    before = container.state_dict()
    result = container.add(geno, fitness, bd, generator=g)
    assert result.rejected.tolist() == [False, True, True, True, True, True]
    assert int(container.num_rejected) == 5
    assert container.counts.sum() == 1 and contents(container, 0) == [0]
    assert torch.isfinite(container.fitness[0, 0])
    assert torch.isnan(container.fitness.view(-1)[1:]).all()
    assert not torch.equal(before["tensors"]["counts"], container.state_dict()["tensors"]["counts"])


def test_bad_batches_raise_clear_errors_and_leave_the_container_unchanged():
    container = DeepGrid(GRID, depth=2, genotype_dim=3)
    good = (torch.rand(4, 3), torch.rand(4), torch.rand(4, 2))
    container.add(*good)
    state = container.state_dict()
    cases = [
        ((torch.rand(4, 2), torch.rand(4), torch.rand(4, 2)), ValueError, r"genotypes must have shape \(4, 3\)"),
        ((torch.rand(4, 3), torch.rand(4, 1), torch.rand(4, 2)), ValueError, "fitness must have shape"),
        ((torch.rand(4, 3), torch.rand(4), torch.rand(4, 3)), ValueError, "descriptors must have shape"),
        ((torch.rand(4, 3), torch.ones(4, dtype=torch.long), torch.rand(4, 2)), TypeError, "floating point"),
        (([[0.0] * 2] * 4, torch.rand(4), torch.rand(4, 2)), ValueError, r"genotypes must have shape \(4, 3\)"),
    ]
    for args, error, message in cases:
        with pytest.raises(error, match=message):
            container.add(*args)
    with pytest.raises(ValueError, match="replication"):
        container.add(*good, replication=torch.zeros(4, dtype=torch.long))
    batched = DeepGrid(GRID, depth=2, genotype_dim=3, replications=2)
    with pytest.raises(ValueError, match="replication"):
        batched.add(*good)
    with pytest.raises(ValueError, match=r"\[0, 2\)"):
        batched.add(*good, replication=torch.tensor([0, 1, 2, 0]))
    assert batched.counts.sum() == 0
    after = container.state_dict()
    for k in state["tensors"]:
        assert identical(state["tensors"][k], after["tensors"][k])


def test_replications_are_isolated():
    g = torch.Generator().manual_seed(2)
    container = DeepGrid(GRID, depth=3, genotype_dim=1, replications=3)
    add_items(container, [0, 1, 2, 0], [1, 2, 3, 4], g, replication=torch.tensor([0, 0, 0, 2]))
    assert container.counts[1].sum() == 0
    assert contents(container, 0, 0) == [1] and contents(container, 0, 2) == [4]
    assert container.num_filled.tolist() == [3, 0, 1]


def test_state_dict_round_trip_and_refusals():
    g = torch.Generator().manual_seed(4)
    container = DeepGrid(GRID, depth=3, genotype_dim=2, replications=2)
    for _ in range(5):
        container.add(torch.rand(20, 2, generator=g), torch.rand(20, generator=g), torch.rand(20, 2, generator=g),
                      torch.randint(0, 2, (20,), generator=g), generator=g)
    state = container.state_dict()
    copy = DeepGrid.from_state_dict(state)
    for name, tensor in state["tensors"].items():
        assert identical(tensor, copy.state_dict()["tensors"][name])
    with pytest.raises(ValueError, match="does not match"):
        DeepGrid(GRID, depth=4, genotype_dim=2, replications=2).load_state_dict(state)
    broken = {"config": state["config"], "tensors": dict(state["tensors"])}
    broken["tensors"]["counts"] = state["tensors"]["counts"].clone()
    broken["tensors"]["counts"][0] = 9
    with pytest.raises(ValueError, match="counts"):
        copy.load_state_dict(broken)
    broken["tensors"]["counts"] = state["tensors"]["counts"]
    broken["tensors"]["num_filled"] = state["tensors"]["num_filled"] + 1
    with pytest.raises(ValueError, match="num_filled"):
        copy.load_state_dict(broken)
    with pytest.raises(ValueError, match="state_dict"):
        copy.load_state_dict({"tensors": {}})


def test_views_best_and_mean():
    container = DeepGrid(GRID, depth=3, genotype_dim=1)
    g = torch.Generator().manual_seed(0)
    add_items(container, [5, 5, 5, 6], [1, 4, 2, 7], g)
    best = container.best_fitness()
    mean = container.mean_fitness()
    assert best[5] == 4 and best[6] == 7 and torch.isnan(best[0])
    assert mean[5] == pytest.approx(7 / 3) and mean[6] == 7 and torch.isnan(mean[0])
    genotypes, fitness = container.best_members()
    assert genotypes[5, 0] == 4 and fitness[5] == 4
    assert container.filled().sum() == 2 and container.size() == 4


def test_state_with_stale_values_in_empty_slots_is_refused():
    container = DeepGrid(GRID, depth=3, genotype_dim=1)
    add_items(container, [0], [1], torch.Generator().manual_seed(0))
    state = container.state_dict()
    state["tensors"]["fitness"] = state["tensors"]["fitness"].clone()
    state["tensors"]["fitness"][1] = 5.0  # slot 1 of cell 0 is empty
    with pytest.raises(ValueError, match="empty slots NaN"):
        container.load_state_dict(state)


def test_a_batch_on_another_device_is_refused():
    container = DeepGrid(GRID, depth=2, genotype_dim=3)
    meta = torch.device("meta")
    with pytest.raises(ValueError, match="is on meta but the container is on cpu"):
        container.add(torch.zeros(4, 3, device=meta), torch.zeros(4), torch.zeros(4, 2))
    assert container.counts.sum() == 0
