"""Archive-Sampling, Parallel-Adaptive-Sampling and Extract-MAP-Elites: generations against a
plain-Python oracle fed the same samples, the extraction's distribution, budgets,
replications that sit out, and the variants."""

import itertools
import math

import numpy as np
import pytest
import torch
from scipy import stats
from toy_tasks import ReadOutTask

from dgtorch.containers import AdaptiveGrid, ArchiveSamplingGrid, load_container
from dgtorch.grids import CartesianGrid
from dgtorch.interfaces import Container, ContainerView
from dgtorch.noise import NoisyEvaluator
from dgtorch.protocols import ArchiveSampling, ExtractMapElites, ParallelAdaptiveSampling
from dgtorch.task import Evaluation
from dgtorch.variants import build_loop
from tasks.rastrigin import RastriginTask

GRID = CartesianGrid((4, 4), binning="floor")


class Recording:
    """A noisy read-out evaluator (one sample in ``every`` invalid) that keeps what it was
    asked and answered, so the oracle sees the same samples."""

    def __init__(self, every=9, quantum=None):
        task = ReadOutTask()
        task.grid = GRID
        self.inner, self.every, self.calls = NoisyEvaluator(task, 0.1, 0.08), every, []
        self.quantum = quantum  # fitness rounded to multiples of it: ties in the means

    def __call__(self, genotypes, generator=None):
        evaluation = self.inner(genotypes, generator)
        if self.quantum is not None:
            fitness = torch.round(evaluation.fitness / self.quantum) * self.quantum
            evaluation = Evaluation(fitness, evaluation.descriptors, evaluation.valid)
        falls = torch.rand(genotypes.shape[0], generator=generator, device=genotypes.device) < 1 / self.every
        evaluation = Evaluation(evaluation.fitness, evaluation.descriptors, evaluation.valid & ~falls)
        self.calls.append((genotypes.cpu(), Evaluation(evaluation.fitness.cpu(), evaluation.descriptors.cpu(),
                                                       evaluation.valid.cpu())))
        return evaluation


def oracle_generation(state, offspring, call, depth, samples_of, kept_of, extracted_of=None):
    """One generation, one individual at a time. ``state``: replication -> list of members
    (dicts: genotype tuple, n, sum_f, sum_d, cell) in slot order by cell; ``offspring``:
    list of (genotype tuple, replication) in batch order. The members re-sampled are those
    in the evaluator's batch (every member, unless ``extracted_of(rep, offspring
    evaluations)`` says how many); they and the offspring re-enter, and each cell they left
    or aim at is rebuilt from its staying members (first) and them. Returns the new state
    and the evaluations spent per replication."""
    batch, evaluation = call
    by_genotype = {}
    for row, genotype in enumerate(map(tuple, batch.tolist())):
        by_genotype.setdefault(genotype, []).append(row)
    taking_part = {rep for _, rep in offspring}
    spent, new_state = {}, {rep: list(members) for rep, members in state.items()}
    for rep in taking_part:
        members = state.get(rep, [])
        ours = [g for g, r in offspring if r == rep]
        kept = ours[: kept_of(rep, members)]
        assert all(g not in by_genotype for g in ours[len(kept):])  # the others are not evaluated
        for genotype in kept:
            assert len(by_genotype[genotype]) == samples_of(rep, members)
        resampled = [m for m in members if m["genotype"] in by_genotype]
        assert all(len(by_genotype[m["genotype"]]) == 1 for m in resampled)  # one new sample each
        expected = len(members) if extracted_of is None else \
            min(len(members), extracted_of(rep, len(kept) * samples_of(rep, members)))
        assert len(resampled) == expected
        candidates = [dict(m, new=by_genotype[m["genotype"]]) for m in resampled]
        candidates += [{"genotype": g, "n": 0, "sum_f": 0.0, "sum_d": (0.0, 0.0), "new": by_genotype[g]} for g in kept]
        spent[rep] = sum(len(c["new"]) for c in candidates)
        arrivals = []
        for c in candidates:
            rows = c["new"]
            if not all(bool(evaluation.valid[i]) for i in rows):
                continue
            n = c["n"] + len(rows)
            sum_f = c["sum_f"] + sum(float(evaluation.fitness[i].double()) for i in rows)
            sum_d = tuple(c["sum_d"][k] + sum(float(evaluation.descriptors[i, k].double()) for i in rows)
                          for k in range(2))
            cell = int(GRID.index(torch.tensor([[sum_d[0] / n, sum_d[1] / n]], dtype=torch.float64))[0])
            if cell >= 0 and math.isfinite(sum_f):
                arrivals.append({"genotype": c["genotype"], "n": n, "sum_f": sum_f, "sum_d": sum_d, "cell": cell})
        left = {m["cell"] for m in resampled}
        touched = left | {a["cell"] for a in arrivals}
        staying = [m for m in members if m not in resampled]
        cells = {}
        for member in staying + arrivals:  # staying members first, in slot order; ties to the earlier
            cells.setdefault(member["cell"], []).append(member)
        for cell in touched:
            cells[cell] = sorted(cells.get(cell, []), key=lambda m: -m["sum_f"] / m["n"])[:depth]
        new_state[rep] = [m for cell in sorted(cells) for m in cells[cell]]
    return new_state, spent


def container_state(container, r):
    slots = container.occupied_slots()
    members = container.members(slots)
    state = {}
    for i in range(members["samples"].shape[0]):
        rep = int(members["replication"][i])
        state.setdefault(rep, []).append({"genotype": tuple(members["genotypes"][i].tolist()),
                                          "n": int(members["samples"][i]), "sum_f": float(members["sum_fitness"][i]),
                                          "sum_d": tuple(members["sum_descriptors"][i].tolist()),
                                          "cell": int(slots[i]) // container.depth % container.num_cells})
    return {rep: state.get(rep, []) for rep in range(r)}


def run_against_the_oracle(protocol, depth, samples_of, kept_of, generations=12, batch=25, r=2, sit_out=None,
                           extracted_of=None, device="cpu", quantum=None):
    """Generations of ``protocol`` on a grid on ``device`` (its draws from a generator there),
    each checked against ``oracle_generation`` fed the samples it made."""
    container = ArchiveSamplingGrid(GRID, 3, depth=depth, replications=r, device=device)
    evaluator = Recording(quantum=quantum)
    g = torch.Generator(device).manual_seed(depth)
    state = {rep: [] for rep in range(r)}
    for generation in range(generations):
        reps = [rep for rep in range(r) if not (sit_out and generation in sit_out and rep == 1)]
        genotypes = torch.rand(batch * len(reps), 3, generator=g, device=device).cpu() * \
            torch.tensor([0.9, 0.9, 1.1]) - torch.tensor([0.0, 0.0, 0.1])
        replication = torch.tensor(reps).repeat_interleave(batch)
        spent = protocol(container, genotypes.to(device), replication.to(device), evaluator, g)
        offspring = list(zip(map(tuple, genotypes.tolist()), replication.tolist()))
        state, expected_spent = oracle_generation(state, offspring, evaluator.calls[-1], depth, samples_of, kept_of,
                                                  extracted_of)
        assert spent.tolist() == [expected_spent.get(rep, 0) for rep in range(r)], generation
        got = container_state(container, r)
        for rep in range(r):
            assert [(m["genotype"], m["n"], m["cell"]) for m in got[rep]] == \
                [(m["genotype"], m["n"], m["cell"]) for m in state[rep]], (generation, rep)
            for a, b in zip(got[rep], state[rep]):
                assert a["sum_f"] == pytest.approx(b["sum_f"], abs=1e-9)
    return container, state


@pytest.mark.parametrize("depth", [1, 2, 3])
def test_archive_sampling_equals_the_one_at_a_time_rule(depth):
    container, state = run_against_the_oracle(ArchiveSampling(samples=2), depth, lambda rep, members: 2,
                                              lambda rep, members: None, sit_out={4, 5})
    assert max(m["n"] for members in state.values() for m in members) >= 8  # members keep sampling
    assert int(container.num_rejected.sum()) > 0  # offspring with an invalid sample
    best = container.fitness[..., 0]  # the top layer holds the best mean of each cell
    assert bool((best[container.counts > 0] >= container.fitness.nan_to_num(-1e9).amax(-1)[container.counts > 0]).all())


def pas_samples(members, cap):
    counts = [m["n"] for m in members]
    return 1 if not counts else max(1, min(cap, int(np.median(counts))))


def test_parallel_adaptive_sampling_takes_the_median_count_and_fits_the_sampling_size():
    for cap, size in ((4, 60), (50, 200)):  # the median reaches the cap, or moves freely
        check_pas(cap, size)


def check_pas(cap, size):
    protocol = ParallelAdaptiveSampling(max_samples=cap, sampling_size=size)
    used = []

    def kept_of(rep, members):
        n = pas_samples(members, cap)
        used.append(n)
        return max(1, (size - len(members)) // n)

    run_against_the_oracle(protocol, 2, lambda rep, members: pas_samples(members, cap), kept_of, generations=14)
    assert 1 in used and (cap in used if cap < 10 else len(set(used)) > 4)


def test_the_container_is_rebuilt_only_through_the_protocol_and_round_trips():
    container = ArchiveSamplingGrid(GRID, 3, depth=2, replications=2)
    assert isinstance(container, ContainerView) and not isinstance(container, Container)
    assert not hasattr(container, "add")
    with pytest.raises(TypeError, match=r"ArchiveSampling accepts ArchiveSamplingGrid .*; got AdaptiveGrid"):
        ArchiveSampling()(AdaptiveGrid(GRID, 3, depth=2), torch.rand(2, 3), torch.zeros(2, dtype=torch.long),
                          Recording())
    evaluator = Recording()
    ArchiveSampling()(container, torch.rand(40, 3), torch.arange(2).repeat_interleave(20), evaluator,
                      torch.Generator().manual_seed(0))
    again = load_container(container.state_dict())
    assert isinstance(again, ArchiveSamplingGrid) and torch.equal(again.samples, container.samples)
    assert "drift" not in container.config()
    with pytest.raises(TypeError, match="ArchiveSamplingGrid"):
        ArchiveSampling()(object(), torch.rand(2, 3), torch.zeros(2, dtype=torch.long), evaluator)


@pytest.mark.parametrize("algo", ["archive-sampling", "pas", "extract-me"])
def test_the_variants_run_and_stop_at_their_budget(algo):
    loop = build_loop(algo, RastriginTask(), replications=2, seed=0, batch_size=50)
    loop.run(20000)
    assert bool((loop.evaluations >= 20000).all())
    # a generation re-evaluates every member: the overshoot is at most one generation's
    assert int(loop.evaluations.max()) < 20000 + int(loop.container.counts.sum()) + 50 * 8
    assert loop.container.kind == "archive-sampling" and int(loop.container.samples.max()) > 5


@pytest.mark.parametrize("share", [0.25, 0.6])
def test_extract_map_elites_resamples_the_extracted_and_rebuilds_what_they_touch(share):
    protocol = ExtractMapElites(samples=2, extract_share=share)
    extracted = lambda rep, offspring_evaluations: int(share / (1 - share) * offspring_evaluations + 1e-9)  # noqa: E731
    container, state = run_against_the_oracle(protocol, 4, lambda rep, members: 2, lambda rep, members: None,
                                              generations=14, sit_out={6}, extracted_of=extracted)
    counts = [m["n"] for members in state.values() for m in members]
    assert min(counts) == 2 and max(counts) > 4  # some members were extracted again and again


def test_ties_in_mean_fitness_go_to_the_staying_member_then_the_earlier_arrival():
    # Fitness in steps of 0.25 (exact in binary): many means tie, in full and in open cells.
    ties = []
    protocol = ExtractMapElites(samples=2, extract_share=0.25)
    extracted = lambda rep, offspring_evaluations: int(offspring_evaluations / 3 + 1e-9)  # noqa: E731
    container, state = run_against_the_oracle(protocol, 3, lambda rep, members: 2, lambda rep, members: None,
                                              generations=10, extracted_of=extracted, quantum=0.25)
    for members in state.values():
        by_cell = {}
        for m in members:
            by_cell.setdefault(m["cell"], []).append(m["sum_f"] / m["n"])
        ties += [len(means) - len(set(means)) for means in by_cell.values()]
    assert sum(ties) > 5  # the case under test happened
    run_against_the_oracle(ArchiveSampling(samples=1), 2, lambda rep, members: 1, lambda rep, members: None,
                           generations=8, quantum=0.25)


def test_extraction_draws_without_replacement_in_proportion_to_exp_minus_rank():
    # one cell holds three members (ranks 0, 1, 2), another one: weights 1, e^-1, e^-2, 1
    container = ArchiveSamplingGrid(GRID, 3, depth=3)
    genotypes = torch.tensor([[0.1, 0.1, 0.9], [0.1, 0.1, 0.5], [0.1, 0.1, 0.2], [0.9, 0.9, 0.4]])
    ArchiveSampling(samples=1)(container, genotypes, torch.zeros(4, dtype=torch.long), NoisyEvaluator(
        ReadOutTask(), 0.0, 0.0), torch.Generator())
    slots = container.occupied_slots().tolist()
    weights = dict(zip(slots, [1.0, math.exp(-1), math.exp(-2), 1.0]))
    protocol = ExtractMapElites(samples=1, extract_share=2 / 3)  # 2 members for 1 offspring evaluation
    g = torch.Generator().manual_seed(5)
    draws = 8000
    seen = {}
    for _ in range(draws):
        pair = tuple(protocol.resampled_slots(container, torch.tensor([True]), torch.tensor([1]), g).tolist())
        seen[pair] = seen.get(pair, 0) + 1
    expected = {}
    total = sum(weights.values())
    for a, b in itertools.permutations(slots, 2):  # first a, then b among the rest
        p = weights[a] / total * weights[b] / (total - weights[a])
        key = tuple(sorted((a, b)))
        expected[key] = expected.get(key, 0.0) + p
    assert set(seen) <= set(expected)
    keys = sorted(expected)
    observed = [seen.get(k, 0) for k in keys]
    assert stats.chisquare(observed, [expected[k] * draws for k in keys]).pvalue > 1e-3


def test_a_sampling_size_leaves_the_offspring_what_the_re_evaluations_do_not_spend():
    size = 70
    run_against_the_oracle(ArchiveSampling(samples=2, sampling_size=size), 2, lambda rep, members: 2,
                           lambda rep, members: max(1, (size - len(members)) // 2), batch=40)
    for algo, samples in (("deep-grid", 1), ("naive-5", 5), ("me-ls-4", 4), ("archive-sampling", 2),
                          ("extract-me", 2)):
        loop = build_loop(algo, RastriginTask(), replications=2, seed=0, sampling_size=400)
        loop.initialise()
        before = loop.evaluations.clone()
        for _ in range(6):
            loop.step()
        per_generation = (loop.evaluations - before) / 6
        assert bool((per_generation <= 400).all()) and bool((per_generation > 400 - samples).all()), algo
