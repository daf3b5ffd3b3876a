"""Archive-Sampling and Parallel-Adaptive-Sampling (Flageat & Cully, "Uncertain
Quality-Diversity", IEEE TEVC 2023), as evaluation protocols on an ``ArchiveSamplingGrid``.

Each generation, in one evaluator call:

1. every member of the archive is evaluated ``archive_samples`` times (default 1) and
   folded into the running mean of all its samples (fitness and descriptor; a member with
   an invalid new sample is dropped);
2. every offspring is evaluated ``samples`` times; its mean is its first estimate (an
   offspring with an invalid sample is rejected and counted);
3. the archive is rebuilt from the members and the offspring (``ArchiveSamplingGrid.rebuild``):
   each goes to the cell of its mean descriptor, each cell keeps its ``depth`` fittest.

``ParallelAdaptiveSampling`` samples each offspring N times, N the median of the archive's
sample counts (capped at ``max_samples``), and evaluates only as many of the loop's
offspring as a per-generation sampling size leaves after the archive's re-evaluations.

The authors' code (adaptive-intelligent-robotics/Uncertain_Quality_Diversity): the TEVC
era's ``core/archive_sampling.py`` (``_scoring_repertoire_offspring``, the count-weighted
mean without a cap, empty slots masked), ``core/containers/`` (``EvaluationDepthRepertoire.add``:
the top ``depth`` per cell) and ``core/parallel_adaptive_sampling.py`` (``update``: N from
the median count, the batch from the sampling size). Where dgtorch departs from it
(docs/variants.md): only real members are re-evaluated and counted (the reference
re-evaluates and counts every slot, empty ones too), and the mean is not windowed.
"""

from __future__ import annotations

from typing import cast

import torch

from dgtorch.containers.archive import ArchiveSamplingGrid
from dgtorch.grouping import rank_in_runs, unpermute
from dgtorch.interfaces import ContainerView
from dgtorch.protocols.base import PROTOCOLS, RequestProtocol, check_container
from dgtorch.requests import Request, Requests

__all__ = ["ArchiveSampling", "ExtractMapElites", "ParallelAdaptiveSampling"]


class ArchiveSampling(RequestProtocol):
    """Archive-Sampling's generation (module docstring); ``samples`` per offspring
    (default 2, the authors' README), ``archive_samples`` per member and generation.

    ``sampling_size``: the evaluations of one generation per replication (the TEVC paper's
    sampling size). Each replication then evaluates only its first ``(sampling_size -
    its re-evaluations) // samples`` offspring (at least one; the loop's batch is the most,
    so give the loop ``sampling_size // samples`` or more). None: every offspring."""

    name = "archive-sampling"
    accepts: tuple[type, ...] = (ArchiveSamplingGrid,)

    def __init__(self, samples: int = 2, archive_samples: int = 1, sampling_size: int | None = None):
        for label, value in (("samples", samples), ("archive_samples", archive_samples)):
            if int(value) < 1:
                raise ValueError(f"{label} must be >= 1, got {value}")
        if sampling_size is not None and int(sampling_size) < 1:
            raise ValueError(f"sampling_size must be >= 1, got {sampling_size}")
        self.samples, self.archive_samples = int(samples), int(archive_samples)
        self.sampling_size = None if sampling_size is None else int(sampling_size)

    def config(self) -> dict:
        return {"name": self.name, "samples": self.samples, "archive_samples": self.archive_samples,
                "sampling_size": self.sampling_size}

    def offspring_samples(self, container: ArchiveSamplingGrid) -> torch.Tensor:
        """``(R,)`` samples per offspring of each replication this generation."""
        return torch.full((container.num_replications,), self.samples, dtype=torch.long, device=container.device)

    def reevaluations(self, container: ArchiveSamplingGrid) -> torch.Tensor:
        """``(R,)`` evaluations of the archive this generation (every member's here)."""
        return container.flat_counts.view(container.num_replications, -1).sum(dim=1) * self.archive_samples

    def offspring_kept(self, container: ArchiveSamplingGrid, replication: torch.Tensor,
                       samples: torch.Tensor) -> torch.Tensor:
        """``(B,)`` bool: which of the loop's offspring are evaluated, each replication's
        first ``(sampling_size - re-evaluations) // samples`` (all without a sampling size)."""
        if self.sampling_size is None:
            return torch.ones_like(replication, dtype=torch.bool)
        room = ((self.sampling_size - self.reevaluations(container)) // samples).clamp(min=1)  # (R,)
        order = torch.sort(replication, stable=True).indices
        rank = unpermute(rank_in_runs(replication.index_select(0, order)), order)  # place among its replication's
        return rank < room.index_select(0, replication)

    def resampled_slots(self, container: ArchiveSamplingGrid, taking_part: torch.Tensor,
                        offspring: torch.Tensor, generator) -> torch.Tensor:
        """Flat slots ``(M,)`` of the members that get new samples this generation (every
        member of the replications ``taking_part (R,)`` here), given each replication's
        offspring evaluations ``offspring (R,)``."""
        return container.occupied_slots(taking_part)

    def requests(self, container: ContainerView, genotypes: torch.Tensor, replication: torch.Tensor,
                 generator: torch.Generator | None = None) -> Requests[torch.Tensor]:
        """One generation: re-sample the archive and evaluate the offspring ``genotypes (B,
        G)`` (``replication (B,)``) in one request, rebuild -> ``(R,)`` evaluations spent."""
        check_container(self, container)
        container = cast(ArchiveSamplingGrid, container)  # checked
        r, device = container.num_replications, genotypes.device
        if container.replications is None:
            replication = torch.zeros_like(replication)
        # Replications that sit this generation out (they reached the budget) spend nothing.
        taking_part = torch.bincount(replication, minlength=r) > 0
        per_replication = self.offspring_samples(container)
        kept = self.offspring_kept(container, replication, per_replication)
        genotypes, replication = genotypes[kept].to(container.dtype), replication[kept]
        offspring_samples = per_replication.index_select(0, replication)
        offspring_evaluations = torch.zeros(r, dtype=torch.long, device=device).index_add_(0, replication,
                                                                                          offspring_samples)
        leaving = self.resampled_slots(container, taking_part, offspring_evaluations, generator)
        members = container.members(leaving)
        m, b = leaving.shape[0], genotypes.shape[0]
        per_row = torch.cat([torch.full((m,), self.archive_samples, dtype=torch.long, device=device),
                             offspring_samples])
        row_of = torch.repeat_interleave(torch.arange(m + b, device=device), per_row)  # samples row by row
        batch = torch.cat([members["genotypes"], genotypes]).index_select(0, row_of)
        evaluation = yield Request(batch)
        sums = _sums(evaluation, row_of, m + b)
        ok = sums["valid"]
        container.store.rejected.index_add_(0, replication, (~ok[m:]).long())
        d = container.descriptor_dim
        candidates = {
            "genotypes": torch.cat([members["genotypes"], genotypes])[ok],
            "samples": (torch.cat([members["samples"], torch.zeros(b, dtype=torch.long, device=device)]) + per_row)[ok],
            "uids": torch.cat([members["uids"], torch.full((b,), -1, dtype=torch.long, device=device)])[ok],
            "sum_fitness": (torch.cat([members["sum_fitness"], sums["fitness"].new_zeros(b)]) + sums["fitness"])[ok],
            "sum_descriptors": (torch.cat([members["sum_descriptors"], sums["descriptors"].new_zeros(b, d)])
                                + sums["descriptors"])[ok],
            "replication": torch.cat([members["replication"], replication])[ok],
        }
        fresh = candidates["uids"] < 0
        candidates["uids"][fresh] = container.allocate_uids(int(fresh.sum()))
        container.reinsert(candidates, leaving)
        spent = torch.zeros(r, dtype=torch.long, device=device)
        return spent.index_add_(0, torch.cat([members["replication"], replication]), per_row)


def _sums(evaluation, row_of: torch.Tensor, rows: int) -> dict[str, torch.Tensor]:
    """Evaluations of samples ``row_of (S,)`` -> per row the float64 sums of fitness
    ``(rows,)`` and descriptors ``(rows, d)`` over its samples, and whether all were valid
    (and finite)."""
    fitness, descriptors = evaluation.fitness.double(), evaluation.descriptors.double()
    valid = evaluation.valid & torch.isfinite(fitness) & torch.isfinite(descriptors).all(dim=1)
    invalid = torch.zeros(rows, dtype=torch.long, device=row_of.device).index_add_(0, row_of, (~valid).long())
    return {"fitness": fitness.new_zeros(rows).index_add_(0, row_of, fitness.masked_fill(~valid, 0.0)),
            "descriptors": descriptors.new_zeros(rows, descriptors.shape[1]).index_add_(
                0, row_of, descriptors.masked_fill(~valid[:, None], 0.0)),
            "valid": invalid == 0}


class ParallelAdaptiveSampling(ArchiveSampling):
    """Archive-Sampling whose offspring get N samples, N the median of the sample counts
    of their replication's members (rounded down as ``int(numpy.median)``, at least 1, at
    most ``max_samples``; 1 for an empty archive), and of which each replication evaluates
    only its first ``(sampling_size - its members' re-evaluations) // N`` (at least 1; the
    loop's batch is the most). ``sampling_size``: evaluations of one generation per
    replication (None: every offspring, the loop's batch)."""

    name = "parallel-adaptive-sampling"

    def __init__(self, max_samples: int = 8, sampling_size: int | None = None):
        super().__init__(samples=1, archive_samples=1, sampling_size=sampling_size)
        if int(max_samples) < 1:
            raise ValueError(f"max_samples must be >= 1, got {max_samples}")
        self.max_samples = int(max_samples)

    def config(self) -> dict:
        return {"name": self.name, "max_samples": self.max_samples, "sampling_size": self.sampling_size}

    def offspring_samples(self, container: ArchiveSamplingGrid) -> torch.Tensor:
        r = container.num_replications
        slots = container.occupied_slots()
        counts, replication = container.samples.reshape(-1).index_select(0, slots), container.replication_of(slots)
        if counts.numel() == 0:
            return torch.ones(r, dtype=torch.long, device=container.device)
        order = torch.sort(replication * (counts.max() + 1) + counts).indices
        size = torch.bincount(replication, minlength=r)
        start = torch.cumsum(size, 0) - size
        ranked = counts.index_select(0, order)
        low = ranked.index_select(0, (start + (size - 1).clamp(min=0) // 2).clamp(max=ranked.numel() - 1))
        high = ranked.index_select(0, (start + size // 2).clamp(max=ranked.numel() - 1))
        median = torch.where(size > 0, (low + high) // 2, 1)
        return median.clamp(min=1, max=self.max_samples)



class ExtractMapElites(ArchiveSampling):
    """Extract-MAP-Elites (Flageat et al., 2025; the authors' ``core/extract_map_elites.py``
    and ``extract_prop`` in ``core/containers/archive_sampling_repertoire.py``): deep cells
    (depth 8), ``samples`` (2) per offspring, and instead of the whole archive a share of
    each generation's evaluations re-samples members *extracted* from it: each member's
    weight is ``exp(-rank)``, its rank in its cell (0: the best), and
    ``floor(extract_share / (1 - extract_share) * offspring evaluations)`` members of each
    replication are drawn without replacement in proportion to their weights (all of them
    if it has fewer). They get ``archive_samples`` (1) new samples each, and the cells are
    rebuilt from every member and offspring, as Archive-Sampling's; members not extracted
    keep their estimates. The reference's sampling size of 4096 with a share of 0.25
    extracts 1024 members next to 1536 offspring x 2 samples: the same ratio. With a
    ``sampling_size`` S, as there: ``min(floor(S * extract_share), extract_cap)`` members
    (cap 2048) and ``(S - those) // samples`` offspring."""

    name = "extract-map-elites"

    def __init__(self, samples: int = 2, extract_share: float = 0.25, archive_samples: int = 1,
                 sampling_size: int | None = None, extract_cap: int = 2048):
        super().__init__(samples=samples, archive_samples=archive_samples, sampling_size=sampling_size)
        if not 0.0 <= float(extract_share) < 1.0:
            raise ValueError(f"extract_share must be in [0, 1), got {extract_share}")
        self.extract_share, self.extract_cap = float(extract_share), int(extract_cap)

    def config(self) -> dict:
        return {**super().config(), "name": self.name, "extract_share": self.extract_share,
                "extract_cap": self.extract_cap}

    def extracted_under_size(self) -> int:
        """Members extracted per replication under the sampling size (the reference's rule)."""
        assert self.sampling_size is not None  # only asked with a sampling size
        return min(int(self.sampling_size * self.extract_share + 1e-9), self.extract_cap) // self.archive_samples

    def reevaluations(self, container: ArchiveSamplingGrid) -> torch.Tensor:
        members = super().reevaluations(container) // self.archive_samples
        return members.clamp(max=self.extracted_under_size()) * self.archive_samples

    def extracted_count(self, offspring_evaluations: torch.Tensor) -> torch.Tensor:
        """``(R,)`` members extracted per replication, given its offspring evaluations ``(R,)``."""
        if self.sampling_size is not None:
            return torch.full_like(offspring_evaluations, self.extracted_under_size())
        share = self.extract_share / (1.0 - self.extract_share)
        return torch.floor(offspring_evaluations.double() * share + 1e-9).long()

    def resampled_slots(self, container: ArchiveSamplingGrid, taking_part: torch.Tensor,
                        offspring: torch.Tensor, generator) -> torch.Tensor:
        r, depth = container.num_replications, container.depth
        count = self.extracted_count(offspring).masked_fill(~taking_part, 0)
        most = int(count.max())
        if most == 0:
            return torch.zeros(0, dtype=torch.long, device=container.device)
        counts = container.flat_counts.view(r, -1, 1)  # (R, C, 1)
        rank = torch.arange(depth, device=counts.device)  # a member's rank in its cell is its slot
        # Gumbel top-k: the k largest of log(weight) + Gumbel noise are a draw of k without
        # replacement, each next one in proportion to the weights left (Vieira 2014).
        uniform = torch.rand(counts.shape[0], counts.shape[1], depth, generator=generator, device=counts.device)
        keys = (-torch.log(-torch.log(uniform.clamp_(min=1e-30)))).sub_(rank)  # log(exp(-rank)) + Gumbel
        keys = keys.masked_fill_(rank >= counts, float("-inf")).view(r, -1)  # (R, C*D)
        top = torch.topk(keys, min(most, keys.shape[1]), dim=1)  # sorted: the first count[r] of row r
        wanted = torch.isfinite(top.values) & (torch.arange(top.values.shape[1], device=keys.device) < count[:, None])
        chosen = (top.indices + torch.arange(r, device=keys.device)[:, None] * keys.shape[1])[wanted]
        return torch.sort(chosen).values


PROTOCOLS.register("archive-sampling",
                   lambda spec, sampling_size: ArchiveSampling(spec.samples, sampling_size=sampling_size))
PROTOCOLS.register("pas",
                   lambda spec, sampling_size: ParallelAdaptiveSampling(spec.samples, sampling_size=sampling_size))
PROTOCOLS.register("extract-me",
                   lambda spec, sampling_size: ExtractMapElites(spec.samples, sampling_size=sampling_size))
