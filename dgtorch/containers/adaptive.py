"""The adaptive-sampling container (Justesen et al. 2019): members carry running means.

Each member keeps its number of samples ``n``, the sums of its sampled fitness and
descriptors (``fitness``/``descriptors`` are their means) and a unique id that keys its
noise. Cells are sorted by mean fitness, best first; cells can empty again (a member whose
re-evaluations turn invalid is dropped, a drifting one moves). Inserting needs
re-evaluations, so offspring enter through ``dgtorch.protocols.AdaptiveSampling``: the grid
has no ``add`` and is a ``dgtorch.interfaces.ContainerView``, not an inserting ``Container``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from dgtorch.bounds import BoundsSpec
from dgtorch.containers.base import CellContainer, CellStore, VariantSettings
from dgtorch.containers.members import SampledMember
from dgtorch.interfaces import Grid
from dgtorch.selection import uniform_filled_cells


@dataclass(frozen=True)
class SampledStore(CellStore):
    """``CellStore`` plus the per-member running state of adaptive sampling, flat over
    slots ``(S + 1,)``: ``samples`` (n, long), ``uids`` (long, -1 in empty slots),
    ``sum_fitness`` and ``sum_descriptors (S + 1, d)`` (float64). ``fitness`` and
    ``descriptors`` hold the means."""

    samples: torch.Tensor
    uids: torch.Tensor
    sum_fitness: torch.Tensor
    sum_descriptors: torch.Tensor


class AdaptiveGrid(CellContainer):
    """Cells of up to ``depth`` members sorted by mean fitness (depth 1: adaptive sampling;
    10 with ``drift=True``: adaptive sampling with drifting elites).

    Extra tensors, flat over slots (``R*C*D``): ``samples`` (n), ``sum_fitness`` and
    ``sum_descriptors`` (float64) and ``uids``. ``fitness``/``descriptors`` hold the means.
    """

    kind = "adaptive"
    paper_selector = "elite"  # the best member (adaptive-drift's cells hold several)
    uses_filled_list = False
    member_type = SampledMember

    def __init__(self, grid: Grid, genotype_dim: int, *, depth: int = 1, replications: int | None = None,
                 device: torch.device | str | None = None, dtype: torch.dtype = torch.float32, drift: bool = False,
                 genotype_bounds: BoundsSpec = None, out_of_bounds: str = "reject"):
        self.drift = bool(drift)
        super().__init__(grid, genotype_dim, depth=depth, replications=replications, device=device, dtype=dtype,
                         genotype_bounds=genotype_bounds, out_of_bounds=out_of_bounds)

    @classmethod
    def for_variant(cls, spec: VariantSettings, grid: Grid, genotype_dim: int, replications: int | None = None,
                    device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
                    **genotype_options: Any) -> AdaptiveGrid:
        return cls(grid, genotype_dim, depth=spec.depth, replications=replications, device=device, dtype=dtype,
                   drift=spec.drift, **genotype_options)

    def _extra_allocate(self, device: torch.device) -> None:
        slots = self._fitness.shape[0]
        self._samples = torch.zeros(slots, dtype=torch.long, device=device)
        self._uids = torch.full((slots,), -1, dtype=torch.long, device=device)
        # Sums in float64: means of hundreds of samples stay exact enough to compare.
        self._sum_fitness = torch.zeros(slots, dtype=torch.float64, device=device)
        self._sum_descriptors = torch.zeros(slots, self.descriptor_dim, dtype=torch.float64, device=device)
        self.next_uid = torch.zeros((), dtype=torch.long, device=device)

    def _extra_bytes(self, slots: int, cells: int) -> int:
        return slots * 8 * (3 + self.descriptor_dim) + 8  # samples, uids, sums; next_uid

    @property
    def store(self) -> SampledStore:
        return SampledStore(self._genotypes, self._fitness, self._descriptors, self._counts, self.num_rejected,
                            self.depth, self.num_cells, self._samples, self._uids, self._sum_fitness,
                            self._sum_descriptors)

    @property
    def samples(self) -> torch.Tensor:
        """``(C, D)`` (or ``(R, C, D)``) samples per member (0 in empty slots)."""
        return self._view(self._samples)

    def _extra_member_columns(self, slots: torch.Tensor) -> dict[str, torch.Tensor]:
        """``samples (N,)`` and ``uid (N,)`` (long), ``sum_fitness (N,)`` and
        ``sum_descriptors (N, d)`` (float64) of the members at flat ``slots (N,)``."""
        return {"samples": self._samples.index_select(0, slots), "uid": self._uids.index_select(0, slots),
                "sum_fitness": self._sum_fitness.index_select(0, slots),
                "sum_descriptors": self._sum_descriptors.index_select(0, slots)}

    def random_filled_cells(self, n: int, generator: torch.Generator | None = None
                            ) -> tuple[torch.Tensor, torch.Tensor]:
        # Cells can empty again here, so draw from the counts rather than an append-only list.
        counts = self.flat_counts.view(self.num_replications, self.num_cells)
        return uniform_filled_cells(counts, n, generator)

    def allocate_uids(self, n: int) -> torch.Tensor:
        """``n`` fresh individual ids ``(n,)``: they key each individual's noise."""
        uids = self.next_uid + torch.arange(n, device=self.device)
        self.next_uid += n
        return uids

    def config(self) -> dict:
        return {**super().config(), "drift": self.drift}

    def _state_tensors(self) -> dict[str, torch.Tensor]:
        return {**super()._state_tensors(), "samples": self._samples[:-1], "uids": self._uids[:-1],
                "sum_fitness": self._sum_fitness[:-1], "sum_descriptors": self._sum_descriptors[:-1],
                "next_uid": self.next_uid}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        occupied = self.occupied().reshape(-1)
        if not bool((self._samples[:-1][occupied] >= 1).all()):
            raise ValueError("container state: every member needs at least one sample")
