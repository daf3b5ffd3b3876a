"""The plain protocol: every offspring evaluated once and added (MAP-Elites, Deep-Grid)."""

from __future__ import annotations

from typing import cast

import torch

from dgtorch.interfaces import Container, ContainerView, Evaluator
from dgtorch.protocols.base import check_container, evaluations_per_replication, insert_evaluated
from dgtorch.task import check_evaluator_output


class SingleEvaluation:
    """Evaluate each offspring once and add it (MAP-Elites, Deep-Grid); any container with
    an ``add`` (``dgtorch.interfaces.Container``)."""

    name = "single"
    accepts: tuple[type, ...] = (Container,)

    def __call__(self, container: ContainerView, genotypes: torch.Tensor, replication: torch.Tensor,
                 evaluator: Evaluator, generator: torch.Generator | None = None) -> torch.Tensor:
        """Evaluate and add ``genotypes (B, G)`` -> ``(R,)`` evaluations spent (1 per row)."""
        check_container(self, container)
        container = cast(Container, container)  # checked
        evaluation = check_evaluator_output(evaluator(genotypes, generator), evaluator, genotypes.shape[0],
                                            container.descriptor_dim)
        insert_evaluated(container, genotypes, evaluation, replication, generator)
        return evaluations_per_replication(replication, 1, container.num_replications)

    def config(self) -> dict:
        return {"name": self.name}
