"""Evaluation protocols: how a batch of offspring is evaluated and handed to a container.

A protocol is a callable ``protocol(container, genotypes, replication, evaluator, generator)``
returning the number of evaluations it spent per replication, ``(R,)`` long. Every call of
the evaluator on a genotype counts: that is the budget the paper's comparison is run on.
What the evaluator returns is checked (``dgtorch.task.check_evaluator_output``): an
``Evaluation`` of the right shapes and dtypes, else a ``TypeError``/``ValueError`` that says so.
"""

from __future__ import annotations

import torch

from dgtorch.interfaces import Container, Evaluator
from dgtorch.task import Evaluation, check_evaluator_output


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
