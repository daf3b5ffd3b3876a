"""Metrics of a container: raw QD figures and the paper's corrected-container metrics.

All functions return ``(R,)`` tensors (one value per replication; ``R = 1`` for a lone
container) on the container's device.

Corrected metrics (paper, "Metrics"; REFERENCE.md): every filled cell is re-sampled
``n_repeat`` times with the variant's own in-cell selector, each draw evaluated once with
noise. The cell's quality is the mean fitness, its corrected descriptor the mean
descriptor. Cells then move to the cell of their corrected descriptor (dropped if it is
invalid); when several land in one cell, the highest quality is kept.

The TEVC paper's methodology (Flageat & Cully, "Uncertain Quality-Diversity", 2023;
``uqd_metrics``) re-samples the same way, ``n_reevals`` times (512 there) with the median
instead of the mean, and reads the corrected container as a MAP-Elites archive: its
coverage, QD-score and max fitness; beside them the reproducibility of each elite's
fitness and descriptor, the spread (std) of its re-evaluations, averaged over cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dgtorch.containers.members import elite_slots
from dgtorch.interfaces import ContainerView, Evaluator, Selector
from dgtorch.task import check_evaluator_output

CORRECTED_METRICS = ("correct_bd", "corrected_size", "corrected_quality")
RAW_METRICS = ("coverage", "qd_score", "max_fitness", "size")
UQD_METRICS = ("uqd_coverage", "uqd_qd_score", "uqd_max_fitness", "fitness_reproducibility",
               "descriptor_reproducibility")
STATISTICS = ("mean", "median")


def raw_metrics(container: ContainerView) -> dict[str, torch.Tensor]:
    """Coverage (fraction of cells filled), QD-score (sum over filled cells of the best
    member's stored normalised fitness), max fitness and number of individuals; ``(R,)``."""
    r, c = container.num_replications, container.num_cells
    best = container.best_fitness().reshape(r, c)
    filled = container.filled().reshape(r, c)
    return {
        "coverage": filled.sum(dim=1).to(container.dtype) / c,
        "qd_score": torch.where(filled, best, torch.zeros_like(best)).sum(dim=1),
        "max_fitness": torch.where(filled, best, torch.full_like(best, float("-inf"))).amax(dim=1),
        "size": container.counts.reshape(r, c).sum(dim=1),
    }


@dataclass(frozen=True)
class CellEstimates:
    """Re-sampled cells of a container, flat over replications (F filled cells).

    ``cells (F,)`` flat ids, ``quality (F,)`` mean (or median) fitness, ``descriptors (F, d)``
    mean (or median) descriptor, ``corrected_cells (F,)`` flat id of the cell that
    descriptor maps to (-1 when it is invalid), ``fitness_spread (F,)`` the standard
    deviation of the fitness over the draws and ``descriptor_spread (F,)`` that of each
    descriptor dimension, averaged over the dimensions (population std, as numpy's).
    """

    cells: torch.Tensor
    quality: torch.Tensor
    descriptors: torch.Tensor
    corrected_cells: torch.Tensor
    fitness_spread: torch.Tensor
    descriptor_spread: torch.Tensor


def estimate_cells(container: ContainerView, selector: Selector, evaluator: Evaluator, n_repeat: int = 50,
                   generator: torch.Generator | None = None, replications: torch.Tensor | None = None,
                   chunk_rows: int = 1 << 18, statistic: str = "mean") -> CellEstimates:
    """Draw ``n_repeat`` members of every filled cell with ``selector.in_cell_draws`` and
    evaluate each once; a cell's estimate is the ``statistic`` ("mean", the 2020 paper's,
    or "median", the TEVC paper's, as numpy's) of its draws. Evaluations are made
    ``chunk_rows`` genotypes at a time. ``replications (R,)`` bool restricts the estimate
    to some replications."""
    if n_repeat < 1:
        raise ValueError(f"n_repeat must be >= 1, got {n_repeat}")
    if statistic not in STATISTICS:
        raise ValueError(f"statistic must be one of {STATISTICS}, got {statistic!r}")
    counts = container.flat_counts
    filled = counts > 0
    if replications is not None:
        filled = filled & replications.repeat_interleave(container.num_cells)
    cells = torch.nonzero(filled).squeeze(1)
    quality_parts, descriptor_parts, fitness_spread_parts, descriptor_spread_parts = [], [], [], []  # per chunk
    per_chunk = max(1, chunk_rows // n_repeat)
    for start in range(0, cells.shape[0], per_chunk):
        block = cells[start:start + per_chunk]
        slots = selector.in_cell_draws(container.flat_fitness[block], counts[block], n_repeat, generator)
        repeated = block.repeat_interleave(n_repeat)
        genotypes = container.flat_genotypes(repeated, slots.reshape(-1))
        evaluation = check_evaluator_output(evaluator(genotypes, generator), evaluator, genotypes.shape[0],
                                            container.descriptor_dim)
        f = evaluation.fitness.view(-1, n_repeat)
        bd = evaluation.descriptors.view(-1, n_repeat, container.descriptor_dim)
        ok = evaluation.valid.view(-1, n_repeat)
        centre = f.mean(dim=1) if statistic == "mean" else torch.quantile(f, 0.5, dim=1)
        # An invalid draw (e.g. a dead robot) makes the cell's estimate invalid.
        quality_parts.append(torch.where(ok.all(dim=1), centre, torch.full_like(f[:, 0], float("nan"))))
        descriptor_parts.append(bd.mean(dim=1) if statistic == "mean" else torch.quantile(bd, 0.5, dim=1))
        fitness_spread_parts.append(f.std(dim=1, correction=0))
        descriptor_spread_parts.append(bd.std(dim=1, correction=0).mean(dim=1))
    dtype = container.dtype
    empty = torch.zeros(0, device=counts.device, dtype=dtype)
    quality = torch.cat(quality_parts) if quality_parts else empty
    descriptors = (torch.cat(descriptor_parts) if descriptor_parts else
                   torch.zeros(0, container.descriptor_dim, device=counts.device, dtype=dtype))
    fitness_spread = torch.cat(fitness_spread_parts) if fitness_spread_parts else empty
    descriptor_spread = torch.cat(descriptor_spread_parts) if descriptor_spread_parts else empty
    local = container.grid.index(descriptors)
    replication = cells // container.num_cells
    ok = (local >= 0) & torch.isfinite(quality)
    corrected = torch.where(ok, replication * container.num_cells + local, torch.full_like(local, -1))
    return CellEstimates(cells, quality, descriptors, corrected, fitness_spread, descriptor_spread)


def elite_quality(container: ContainerView, evaluator: Evaluator, n_repeat: int = 50,
                  generator: torch.Generator | None = None, replication: int = 0,
                  chunk_rows: int = 1 << 18) -> torch.Tensor:
    """``(C,)`` each filled cell's best stored member (by its stored, noisy fitness) of
    ``replication``, evaluated ``n_repeat`` times: the mean of its fitness, NaN for empty
    cells or when a draw is invalid. This is the reference's best-individual container; the
    stored fitness alone is the best of the noisy samples (the winner's curse), not quality."""
    slots = elite_slots(container.flat_fitness, container.flat_counts)  # flat: cell * depth + slot
    flat_cells = torch.div(slots, container.depth, rounding_mode="floor")
    mine = torch.div(flat_cells, container.num_cells, rounding_mode="floor") == replication
    flat_cells, slots = flat_cells[mine], slots[mine]
    genotypes = container.flat_genotypes(flat_cells, slots - flat_cells * container.depth)
    cells = flat_cells - replication * container.num_cells
    quality = torch.full((container.num_cells,), float("nan"), dtype=container.dtype, device=genotypes.device)
    per_chunk = max(1, chunk_rows // n_repeat)
    for start in range(0, cells.shape[0], per_chunk):
        block = genotypes[start:start + per_chunk].repeat_interleave(n_repeat, dim=0)
        evaluation = check_evaluator_output(evaluator(block, generator), evaluator, block.shape[0],
                                            container.descriptor_dim)
        fitness = evaluation.fitness.view(-1, n_repeat)
        mean = torch.where(evaluation.valid.view(-1, n_repeat).all(dim=1), fitness.mean(dim=1),
                           torch.full_like(fitness[:, 0], float("nan")))
        quality[cells[start:start + per_chunk]] = mean.to(quality.dtype)
    return quality


def corrected_metrics(container: ContainerView, estimates: CellEstimates) -> dict[str, torch.Tensor]:
    """The paper's three metrics from ``estimate_cells``, ``(R,)`` each.

    ``correct_bd``: cells whose corrected descriptor maps back to their own cell.
    ``corrected_size``: filled cells of the corrected container.
    ``corrected_quality``: sum of the corrected container's qualities.
    """
    r, c = container.num_replications, container.num_cells
    device = estimates.cells.device
    replication = estimates.cells // c
    correct = estimates.corrected_cells == estimates.cells
    correct_bd = torch.zeros(r, dtype=torch.long, device=device).index_add_(0, replication, correct.long())
    corrected = corrected_container(container, estimates)
    landed = torch.isfinite(corrected)
    return {
        "correct_bd": correct_bd,
        "corrected_size": landed.sum(dim=1),
        "corrected_quality": torch.where(landed, corrected, torch.zeros_like(corrected)).sum(dim=1),
    }


def corrected_container(container: ContainerView, estimates: CellEstimates) -> torch.Tensor:
    """``(R, C)`` quality of the corrected container, NaN where no cell landed."""
    r, c = container.num_replications, container.num_cells
    ok = estimates.corrected_cells >= 0
    target = estimates.corrected_cells[ok]
    out = torch.full((r * c,), float("-inf"), device=estimates.quality.device, dtype=estimates.quality.dtype)
    out.scatter_reduce_(0, target, estimates.quality[ok], reduce="amax")
    out = torch.where(torch.isinf(out), torch.full_like(out, float("nan")), out)
    return out.view(r, c)


def all_metrics(container: ContainerView, selector: Selector, evaluator: Evaluator, n_repeat: int = 50,
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Raw and corrected metrics together, ``(R,)`` each."""
    estimates = estimate_cells(container, selector, evaluator, n_repeat, generator)
    return {**raw_metrics(container), **corrected_metrics(container, estimates)}


def uqd_metrics(container: ContainerView, estimates: CellEstimates) -> dict[str, torch.Tensor]:
    """The TEVC paper's metrics from ``estimate_cells(..., n_repeat=512, statistic="median")``,
    ``(R,)`` each: the corrected container (each elite at its re-evaluated descriptor, the
    best where several land) read as an archive, ``uqd_coverage`` (fraction of cells
    filled), ``uqd_qd_score`` (sum of its fitness; normalised fitness, so no offset) and
    ``uqd_max_fitness``; and the reproducibility of the container's elites, the mean over
    its filled cells of ``fitness_reproducibility`` (std of the re-evaluated fitness) and
    ``descriptor_reproducibility`` (std of each descriptor dimension, averaged over them).
    Values of a replication with no filled cell are NaN (coverage and QD-score 0)."""
    r, c = container.num_replications, container.num_cells
    corrected = corrected_container(container, estimates)
    landed = torch.isfinite(corrected)
    replication = estimates.cells // c

    def cell_mean(values: torch.Tensor) -> torch.Tensor:  # over the cells whose spread is finite
        finite = torch.isfinite(values)
        total = torch.zeros(r, dtype=values.dtype, device=values.device).index_add_(
            0, replication, torch.where(finite, values, torch.zeros_like(values)))
        cells = torch.zeros(r, dtype=values.dtype, device=values.device)
        cells.index_add_(0, replication, finite.to(values.dtype))
        return total / cells

    return {
        "uqd_coverage": landed.sum(dim=1).to(corrected.dtype) / c,
        "uqd_qd_score": torch.where(landed, corrected, torch.zeros_like(corrected)).sum(dim=1),
        "uqd_max_fitness": torch.where(landed, corrected, float("-inf")).amax(dim=1).masked_fill(
            ~landed.any(dim=1), float("nan")),
        "fitness_reproducibility": cell_mean(estimates.fitness_spread),
        "descriptor_reproducibility": cell_mean(estimates.descriptor_spread),
    }
