"""The paper's noise model: fitness normalisation, then Gaussian descriptor and fitness noise.

Noise comes from a ``torch.Generator`` (the usual case), or from integer keys: a keyed
draw is a fixed function of its key (a counter-based generator, splitmix64 + Box-Muller),
so the same (individual, sample number) always gets the same noise, whatever order the
samples are computed in. The adaptive-sampling protocols rely on that to process many
offspring at once and still equal the one-at-a-time protocol exactly.
"""

from __future__ import annotations

import math

import torch

from dgtorch.kernels import native_form
from dgtorch.keys import SAMPLE_BITS, key_of, shift_right, splitmix64
from dgtorch.interfaces import Task
from dgtorch.task import Evaluation, check_evaluation

__all__ = ["NoisyEvaluator", "SAMPLE_BITS", "key_of", "keyed_normal", "splitmix64"]


def keyed_normal(keys: torch.Tensor, count: int, dtype=torch.float32) -> torch.Tensor:
    """``(B,)`` int64 keys -> ``(B, count)`` standard normals, a fixed function of each key."""
    pairs = (count + 1) // 2
    u1, angle = box_muller_inputs(keys, pairs)  # (B, pairs) each
    radius = torch.sqrt(-2.0 * torch.log(u1))
    normals = torch.stack([radius * torch.cos(angle), radius * torch.sin(angle)], dim=2).reshape(-1, 2 * pairs)
    return normals[:, :count].to(dtype)


@native_form("keyed_box_muller_inputs", reads=lambda keys, pairs: (keys,))
def box_muller_inputs(keys: torch.Tensor, pairs: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``1 - u`` (in (0, 1]) and the angle ``2 pi u'`` of each key's ``pairs`` uniform pairs
    ``(B, pairs)`` float64: the integer half of ``keyed_normal`` (on a CPU it is most of a
    small batch's cost, hence its native form)."""
    lanes = torch.arange(2 * pairs, device=keys.device, dtype=torch.long)
    bits = splitmix64(keys[:, None] * (2 * pairs + 1) + lanes)
    uniform = shift_right(bits, 11).to(torch.float64) * (1.0 / (1 << 53))  # [0, 1)
    return 1.0 - uniform[:, 0::2], (2 * math.pi) * uniform[:, 1::2]


class NoisyEvaluator:
    """Evaluates genotypes on a task with normalised fitness and the paper's noise.

    ``f_n = (f - min) / (max - min)`` with the task's ``fitness_range``; then
    ``bd = clip(bd + N(0, descriptor_noise^2), 0, 1)``; then ``f_n += N(0, fitness_noise^2)``
    (both figures are standard deviations). With both noises at 0 it is the noise-free
    evaluator. The random draws come from the ``generator`` passed to each call, so a
    run is reproducible from its seed.
    """

    def __init__(self, task: Task, fitness_noise: float = 0.05, descriptor_noise: float = 0.01):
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

    def __call__(self, genotypes: torch.Tensor, generator: torch.Generator | None = None,
                 keys: torch.Tensor | None = None) -> Evaluation:
        """``(B, G)`` genotypes -> ``Evaluation`` with normalised, noisy fitness ``(B,)`` and
        noisy descriptors ``(B, d)``. Rows the task marks invalid or returns non-finite
        values for have ``valid`` False.

        With ``keys (B,)`` (int64) the noise of each row is ``keyed_normal(keys)`` and the
        generator is not used."""
        if genotypes.ndim != 2 or genotypes.shape[1] != self.task.genotype_dim:
            raise ValueError(f"genotypes must have shape (B, {self.task.genotype_dim}), "
                             f"got {tuple(genotypes.shape)}")
        raw = self.task.evaluate(self.task.phenotype(genotypes))
        raw = check_evaluation(raw, genotypes.shape[0], self.task.descriptor_dim, source=self.task.name)
        fitness = (raw.fitness - self.fitness_min) / self.fitness_scale
        descriptors = raw.descriptors
        if keys is not None and self.noisy:
            noise = keyed_normal(keys, descriptors.shape[1] + 1, descriptors.dtype)
            descriptors = torch.clamp(descriptors + self.descriptor_noise * noise[:, 1:], 0.0, 1.0)
            return Evaluation(fitness + self.fitness_noise * noise[:, 0], descriptors, raw.valid)
        if self.descriptor_noise > 0:
            noise = torch.randn(descriptors.shape, generator=generator, device=descriptors.device,
                                dtype=descriptors.dtype)
            descriptors = torch.clamp(descriptors + self.descriptor_noise * noise, 0.0, 1.0)
        if self.fitness_noise > 0:
            noise = torch.randn(fitness.shape, generator=generator, device=fitness.device,
                                dtype=fitness.dtype)
            fitness = fitness + self.fitness_noise * noise
        return Evaluation(fitness, descriptors, raw.valid)
