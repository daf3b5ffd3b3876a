"""The paper's 6-D Rastrigin task with a shifted optimum and a saturating descriptor."""

from __future__ import annotations

import math

import torch

from dgtorch.grids import CartesianGrid
from dgtorch.noise import PAPER_NOISE
from dgtorch.scalars import scalar
from dgtorch.task import Evaluation


class RastriginTask:
    """``f(x) = -10 n - sum_i ((x_i - s)^2 - 10 cos(2 pi (x_i - s)))`` on ``x in [-5.12, 5.12]^n``.

    The optimum 0 sits at ``x_i = s = 2.048`` (the reference code's shift; the paper's
    printed formula omits it). Descriptor: ``clip(x_k / 5.12 + 0.5, 0, 1)`` for the first
    two coordinates, which saturates for ``|x_k| > 2.56``. Grid: 100 x 100 Cartesian,
    rounded to nodes. Raw fitness lies in ``[-450, 0]`` for n = 6 (normalisation range).
    """

    name = "rastrigin"
    synthetic_noise = PAPER_NOISE  # the paper's benchmark noise, added by the evaluator

    def __init__(self, dim: int = 6, shift: float = 2.048, bound: float = 5.12,
                 grid_shape: tuple[int, int] = (100, 100)):
        if dim < 2:
            raise ValueError("Rastrigin needs at least 2 dimensions (two are descriptors)")
        self.genotype_dim = int(dim)
        self.descriptor_dim = 2
        self.shift = float(shift)
        self.bound = float(bound)
        self.fitness_range = (-450.0, 0.0) if dim == 6 else (-75.0 * dim, 0.0)
        self.grid = CartesianGrid(grid_shape, binning="round")

    def config(self) -> dict:
        return {"name": self.name, "dim": self.genotype_dim, "shift": self.shift,
                "bound": self.bound, "grid": self.grid.config()}

    # The arithmetic below is ``-bound + g * (2 bound)``, ``-10 n - sum(z^2 - 10 cos(2 pi z))``
    # and ``clamp(x / bound + 0.5, 0, 1)``, operand for operand: the numbers enter as cached
    # 0-dim tensors (``dgtorch.scalars``) and the temporaries are updated in place, which
    # changes the cost of a small batch, not a bit of the result.
    def phenotype(self, genotypes: torch.Tensor) -> torch.Tensor:
        """``(B, n)`` genotypes in [0, 1] -> ``(B, n)`` points in ``[-bound, bound]``."""
        return (genotypes * scalar(2 * self.bound, genotypes)).add_(scalar(-self.bound, genotypes))

    def evaluate(self, x: torch.Tensor) -> Evaluation:
        """``(B, n)`` points -> raw fitness ``(B,)``, descriptors ``(B, 2)``, all valid."""
        z = x - scalar(self.shift, x)
        waves = (z * scalar(2 * math.pi, x)).cos_().mul_(scalar(10.0, x))
        fitness = torch.rsub((z * z).sub_(waves).sum(dim=1), scalar(-10.0 * self.genotype_dim, x))
        descriptors = (x[:, :2] / scalar(self.bound, x)).add_(scalar(0.5, x)).clamp_(0.0, 1.0)
        valid = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
        return Evaluation(fitness, descriptors, valid)
