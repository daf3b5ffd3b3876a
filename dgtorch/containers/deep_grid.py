"""The Deep-Grid container (Flageat & Cully 2020): cells of depth D, no fitness test."""

from __future__ import annotations

import torch

from dgtorch.containers.base import AddResult, CellContainer
from dgtorch.containers.grouping import first_of_runs, rank_in_runs, unpermute
from dgtorch.selection import RouletteSelector


class DeepGrid(CellContainer):
    """A grid whose cells each hold up to ``depth`` individuals.

    ``add`` follows the Deep-Grid rule with no fitness test: a cell with a free slot
    appends the newcomer; a full cell replaces a uniformly random member. A batch is
    processed exactly as if its rows arrived one by one in order (see ``add``).
    ``sample`` draws parents with the paper's selector (uniform filled cell, then
    roulette on ``f - min f`` inside it).

    Tensors (``C = grid.num_cells``; a leading ``R`` with ``replications=R``):
    genotypes ``(C, D, G)``, fitness ``(C, D)``, descriptors ``(C, D, d)``, counts ``(C,)``.
    """

    kind = "deep-grid"

    def __init__(self, grid, depth: int, genotype_dim: int, replications: int | None = None,
                 device=None, dtype: torch.dtype = torch.float32):
        super().__init__(grid, depth, genotype_dim, replications, device, dtype)
        self.selector = RouletteSelector()

    def _extra_allocate(self, device) -> None:
        # Batch-local "latest writer per slot" table, reset after each use (grown on demand).
        self._writer = torch.full((1,), -1, dtype=torch.long, device=device)

    def add(self, genotypes: torch.Tensor, fitness: torch.Tensor, descriptors: torch.Tensor,
            replication: torch.Tensor | None = None,
            generator: torch.Generator | None = None) -> AddResult:
        """Insert a batch: genotypes ``(B, G)``, fitness ``(B,)``, descriptors ``(B, d)``.

        Equivalent to adding the rows one at a time in order: the arrivals to a cell first
        fill its free slots in order, each later arrival replaces a uniformly random slot
        (drawn with ``torch.randint`` from ``generator``, one draw per row of the batch
        whether it is used or not), and when several arrivals hit the same slot the
        latest one is what remains. Rows whose descriptor maps to no cell, or with
        non-finite values, are rejected and counted in ``num_rejected``.

        ``replication (B,)`` gives each row's replication for a container built with
        ``replications=R``.
        """
        replication = self._check_batch(genotypes, fitness, descriptors, replication)
        n, depth = fitness.shape[0], self.depth
        random_slots = torch.randint(0, depth, (n,), generator=generator, device=self.device)
        cells, valid = self._cells_and_validity(genotypes, fitness, descriptors, replication)

        # Sort by cell, arrival order inside a cell: an unstable sort of the unique keys
        # (cell, row) is that order, and about 2.5x faster than a stable sort of the cells.
        position = torch.arange(n, device=self.device)
        order = torch.argsort(cells * n + position)
        # (index_select: several times faster than x[idx] for row gathers on CPU)
        sorted_cells = cells.index_select(0, order)
        sorted_valid = valid.index_select(0, order)
        first = first_of_runs(sorted_cells)
        before = self._counts.index_select(0, sorted_cells)
        slot = before + rank_in_runs(sorted_cells, first)
        slot = torch.where(slot < depth, slot, random_slots.index_select(0, order))

        # Latest arrival per (cell, slot) wins. Positions in sorted order grow with arrival
        # inside a cell, so the winner holds the largest position: a scatter-max on a
        # batch-local key (run number, slot) finds it without a second sort.
        key = (first.cumsum(0) - 1).mul_(depth).add_(slot)
        if self._writer.shape[0] < n * depth:
            self._writer = torch.full((n * depth,), -1, dtype=torch.long, device=self.device)
        self._writer.scatter_reduce_(0, key, position, reduce="amax")
        survived = (self._writer.index_select(0, key) == position) & sorted_valid
        self._writer.index_fill_(0, key, -1)

        target = torch.where(survived, sorted_cells * depth + slot, self.scratch_slot)
        self._write(target, genotypes.index_select(0, order), fitness.index_select(0, order),
                    descriptors.index_select(0, order))
        self._counts.index_add_(0, cells, valid.long())
        self._counts.index_copy_(0, cells, self._counts.index_select(0, cells).clamp_(max=depth))  # scratch stays 0
        self._register_filled(sorted_cells, first & sorted_valid & (before == 0), grouped=True)
        return AddResult(inserted=valid, survived=unpermute(survived, order), rejected=~valid)
