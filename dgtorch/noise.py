"""The paper's noise model: fitness normalisation, then Gaussian descriptor and fitness noise."""

from __future__ import annotations

import torch

from dgtorch.task import Evaluation, check_evaluation


class NoisyEvaluator:
    """Evaluates genotypes on a task with normalised fitness and the paper's noise.

    ``f_n = (f - min) / (max - min)`` with the task's ``fitness_range``; then
    ``bd = clip(bd + N(0, descriptor_noise^2), 0, 1)``; then ``f_n += N(0, fitness_noise^2)``
    (both figures are standard deviations). With both noises at 0 it is the noise-free
    evaluator. The random draws come from the ``generator`` passed to each call, so a
    run is reproducible from its seed.
    """

    def __init__(self, task, fitness_noise: float = 0.05, descriptor_noise: float = 0.01):
        if fitness_noise < 0 or descriptor_noise < 0:
            raise ValueError("noise standard deviations must be >= 0")
        lo, hi = task.fitness_range
        if not hi > lo:
            raise ValueError(f"task fitness_range must be (min, max) with max > min, got {task.fitness_range}")
        self.task = task
        self.fitness_noise = float(fitness_noise)
        self.descriptor_noise = float(descriptor_noise)
        self.fitness_min, self.fitness_scale = float(lo), float(hi - lo)

    @property
    def noisy(self) -> bool:
        return self.fitness_noise > 0 or self.descriptor_noise > 0

    def config(self) -> dict:
        return {"fitness_noise": self.fitness_noise, "descriptor_noise": self.descriptor_noise}

    def __call__(self, genotypes: torch.Tensor, generator: torch.Generator | None = None) -> Evaluation:
        """``(B, G)`` genotypes -> ``Evaluation`` with normalised, noisy fitness ``(B,)`` and
        noisy descriptors ``(B, d)``. Rows the task marks invalid or returns non-finite
        values for have ``valid`` False."""
        if genotypes.ndim != 2 or genotypes.shape[1] != self.task.genotype_dim:
            raise ValueError(f"genotypes must have shape (B, {self.task.genotype_dim}), "
                             f"got {tuple(genotypes.shape)}")
        raw = self.task.evaluate(self.task.phenotype(genotypes))
        raw = check_evaluation(raw, genotypes.shape[0], self.task.descriptor_dim, source=self.task.name)
        fitness = (raw.fitness - self.fitness_min) / self.fitness_scale
        descriptors = raw.descriptors
        if self.descriptor_noise > 0:
            noise = torch.randn(descriptors.shape, generator=generator, device=descriptors.device,
                                dtype=descriptors.dtype)
            descriptors = torch.clamp(descriptors + self.descriptor_noise * noise, 0.0, 1.0)
        if self.fitness_noise > 0:
            noise = torch.randn(fitness.shape, generator=generator, device=fitness.device,
                                dtype=fitness.dtype)
            fitness = fitness + self.fitness_noise * noise
        return Evaluation(fitness, descriptors, raw.valid)
