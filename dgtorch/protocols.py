"""Evaluation protocols: how a batch of offspring is evaluated and handed to a container.

A protocol is a callable ``protocol(container, genotypes, replication, evaluator, generator)``
returning the number of evaluations it spent per replication, ``(R,)`` long. Every call of
the evaluator on a genotype counts: that is the budget the paper's comparison is run on.
What the evaluator returns is checked (``dgtorch.task.check_evaluator_output``): an
``Evaluation`` of the right shapes and dtypes, else a ``TypeError``/``ValueError`` that says so.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, cast

import torch

from dgtorch.interfaces import Container, Evaluator
from dgtorch.task import Evaluation, check_evaluator_output

if TYPE_CHECKING:
    from dgtorch.containers.low_spread import LowSpreadGrid


def evaluations_per_replication(replication: torch.Tensor, per_row: int | torch.Tensor,
                                num_replications: int) -> torch.Tensor:
    """``(B,)`` replication ids -> ``(R,)`` evaluations, ``per_row`` each (int or ``(B,)``)."""
    if isinstance(per_row, int):
        if num_replications == 1:  # a lone run: no need to count rows per replication
            return torch.full((1,), replication.shape[0] * per_row, dtype=torch.long, device=replication.device)
        return torch.bincount(replication, minlength=num_replications) * per_row
    counts = torch.zeros(num_replications, dtype=torch.long, device=replication.device)
    return counts.index_add_(0, replication, per_row.long())


def _insert(container: Container, genotypes, evaluation: Evaluation, replication, generator):
    fitness = evaluation.fitness.masked_fill(~evaluation.valid, float("nan"))
    rep = replication if container.replications is not None else None
    return container.add(genotypes, fitness, evaluation.descriptors, rep, generator=generator)


class SingleEvaluation:
    """Evaluate each offspring once and add it (MAP-Elites, Deep-Grid)."""

    name = "single"

    def __call__(self, container: Container, genotypes: torch.Tensor, replication: torch.Tensor,
                 evaluator: Evaluator, generator: torch.Generator | None = None) -> torch.Tensor:
        evaluation = check_evaluator_output(evaluator(genotypes, generator), evaluator, genotypes.shape[0],
                                            container.descriptor_dim)
        _insert(container, genotypes, evaluation, replication, generator)
        return evaluations_per_replication(replication, 1, container.num_replications)

    def config(self) -> dict:
        return {"name": self.name}


class ExplicitAveraging:
    """Evaluate each offspring ``samples`` times; add it with its mean fitness and
    mean descriptor (the paper's "Naive-N"). All ``samples`` evaluations count; a row is
    invalid if any of its evaluations is."""

    name = "explicit-averaging"

    def __init__(self, samples: int = 50):
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        self.samples = int(samples)

    def __call__(self, container: Container, genotypes: torch.Tensor, replication: torch.Tensor,
                 evaluator: Evaluator, generator: torch.Generator | None = None) -> torch.Tensor:
        n = genotypes.shape[0]
        repeated = genotypes.repeat(self.samples, 1)  # (samples * B, G), sample-major
        evaluation = check_evaluator_output(evaluator(repeated, generator), evaluator, repeated.shape[0],
                                            container.descriptor_dim)
        fitness = evaluation.fitness.view(self.samples, n).mean(dim=0)
        descriptors = evaluation.descriptors.view(self.samples, n, -1).mean(dim=0)
        valid = evaluation.valid.view(self.samples, n).all(dim=0)
        _insert(container, genotypes, Evaluation(fitness, descriptors, valid), replication, generator)
        return evaluations_per_replication(replication, self.samples, container.num_replications)

    def config(self) -> dict:
        return {"name": self.name, "samples": self.samples}


class LowSpreadSampling:
    """MAP-Elites Low-Spread's evaluation (Mace et al., GECCO 2023; QDax's
    ``MELSRepertoire.add`` and ``multi_sample_scoring_function``): evaluate each offspring
    ``samples`` times (default 32); its cell is the most frequent of its samples' cells
    (ties: the lowest cell id; "no cell" counts as a cell and loses the row), its fitness
    the mean of its samples, its spread the mean pairwise Euclidean distance between its
    samples' descriptors (0 for one sample), and its stored descriptor the centre of its
    cell. A row is invalid if any sample is. The row enters a ``LowSpreadGrid`` if it is
    strictly fitter and no more spread than the cell's elite. All ``samples`` evaluations
    count."""

    name = "low-spread"

    def __init__(self, samples: int = 32):
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        self.samples = int(samples)

    def __call__(self, container: Container, genotypes: torch.Tensor, replication: torch.Tensor,
                 evaluator: Evaluator, generator: torch.Generator | None = None) -> torch.Tensor:
        n, d = genotypes.shape[0], container.descriptor_dim
        repeated = genotypes.repeat(self.samples, 1)  # (samples * B, G), sample-major
        evaluation = check_evaluator_output(evaluator(repeated, generator), evaluator, repeated.shape[0], d)
        descriptors = evaluation.descriptors.view(self.samples, n, d).transpose(0, 1)  # (B, samples, d)
        cells = container.grid.index(descriptors.reshape(-1, d)).view(n, self.samples)
        mode = most_frequent(cells)
        fitness = evaluation.fitness.view(self.samples, n).mean(dim=0)
        valid = evaluation.valid.view(self.samples, n).all(dim=0) & (mode >= 0)
        centres = container.grid.centers(device=genotypes.device, dtype=descriptors.dtype)
        cell_descriptors = centres.index_select(0, mode.clamp(min=0))
        rep = replication if container.replications is not None else None
        # the spread is a LowSpreadGrid's own argument (any other kind refuses it)
        cast("LowSpreadGrid", container).add(genotypes, fitness.masked_fill(~valid, float("nan")), cell_descriptors,
                                             rep, generator=generator, spread=mean_pairwise_distance(descriptors))
        return evaluations_per_replication(replication, self.samples, container.num_replications)

    def config(self) -> dict:
        return {"name": self.name, "samples": self.samples}


def most_frequent(values: torch.Tensor) -> torch.Tensor:
    """``(B, S)`` integers -> ``(B,)`` the most frequent value of each row, the smallest
    among equally frequent ones."""
    ordered = values.sort(dim=1).values
    frequency = (ordered[:, :, None] == ordered[:, None, :]).sum(dim=2)  # (B, S): each value's count
    return ordered.gather(1, frequency.argmax(dim=1, keepdim=True)).squeeze(1)  # first maximum: smallest


def mean_pairwise_distance(points: torch.Tensor) -> torch.Tensor:
    """``(B, S, d)`` -> ``(B,)``: the mean Euclidean distance over the ``S (S - 1) / 2``
    pairs of each row's points (0 when ``S`` is 1)."""
    samples = points.shape[1]
    if samples == 1:
        return points.new_zeros(points.shape[0])
    difference = points[:, :, None, :] - points[:, None, :, :]
    distance = difference.pow(2).sum(dim=3).sqrt()  # (B, S, S); exact zeros on the diagonal
    return distance.sum(dim=(1, 2)) / (samples * (samples - 1))
