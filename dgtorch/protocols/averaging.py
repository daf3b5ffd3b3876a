"""Protocols that evaluate every offspring N times: explicit averaging (the paper's
"Naive-N") and MAP-Elites Low-Spread's sampling, with the row statistics the latter needs.
All N evaluations of a row count against the budget."""

from __future__ import annotations

from typing import cast

import torch

from dgtorch.containers.low_spread import LowSpreadGrid
from dgtorch.interfaces import Container, ContainerView
from dgtorch.protocols.base import (
    PROTOCOLS,
    RequestProtocol,
    check_container,
    evaluations_per_replication,
    insert_evaluated,
)
from dgtorch.protocols.once import SingleEvaluation
from dgtorch.requests import Request, Requests
from dgtorch.task import Evaluation


def evaluate_samples(genotypes: torch.Tensor, samples: int) -> Requests[Evaluation]:
    """``samples`` evaluations of each of ``genotypes (B, G)`` in one request, sample-major
    (row ``k * B + i`` is sample ``k`` of genotype ``i``)."""
    return (yield Request(genotypes.repeat(samples, 1)))


class ExplicitAveraging(RequestProtocol):
    """Evaluate each offspring ``samples`` times; add it with its mean fitness and
    mean descriptor (the paper's "Naive-N"). All ``samples`` evaluations count; a row is
    invalid if any of its evaluations is. Any container with an ``add``."""

    name = "explicit-averaging"
    accepts: tuple[type, ...] = (Container,)

    def __init__(self, samples: int = 50):
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        self.samples = int(samples)

    def requests(self, container: ContainerView, genotypes: torch.Tensor, replication: torch.Tensor,
                 generator: torch.Generator | None = None) -> Requests[torch.Tensor]:
        """Evaluate ``genotypes (B, G)`` ``samples`` times (one request) and add their means
        -> ``(R,)`` evaluations spent."""
        check_container(self, container)
        container = cast(Container, container)  # checked
        n = genotypes.shape[0]
        evaluation = yield from evaluate_samples(genotypes, self.samples)
        fitness = evaluation.fitness.view(self.samples, n).mean(dim=0)
        descriptors = evaluation.descriptors.view(self.samples, n, -1).mean(dim=0)
        valid = evaluation.valid.view(self.samples, n).all(dim=0)
        insert_evaluated(container, genotypes, Evaluation(fitness, descriptors, valid), replication, generator)
        return evaluations_per_replication(replication, self.samples, container.num_replications)

    def config(self) -> dict:
        return {"name": self.name, "samples": self.samples}


class LowSpreadSampling(RequestProtocol):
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
    accepts: tuple[type, ...] = (LowSpreadGrid,)

    def __init__(self, samples: int = 32):
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        self.samples = int(samples)

    def requests(self, container: ContainerView, genotypes: torch.Tensor, replication: torch.Tensor,
                 generator: torch.Generator | None = None) -> Requests[torch.Tensor]:
        """Evaluate ``genotypes (B, G)`` ``samples`` times (one request) and offer them with
        their spread -> ``(R,)`` evaluations spent."""
        check_container(self, container)
        container = cast(LowSpreadGrid, container)  # checked
        n, d = genotypes.shape[0], container.descriptor_dim
        evaluation = yield from evaluate_samples(genotypes, self.samples)
        descriptors = evaluation.descriptors.view(self.samples, n, d).transpose(0, 1)  # (B, samples, d)
        cells = container.grid.index(descriptors.reshape(-1, d)).view(n, self.samples)
        mode = most_frequent(cells)
        fitness = evaluation.fitness.view(self.samples, n).mean(dim=0)
        valid = evaluation.valid.view(self.samples, n).all(dim=0) & (mode >= 0)
        centres = container.grid.centers(device=genotypes.device, dtype=descriptors.dtype)
        cell_descriptors = centres.index_select(0, mode.clamp(min=0))
        rep = replication if container.replications is not None else None
        container.add(genotypes, fitness.masked_fill(~valid, float("nan")), cell_descriptors, rep,
                      generator=generator, spread=mean_pairwise_distance(descriptors))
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


# Every offspring evaluated ``samples`` times (once: SingleEvaluation), and ME-LS's sampling.
PROTOCOLS.register("evaluate", lambda spec, sampling_size: (ExplicitAveraging(spec.samples) if spec.samples > 1
                                                            else SingleEvaluation()))
PROTOCOLS.register("low-spread", lambda spec, sampling_size: LowSpreadSampling(spec.samples))
