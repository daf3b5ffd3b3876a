"""The MAP-Elites grid: one elite per cell, replaced only by a strictly better newcomer."""

from __future__ import annotations

import torch

from dgtorch import native
from dgtorch.containers.base import AddResult, CellContainer
from dgtorch.selection import EliteSelector


class MapElitesGrid(CellContainer):
    """A depth-1 grid: tensors genotypes ``(C, 1, G)``, fitness ``(C, 1)``, ...

    ``add`` keeps, per cell, the best of the current elite and the batch. That is exactly
    the sequential rule "replace only if strictly better" applied to the rows in order:
    the batch's best row wins its cell (ties go to the earliest row), and it replaces the
    elite only if strictly better. ``sample`` picks a uniform filled cell.
    """

    kind = "map-elites"

    def __init__(self, grid, genotype_dim: int, replications: int | None = None,
                 device=None, dtype: torch.dtype = torch.float32, depth: int = 1):
        if depth != 1:
            raise ValueError("MapElitesGrid has depth 1")
        super().__init__(grid, 1, genotype_dim, replications, device, dtype)
        self.selector = EliteSelector()

    def _extra_allocate(self, device) -> None:
        # Per-cell scratch for the batch's best fitness and its earliest row, kept at their
        # neutral values between calls so each add touches only the rows' cells.
        cells = self._counts.shape[0]
        self._batch_best = torch.full((cells,), float("-inf"), dtype=self.dtype, device=device)
        self._batch_first = torch.full((cells,), torch.iinfo(torch.long).max, dtype=torch.long, device=device)
        self._writer = torch.full((cells,), -1, dtype=torch.int32, device=device)  # native insert's table

    def add(self, genotypes: torch.Tensor, fitness: torch.Tensor, descriptors: torch.Tensor,
            replication: torch.Tensor | None = None,
            generator: torch.Generator | None = None) -> AddResult:
        """Insert a batch: genotypes ``(B, G)``, fitness ``(B,)``, descriptors ``(B, d)``.

        ``generator`` is accepted for a uniform container interface and not used.
        """
        replication = self._check_batch(genotypes, fitness, descriptors, replication)
        if native.usable(self._fitness):
            # The sequential rule in a native loop: the same container as below, bit for bit.
            cells = self._native_cells(descriptors, replication)
            valid, survived, newly_filled = native.map_elites_insert(
                cells, replication, genotypes, fitness, descriptors, counts=self._counts,
                writer=self._writer, store_genotypes=self._genotypes, store_fitness=self._fitness,
                store_descriptors=self._descriptors, rejected=self.num_rejected)
            if bool(newly_filled.any()):
                self._register_filled(cells.clamp(min=0), newly_filled, grouped=False)
            return AddResult(inserted=survived, survived=survived, rejected=~valid)
        cells, valid = self._cells_and_validity(genotypes, fitness, descriptors, replication)
        n = fitness.shape[0]
        key = torch.where(valid, fitness.to(self.dtype), float("-inf"))
        self._batch_best.scatter_reduce_(0, cells, key, reduce="amax")
        best_in_batch = valid & (key == self._batch_best.index_select(0, cells))
        row = torch.arange(n, device=self.device)
        self._batch_first.scatter_reduce_(0, cells, torch.where(best_in_batch, row, n), reduce="amin")
        first_best = best_in_batch & (self._batch_first.index_select(0, cells) == row)
        self._batch_best.index_fill_(0, cells, float("-inf"))
        self._batch_first.index_fill_(0, cells, torch.iinfo(torch.long).max)

        empty = self._counts.index_select(0, cells) == 0
        wins = first_best & (empty | (key > self._fitness.index_select(0, cells)))  # depth 1: slot == cell
        target = torch.where(wins, cells, self.scratch_slot)
        self._write(target, genotypes, fitness, descriptors)
        self._counts.scatter_reduce_(0, cells, wins.long(), reduce="amax")  # scratch stays 0
        self._register_filled(cells, wins & empty, grouped=False)
        return AddResult(inserted=wins, survived=wins, rejected=~valid)
