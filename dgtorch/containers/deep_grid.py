"""The Deep-Grid container (Flageat & Cully 2020): cells of depth D, no fitness test."""

from __future__ import annotations

import torch

from dgtorch import native
from dgtorch.containers.base import AddResult, CellContainer
from dgtorch.containers.grouping import first_of_runs, rank_in_runs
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
        # "Latest writer per slot" table, at -1 between calls (each add resets what it set).
        self._writer = torch.full((self._fitness.shape[0],), -1, dtype=torch.int32, device=device)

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
        if native.usable(self._fitness):
            return self._add_native(replication, random_slots, genotypes, fitness, descriptors)
        cells, valid = self._cells_and_validity(genotypes, fitness, descriptors, replication)
        position = torch.arange(n, device=self.device)
        before = self._counts.index_select(0, cells)

        # Rows whose cell still has free slots append in arrival order: only they need their
        # rank among the batch's arrivals to their cell (once a run has filled its grid,
        # few do). Sort them by (cell, arrival): an unstable sort of unique keys.
        opening = torch.nonzero(valid & (before < depth)).squeeze(1)
        slot = random_slots
        new = None
        if opening.numel():
            o_cells = cells.index_select(0, opening)
            order = torch.argsort(o_cells * n + opening)
            rows, o_cells = opening.index_select(0, order), o_cells.index_select(0, order)
            first = first_of_runs(o_cells)
            o_before = before.index_select(0, rows)
            o_slot = o_before + rank_in_runs(o_cells, first)
            slot = random_slots.clone().index_copy_(
                0, rows, torch.where(o_slot < depth, o_slot, random_slots.index_select(0, rows)))
            new = (o_cells, first & (o_before == 0))  # first arrivals to empty cells

        # Among arrivals aimed at one slot, the latest wins: a scatter-max of arrival
        # positions on a slot-sized table finds it without sorting.
        target = torch.where(valid, cells * depth + slot, self.scratch_slot)
        stamp = position.to(torch.int32)
        self._writer.scatter_reduce_(0, target, stamp, reduce="amax")
        survived = (self._writer.index_select(0, target) == stamp) & valid
        self._writer.index_fill_(0, target, -1)

        self._write(torch.where(survived, target, self.scratch_slot), genotypes, fitness, descriptors)
        self._counts.index_add_(0, cells, valid.long())
        self._counts.index_copy_(0, cells, self._counts.index_select(0, cells).clamp_(max=depth))  # scratch stays 0
        if new is not None:
            self._register_filled(new[0], new[1], grouped=True)
        return AddResult(inserted=valid, survived=survived, rejected=~valid)

    def _add_native(self, replication, random_slots, genotypes, fitness, descriptors) -> AddResult:
        """``add`` through the native kernel: the same rule on the same random slots, so the
        same container as the torch code above, bit for bit."""
        cells = self._native_cells(descriptors, replication)
        valid, survived, first_arrival = native.deep_grid_insert(
            cells, replication, random_slots, genotypes, fitness, descriptors, depth=self.depth,
            counts=self._counts, writer=self._writer, store_genotypes=self._genotypes,
            store_fitness=self._fitness, store_descriptors=self._descriptors, rejected=self.num_rejected)
        if bool(first_arrival.any()):
            # The torch code registers newly filled cells in ascending flat id order.
            new_cells = cells[first_arrival].sort().values
            self._register_filled(new_cells, torch.ones_like(new_cells, dtype=torch.bool), grouped=True)
        return AddResult(inserted=valid, survived=survived, rejected=~valid)
