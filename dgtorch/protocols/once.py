"""The plain protocol: every offspring evaluated once and added (MAP-Elites, Deep-Grid)."""

from __future__ import annotations

from typing import cast

import torch

from dgtorch.interfaces import Container, ContainerView
from dgtorch.protocols.base import RequestProtocol, check_container, evaluations_per_replication, insert_evaluated
from dgtorch.requests import Request, Requests


class SingleEvaluation(RequestProtocol):
    """Evaluate each offspring once and add it (MAP-Elites, Deep-Grid); any container with
    an ``add`` (``dgtorch.interfaces.Container``)."""

    name = "single"
    accepts: tuple[type, ...] = (Container,)

    def requests(self, container: ContainerView, genotypes: torch.Tensor, replication: torch.Tensor,
                 generator: torch.Generator | None = None) -> Requests[torch.Tensor]:
        """Evaluate (one request) and add ``genotypes (B, G)`` -> ``(R,)`` evaluations spent
        (1 per row)."""
        check_container(self, container)
        container = cast(Container, container)  # checked
        evaluation = yield Request(genotypes)
        insert_evaluated(container, genotypes, evaluation, replication, generator)
        return evaluations_per_replication(replication, 1, container.num_replications)

    def config(self) -> dict:
        return {"name": self.name}
