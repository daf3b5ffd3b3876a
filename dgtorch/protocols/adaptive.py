"""Adaptive sampling (Justesen et al. 2019), with and without drifting elites, batched.

The protocol inserts one offspring at a time in the reference: it is re-evaluated until it
has as many samples as its cell's best member, the cell's members are re-evaluated whenever
it looks no better than the worst of a full cell, and (with drift) members whose mean
descriptor moves are re-added where they now belong. ``docs/variants.md`` gives the exact
rules; ``tests/qd_oracles.py`` holds them as a sequential program.

Batching. Every sample is keyed by (individual, sample number) (``dgtorch.noise``), so the
same sample always has the same noise, whatever order samples are computed in. Offspring
are run in rounds, many at once, each on a private copy of the cells it touches
(``dgtorch.protocols.rounds``):

- without drift an offspring only ever touches the cell of its first descriptor, so each
  round runs the earliest pending offspring of every cell and all of them commit;
- with drift the cells an offspring touches are only known once it has run: a round runs
  the earliest pending offspring of each replication (all of them at first, then about
  twice what the last round committed), then commits, per replication, the longest
  arrival-order prefix whose touched cells are pairwise disjoint. Those ran exactly as
  they would have one by one; the rest run again (their samples, being keyed, come out
  the same). The commit stops at the first conflict, so with drift a replication advances
  by about sqrt(cells / cells touched) offspring per round: it is the variant that
  batches least within one replication (replications run side by side all the same).

Inside a round offspring advance in lock-step "micro-steps": each takes as many protocol
actions as it can with at most one evaluation call. Runs of plain re-evaluations are taken
in bursts (``first_burst`` samples, doubling up to ``max_burst``) cut at the first sample
that changes the course of the protocol; a burst into a full cell also samples the cell's
members, for the challenge it may end with. Samples past a cut, or for a challenge that
did not happen, are discarded, not counted, and drawn again identically when needed.
Evaluation counts are exact: every sample the sequential protocol takes is counted once.

On a CPU the two protocols have native forms (``dgtorch.kernels``: ``_insert_without_drift``
and ``_insert_with_drift`` below are the torch rules, ``dgtorch/native/adaptive.py`` their C
forms), for any grid; they give the same containers, counts and streams, bit for bit.
"""

from __future__ import annotations

from typing import cast

import torch

from dgtorch.containers.adaptive import AdaptiveGrid
from dgtorch.interfaces import ContainerView
from dgtorch.kernels import native_form
from dgtorch.keys import key_of
from dgtorch.protocols.base import PROTOCOLS, RequestProtocol, check_container, evaluations_per_replication
from dgtorch.protocols.rounds import batched_rounds, evaluate_keyed
from dgtorch.requests import Requests
from dgtorch.types import AdaptiveStats, Offspring


class AdaptiveSampling(RequestProtocol):
    """The insertion protocol of adaptive sampling; ``container`` is an ``AdaptiveGrid``
    (its ``drift`` flag selects the drifting-elites variant).

    ``first_burst``/``max_burst``: how many plain re-evaluations of one offspring are
    computed in one go; ``speculate_challenges``: sample a full cell's members along with a
    burst into it; ``lookahead``: with drift on a CPU (the native kernel), how many of the
    next offspring have their likely samples drawn along with each batch;
    ``optimistic_passes``: with drift on a CPU, how many guessing passes over the whole
    batch gather the samples it needs before the exact run (see
    ``dgtorch.native.adaptive.adaptive_drift_run``); ``backup_cells``: how many cells such
    a pass may edit (None: the kernel's default). All trade discarded evaluations for
    fewer, larger steps; the result is the same either way.

    A call's diagnostics (rounds, optimistic passes) go into the ``AdaptiveStats`` record
    passed as ``stats``, if any; the protocol keeps nothing of a call. Its requests are
    keyed: called, it needs a ``KeyedEvaluator`` (one taking ``keys``).
    """

    name = "adaptive-sampling"
    accepts: tuple[type, ...] = (AdaptiveGrid,)

    def __init__(self, max_burst: int = 64, first_burst: int = 4, speculate_challenges: bool = True,
                 lookahead: int = 64, optimistic_passes: int = 8):
        if not 1 <= first_burst <= max_burst:
            raise ValueError(f"need 1 <= first_burst <= max_burst, got {first_burst} and {max_burst}")
        if lookahead < 0:
            raise ValueError(f"lookahead must be >= 0, got {lookahead}")
        if optimistic_passes < 0:
            raise ValueError(f"optimistic_passes must be >= 0, got {optimistic_passes}")
        self.optimistic_passes = int(optimistic_passes)
        self.backup_cells: int | None = None  # cells an optimistic pass may edit (None: the kernel's default)
        self.max_burst, self.first_burst = int(max_burst), int(first_burst)
        self.speculate_challenges = bool(speculate_challenges)
        self.lookahead = int(lookahead)

    def config(self) -> dict:
        return {"name": self.name, "max_burst": self.max_burst, "first_burst": self.first_burst,
                "speculate_challenges": self.speculate_challenges, "lookahead": self.lookahead,
                "optimistic_passes": self.optimistic_passes}

    def requests(self, container: ContainerView, genotypes: torch.Tensor,
                 replication: torch.Tensor | None, generator: torch.Generator | None = None, *,
                 stats: AdaptiveStats | None = None) -> Requests[torch.Tensor]:
        """Insert ``genotypes (n, G)`` (``replication (n,)``, or None for a container
        without replications), yielding keyed requests (the first samples, then the
        re-evaluations) -> ``(R,)`` evaluations spent; ``stats`` (optional) receives the
        call's diagnostics."""
        check_container(self, container)
        grid = cast(AdaptiveGrid, container)  # checked
        if replication is None:
            replication = torch.zeros(genotypes.shape[0], dtype=torch.long, device=grid.device)
        stats = AdaptiveStats() if stats is None else stats
        stats.rounds, stats.passes = 0, []
        seed = int(torch.randint(-(2 ** 62), 2 ** 62, (1,), generator=generator, device=grid.device).item())
        offspring = yield from first_samples(grid, genotypes, replication, seed)
        evals = evaluations_per_replication(replication, 1, grid.num_replications)
        insert = _insert_with_drift if grid.drift else _insert_without_drift
        return evals + (yield from insert(self, grid, offspring, replication, seed, stats))


def first_samples(container: AdaptiveGrid, genotypes: torch.Tensor, replication: torch.Tensor,
                  seed: int) -> Requests[Offspring]:
    """The offspring ``genotypes (n, G)`` after their first sample (sample 0 of fresh
    uids, one request), with the flat cell of their first descriptor. Raises a
    ``ValueError`` for a cell id the grid should not return."""
    n, device = genotypes.shape[0], container.device
    uids = container.allocate_uids(n)
    first = yield from evaluate_keyed(genotypes, key_of(seed, uids, 0))
    mean_bd = first.descriptors.to(torch.float64)
    local = container.grid.index(mean_bd)
    off = (local < -1) | (local >= container.num_cells)
    if bool(off.any()):
        row = int(torch.nonzero(off)[0, 0])
        raise ValueError(f"the grid returned cell id {int(local[row])} for row {row}, outside "
                         f"[0, {container.num_cells}) and not -1")
    return Offspring(genotypes.to(container.dtype), uids, torch.ones(n, dtype=torch.long, device=device),
                     first.fitness.to(torch.float64), mean_bd, ~first.valid,
                     torch.where(local >= 0, replication * container.num_cells + local, -1))


def _reads(protocol, container: AdaptiveGrid, *rest) -> tuple[torch.Tensor, ...]:
    return (container.store.fitness,)


@native_form("adaptive_advance", reads=_reads)
def _insert_without_drift(protocol: AdaptiveSampling, container: AdaptiveGrid, offspring: Offspring,
                          replication: torch.Tensor, seed: int, stats: AdaptiveStats) -> Requests[torch.Tensor]:
    """Adaptive sampling without drift; on a CPU its native form runs instead (adaptive.c:
    lanes of one cell's offspring, samples requested in batches as the lanes ask for them)."""
    return (yield from batched_rounds(protocol, container, offspring, replication, seed, stats))


@native_form("adaptive_drift_run", reads=_reads)
def _insert_with_drift(protocol: AdaptiveSampling, container: AdaptiveGrid, offspring: Offspring,
                       replication: torch.Tensor, seed: int, stats: AdaptiveStats) -> Requests[torch.Tensor]:
    """Adaptive sampling with drift; on a CPU its native form runs instead (drift.c: the
    sequential program, optimistic passes first)."""
    return (yield from batched_rounds(protocol, container, offspring, replication, seed, stats))


PROTOCOLS.register("adaptive", lambda spec, sampling_size: AdaptiveSampling())
