"""What the library expects of a task, and the checks applied to what a task returns.

A task is any object with these attributes (see ``tasks/`` for the benchmark tasks):

- ``name``: short identifier used in logs and checkpoints.
- ``genotype_dim``: G, genotypes live in ``[0, 1]^G``.
- ``descriptor_dim``: d.
- ``fitness_range``: ``(min, max)`` of the raw fitness, used to normalise it to ``[0, 1]``.
- ``grid``: the grid (``CartesianGrid``/``PolarGrid``) its descriptors are binned on.
- ``phenotype(genotypes)``: ``(B, G)`` genotypes in ``[0, 1]`` -> ``(B, P)`` phenotypes.
- ``evaluate(phenotypes)``: ``(B, P)`` -> ``Evaluation`` of raw fitness ``(B,)``,
  descriptors ``(B, d)`` in ``[0, 1]`` and validity ``(B,)``.

Tasks work on the device and dtype of their input. ``dgtorch.interfaces.Task`` is this
contract as a typed protocol (``isinstance(task, Task)`` checks the members exist).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dgtorch.checks import finite, finite_rows


@dataclass(frozen=True)
class Evaluation:
    """One evaluation of a batch: fitness ``(B,)``, descriptors ``(B, d)``, valid ``(B,)`` bool."""

    fitness: torch.Tensor
    descriptors: torch.Tensor
    valid: torch.Tensor

    def __len__(self) -> int:
        return self.fitness.shape[0]


def check_evaluation(evaluation: Evaluation, batch_size: int, descriptor_dim: int,
                     source: str = "task") -> Evaluation:
    """Validate a task's output and fold non-finite values into ``valid``.

    Wrong types or shapes raise a ``ValueError`` naming the culprit; NaN or inf fitness or
    descriptors are not an error: those rows become invalid, and the containers count them
    as rejected.
    """
    if not isinstance(evaluation, Evaluation):
        raise TypeError(f"{source}.evaluate must return an Evaluation, got {type(evaluation).__name__}")
    f, bd, valid = evaluation.fitness, evaluation.descriptors, evaluation.valid
    if not (isinstance(f, torch.Tensor) and f.shape == (batch_size,) and f.is_floating_point()):
        raise ValueError(f"{source} fitness must be a float tensor of shape ({batch_size},), got "
                         f"{_describe(f)}")
    if not (isinstance(bd, torch.Tensor) and bd.shape == (batch_size, descriptor_dim)
            and bd.is_floating_point()):
        raise ValueError(f"{source} descriptors must be a float tensor of shape "
                         f"({batch_size}, {descriptor_dim}), got {_describe(bd)}")
    if not (isinstance(valid, torch.Tensor) and valid.shape == (batch_size,) and valid.dtype == torch.bool):
        raise ValueError(f"{source} validity must be a bool tensor of shape ({batch_size},), got "
                         f"{_describe(valid)}")
    return Evaluation(f, bd, valid & finite(f) & finite_rows(bd))


def _describe(x) -> str:
    if isinstance(x, torch.Tensor):
        return f"{x.dtype} tensor of shape {tuple(x.shape)}"
    return type(x).__name__
