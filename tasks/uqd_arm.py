"""The UQD benchmark's noisy arm tasks (Flageat & Cully, "Uncertain Quality-Diversity", IEEE
TEVC 2023): the 8-joint planar arm with one of the benchmark's noise types, on a 100 x 100
Cartesian grid of the end effector's position.

Facts from the authors' code (adaptive-intelligent-robotics/Uncertain_Quality_Diversity,
``tasks/uqd_benchmark.py``, ``tasks/arm.py`` and ``configs/config.yaml``; stds as there):

==============================  ===========================================================
noise                           what a sample gets
==============================  ===========================================================
gaussian_fit                    fitness + N(0, 0.1)
gaussian_desc                   descriptor + N(0, 0.03) per dimension
multi_modal_fit                 fitness + N(0, 0.01) with probability 0.85, else N(-1, 0.01)
multi_modal_desc                descriptor + N(0, 0.01) w.p. 0.85, else N(1, 0.01), per dimension
selected_gaussian_params        joint 6 (of 0..7) + N(0, 0.1) on its [0, 1] parameter; fitness 0
gaussian_desc_bi_variance       descriptor + N(0, 0.01) if prod(parameters) >= 0, else N(0, 0.01);
                                fitness 0 (the config's two stds are equal)
gaussian_desc_fitprop_variance  descriptor + N(0, 0.1 (1 - (clip(f, -0.5, 0) + 0.5) / 0.5)) with
                                f the clean fitness; fitness 0
==============================  ===========================================================

The fitness is the benchmark's, minus the standard deviation of the [0, 1] joint parameters
(``ArmTask``'s fitness, in radians, over 2 pi), so that the fitness noise has the
benchmark's scale. Descriptors are clamped into [0, 1]: the benchmark's nearest-centroid
cell of a point off the square is the cell of its clamped projection on this grid. Run it
without the paper's noise on top (``--fitness-noise 0 --descriptor-noise 0``; train.py says
so): the task's own noise is the benchmark's.

The noise is drawn from the loop's generator (``generator=``) or, for adaptive sampling,
from each sample's key (``keys=``; a uniform draw is the normal CDF of a keyed normal).
"""

from __future__ import annotations

import math

import torch

from dgtorch.grids import CartesianGrid
from dgtorch.keys import splitmix64
from dgtorch.noise import PAPER_NOISE, keyed_normal
from dgtorch.task import Evaluation
from tasks.arm import ArmTask

NOISE_TYPES = ("gaussian_fit", "gaussian_desc", "multi_modal_fit", "multi_modal_desc", "selected_gaussian_params",
               "gaussian_desc_bi_variance", "gaussian_desc_fitprop_variance")
NO_FITNESS = ("selected_gaussian_params", "gaussian_desc_bi_variance", "gaussian_desc_fitprop_variance")
_KEY_MIX = 0x55D4_A12C_0FFE_E123  # this task's noise stream among the keyed ones
NOISY_JOINT = 6


class UQDArmTask:
    """The benchmark arm with intrinsic noise ``noise`` (``NOISE_TYPES``); ``dof`` 8."""

    synthetic_noise = PAPER_NOISE  # the paper's benchmark noise, added by the evaluator

    def __init__(self, noise: str = "gaussian_fit", dof: int = 8, device=None):
        if noise not in NOISE_TYPES:
            raise ValueError(f"unknown UQD arm noise {noise!r}; choose from {', '.join(NOISE_TYPES)}")
        self.noise, self.arm = noise, ArmTask(dof=dof, device=device)
        self.name = "uqd-arm"
        self.genotype_dim, self.descriptor_dim = self.arm.genotype_dim, 2
        self.grid = CartesianGrid((100, 100))
        # a range that holds the noisy fitness (normalisation only; nothing is clipped)
        self.fitness_range = {"gaussian_fit": (-0.9, 0.35), "multi_modal_fit": (-1.6, 0.05)}.get(
            noise, (-1.0, 1.0) if noise in NO_FITNESS else (-0.5, 0.0))
        if noise == "selected_gaussian_params" and self.genotype_dim <= NOISY_JOINT:
            raise ValueError(f"selected_gaussian_params puts noise on joint {NOISY_JOINT}: dof must be > {NOISY_JOINT}")

    def config(self) -> dict:
        return {"name": self.name, "noise": self.noise, "dof": self.genotype_dim}

    def phenotype(self, genotypes: torch.Tensor) -> torch.Tensor:
        """The [0, 1] parameters themselves (the arm's angles are made in ``evaluate``)."""
        return genotypes

    def evaluate(self, params: torch.Tensor, *, generator: torch.Generator | None = None,
                 keys: torch.Tensor | None = None) -> Evaluation:
        """``(B, dof)`` parameters -> one noisy sample each (raw fitness, descriptors, valid)."""
        normals = self._normals(params, keys, generator)  # (B, 4): this sample's draws
        if self.noise == "selected_gaussian_params":
            params = params.clone()
            params[:, NOISY_JOINT] = params[:, NOISY_JOINT] + 0.1 * normals[:, 0]
        clean = self.arm.evaluate(self.arm.phenotype(params.clamp(0.0, 1.0)))
        fitness = clean.fitness / (2 * math.pi)  # -std of the [0, 1] parameters
        descriptors = clean.descriptors
        uniform = 0.5 * (1.0 + torch.erf(normals[:, 3] / math.sqrt(2.0)))
        if self.noise == "gaussian_fit":
            fitness = fitness + 0.1 * normals[:, 0]
        elif self.noise == "multi_modal_fit":
            fitness = fitness + torch.where(uniform < 0.85, 0.0, -1.0) + 0.01 * normals[:, 0]
        elif self.noise == "gaussian_desc":
            descriptors = descriptors + 0.03 * normals[:, 1:3]
        elif self.noise == "multi_modal_desc":
            descriptors = descriptors + torch.where(uniform < 0.85, 0.0, 1.0)[:, None] + 0.01 * normals[:, 1:3]
        elif self.noise == "gaussian_desc_bi_variance":
            # the code picks one of two stds by the sign of prod(parameters); the config sets both to 0.01
            descriptors = descriptors + 0.01 * normals[:, 1:3]
        elif self.noise == "gaussian_desc_fitprop_variance":
            scale = 1.0 - (fitness.clamp(-0.5, 0.0) + 0.5) / 0.5
            descriptors = descriptors + 0.1 * scale[:, None] * normals[:, 1:3]
        if self.noise in NO_FITNESS:
            fitness = torch.zeros_like(fitness)
        return Evaluation(fitness, descriptors.clamp(0.0, 1.0), clean.valid)

    def _normals(self, params: torch.Tensor, keys, generator) -> torch.Tensor:
        if keys is not None:
            return keyed_normal(splitmix64(keys ^ _KEY_MIX), 4, params.dtype)
        return torch.randn(params.shape[0], 4, generator=generator, device=params.device, dtype=params.dtype)
