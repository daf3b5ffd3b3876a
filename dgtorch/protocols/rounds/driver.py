"""The batched torch form of adaptive sampling (any device, any grid): rounds of offspring
run side by side, each on a private copy of the cells it touches, then committed
(``dgtorch.protocols.adaptive`` explains the batching).

Without drift each round runs the earliest pending offspring of every cell, and all of
them commit. With drift it runs the earliest pending offspring of each replication (all at
first, then about twice what the last round committed) and commits, per replication, the
longest arrival-order prefix whose touched cells are pairwise disjoint; the rest run again.
"""

from __future__ import annotations

import torch

from dgtorch.containers.adaptive import AdaptiveGrid
from dgtorch.grouping import first_of_runs, rank_in_runs
from dgtorch.protocols.base import evaluations_per_replication
from dgtorch.protocols.rounds.state import BurstSettings, Round, new_round
from dgtorch.protocols.rounds.step import run_round
from dgtorch.requests import Requests
from dgtorch.types import AdaptiveStats, Offspring


def batched_rounds(settings: BurstSettings, container: AdaptiveGrid, offspring: Offspring,
                   replication: torch.Tensor, seed: int, stats: AdaptiveStats) -> Requests[torch.Tensor]:
    """Insert ``offspring`` (``n`` rows, ``replication (n,)``) in rounds, yielding each
    micro-step's request. Returns the evaluations ``(R,)`` after the first ones;
    ``stats.rounds``: the rounds run."""
    device = container.device
    n = replication.shape[0]
    pending = torch.arange(n, device=device)
    # drift: per replication, how many of the earliest pending offspring to run (about
    # twice what the last round could commit: committing stops at the first conflict)
    window = torch.full((container.num_replications,), n, dtype=torch.long, device=device)
    evals = torch.zeros(container.num_replications, dtype=torch.long, device=device)
    rounds = 0
    while pending.numel():
        rounds += 1
        active = active_jobs(container, offspring, replication, pending, window)
        rnd = new_round(container, seed, settings, offspring.rows(active), replication[active])
        yield from run_round(rnd)
        committed = committable(rnd)
        commit(rnd, committed)
        committed_replication = replication[active][committed]
        window = (2 * torch.bincount(committed_replication, minlength=container.num_replications)).clamp(min=16)
        evals += evaluations_per_replication(committed_replication, rnd.tallies.evals[committed],
                                             container.num_replications)
        done = torch.zeros(n, dtype=torch.bool, device=device)
        done[active[committed]] = True
        pending = pending[~done[pending]]
    stats.rounds = rounds
    return evals


def active_jobs(container: AdaptiveGrid, offspring: Offspring, replication: torch.Tensor, pending: torch.Tensor,
                window: torch.Tensor) -> torch.Tensor:
    """The ``pending (p,)`` offspring a round runs: with drift the first ``window (R,)`` of
    each replication, else the earliest of every cell (all those with no valid cell)."""
    if container.drift:
        rep = replication[pending]
        order = torch.argsort(rep, stable=True)
        rank = torch.empty_like(order)
        rank[order] = rank_in_runs(rep[order])
        return pending[rank < window[rep]]
    cells = offspring.first_cell[pending]
    key = torch.where(cells >= 0, cells, container.scratch_cell + pending)
    earliest = torch.full((int(key.max()) + 1,), replication.shape[0], dtype=torch.long, device=pending.device)
    earliest.scatter_reduce_(0, key, pending, reduce="amin")
    return pending[earliest[key] == pending]


def committable(rnd: Round) -> torch.Tensor:
    """``(J,)`` bool: jobs whose private run equals their sequential run (all without
    drift; with drift, per replication, those before the first that shares a cell with
    an earlier one)."""
    setup, space = rnd.setup, rnd.workspace
    j, device = setup.num_jobs, setup.device
    if not setup.drift:
        return torch.ones(j, dtype=torch.bool, device=device)
    used = torch.arange(space.cells.shape[1], device=device) < space.used[:, None]
    owner = torch.nonzero(used)[:, 0]
    cells = space.cells[used]
    order = torch.argsort(cells * j + owner)  # by cell, then by arrival
    later = ~first_of_runs(cells[order])
    conflict = torch.zeros(j, dtype=torch.bool, device=device)
    conflict[owner[order][later]] = True
    arrival = torch.arange(j, device=device)
    first = torch.full((setup.container.num_replications,), j, dtype=torch.long, device=device)
    first.scatter_reduce_(0, setup.replication, torch.where(conflict, arrival, j), reduce="amin")
    return arrival < first[setup.replication]


def commit(rnd: Round, committed: torch.Tensor) -> None:
    """Write the workspace cells of the ``committed (J,)`` jobs into the shared container,
    and count their rejections."""
    setup, space, col = rnd.setup, rnd.workspace, rnd.setup.col
    store, d, dtype = setup.container.store, setup.depth, setup.container.dtype
    used = (torch.arange(space.cells.shape[1], device=setup.device) < space.used[:, None]) & committed[:, None]
    jobs, slots = torch.nonzero(used, as_tuple=True)
    if jobs.numel():
        cells = space.cells[jobs, slots]
        count = space.counts[jobs, slots]
        rows = space.members[jobs, slots].reshape(-1, col.member)
        index = (cells[:, None] * d + setup.arange_d).reshape(-1)
        occupied = (setup.arange_d < count[:, None]).reshape(-1)
        n = rows[:, col.n]
        safe_n = n.clamp(min=1)
        store.genotypes[index] = rows[:, col.geno].to(dtype)
        store.uids[index] = torch.where(occupied, rows[:, col.uid], -1.0).long()
        store.samples[index] = n.long()
        store.sum_fitness[index] = rows[:, col.sumf]
        store.sum_descriptors[index] = rows[:, col.sumbd]
        store.fitness[index] = torch.where(occupied, rows[:, col.sumf] / safe_n, float("nan")).to(dtype)
        store.descriptors[index] = torch.where(occupied[:, None], rows[:, col.sumbd] / safe_n[:, None], 0.0).to(dtype)
        store.counts[cells] = count
    store.rejected.index_add_(0, setup.replication, torch.where(committed, rnd.tallies.rejected, 0))
