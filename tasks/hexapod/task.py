"""The paper's omnidirectional hexapod task: walk to every point around the start along
circular arcs.

Descriptor: final base (x, y) in the initial base frame, ``clip((x, y) + 0.5, 0, 1)``.
Fitness: ``-|wrap(beta - yaw)|``, the gap between the final heading (z of the XYZ Euler
angles, rounded to 0.01) and the tangent ``beta`` of the circle through the start (tangent
to the initial heading) and the final position. Dead (invalid) when |x| or |y| > 1.5 m.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from dgtorch.grids import PolarGrid
from dgtorch.noise import PAPER_NOISE
from dgtorch.task import Evaluation
from tasks.hexapod.contact import DEFAULT_CONTACT, contact_settings
from tasks.hexapod.controller import GENOTYPE_DIM, check_params, round_genes
from tasks.hexapod.pool import SimulatorPool

DEAD_DISTANCE = 1.5


def round_half_away(x: torch.Tensor, decimals: int = 2) -> torch.Tensor:
    """C's ``round`` at ``decimals`` places (half away from zero)."""
    scale = 10.0 ** decimals
    return torch.sign(x) * torch.floor(torch.abs(x) * scale + 0.5) / scale


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angles to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def arc_angle(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``(B,)`` final positions -> ``(B,)`` heading ``beta`` of the circular arc from the origin
    (tangent to +x there) to (x, y): ``B = |p| / 2``, ``alpha = atan2(y, x)``,
    ``A = B / cos(alpha)``, ``beta = atan2(y, x - A)``, minus pi when x < 0, wrapped."""
    half = 0.5 * torch.sqrt(x * x + y * y)
    alpha = torch.atan2(y, x)
    a = half / torch.cos(alpha)
    beta = torch.atan2(y, x - a)
    beta = torch.where(x < 0, beta - math.pi, beta)
    return wrap_angle(beta)


def arc_fitness(x: torch.Tensor, y: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """``-|wrap(beta - round(yaw, 2))|`` in [-pi, 0], ``(B,)``."""
    return -torch.abs(wrap_angle(arc_angle(x, y) - round_half_away(yaw, 2)))


def outcome(pose: torch.Tensor) -> Evaluation:
    """``(B, >= 4)`` final poses (x, y, z, yaw, ...) -> raw ``Evaluation``."""
    x, y, yaw = pose[:, 0], pose[:, 1], pose[:, 3]
    descriptors = torch.clamp(torch.stack([x, y], 1) + 0.5, 0.0, 1.0)
    alive = (torch.abs(x) <= DEAD_DISTANCE) & (torch.abs(y) <= DEAD_DISTANCE)
    finite = torch.isfinite(pose[:, :4]).all(1)
    return Evaluation(arc_fitness(x, y, yaw), descriptors, alive & finite)


class HexapodTask:
    """The hexapod task with a batched torch simulator (default), its native C port, or DART.

    ``contact`` (torch and native): the contact model, a name of ``contact.CONTACT_MODELS``
    (default ``dart-pivoting``, the closest to DART); ``model_options`` may override its
    settings.
    ``backend="torch"``: ``TorchHexapodSimulator`` on the input's device (``model_options``
    go to it: friction, iterations, passes, compute_dtype, compile, ...); with ``workers=N``
    (N > 0) it runs in N single-threaded CPU processes instead (``TorchPool``: on a CPU,
    faster than intra-op threads), outputs back on the input's device.
    ``backend="native"``: ``NativeHexapodSimulator``, the same model and step in C on the
    CPU, float64 (``model_options``: friction, iterations, passes, ...); ``workers``: its
    threads (default, or 0: the CPU cores this process may use); outputs on the input's
    device in its dtype.
    ``backend="dart"``: a persistent pool of ``workers`` DART processes (default: all CPU
    cores); numpy in, tensors out on the input's device. ``device`` only sets where ``evaluate`` puts outputs when it
    is given non-tensor input; tensors keep their own device.
    """

    name = "hexapod"
    genotype_dim = GENOTYPE_DIM
    descriptor_dim = 2
    fitness_range = (-4.2, 0.0)
    synthetic_noise = PAPER_NOISE  # the paper's benchmark noise, added by the evaluator
    # Default metric points over a run (train.py --metrics-every overrides): one point
    # re-evaluates every filled cell 50 times, ~10^5 simulations once the grid fills.
    metric_points = 4

    def __init__(self, backend: str = "torch", device=None, workers: int | None = None, contact: str | None = None,
                 **model_options):
        self.grid = PolarGrid()
        if backend == "dart" and contact is not None:
            raise ValueError(f"contact={contact!r}: contact models are of the torch and native backends; "
                             "DART has its own")
        self.contact = None if backend == "dart" else (contact or DEFAULT_CONTACT)
        if self.contact is not None:
            contact_settings(self.contact)  # an unknown name fails here, naming the models
            model_options = {"contact": self.contact, **model_options}
        self.backend = backend
        # Native C simulates controller by controller in float64: a controller's pose does
        # not depend on its batch, so each distinct one is simulated once per call
        # (dgtorch.interfaces.Task, "deterministic"). The batched torch step makes no such
        # promise (its rounding may differ with the batch), nor DART (its contact cache).
        self.deterministic = backend == "native"
        self.device = torch.device(device) if device is not None else None
        self.model_options = dict(model_options)
        if backend == "torch":  # a negative count of workers is refused by the pool
            from tasks.hexapod.torch_sim import TorchHexapodSimulator, TorchPool
            self.simulator = (TorchPool(int(workers), **model_options) if workers
                              else TorchHexapodSimulator(**model_options))
        elif backend == "native":
            from tasks.hexapod.native_sim import NativeHexapodSimulator
            if workers is not None and int(workers) < 0:
                raise ValueError(f"workers (threads of the native backend) must be >= 0, got {workers}")
            self.simulator = NativeHexapodSimulator(threads=int(workers) if workers else None, **model_options)
        elif backend == "dart":
            from tasks.hexapod.dart_sim import DartPool
            self.simulator = DartPool(workers=workers, **model_options)
        else:
            raise ValueError(f"unknown hexapod backend {backend!r}; choose 'torch', 'native' or 'dart'")

    def config(self) -> dict:
        cfg = {"name": self.name, "backend": self.backend, "contact": self.contact, "grid": self.grid.config(),
               "fitness_range": list(self.fitness_range), "dt": 0.02, "duration": 3.0,
               "model_options": {k: (v if isinstance(v, (int, float, str, bool, type(None))) else str(v))
                                 for k, v in self.model_options.items()}}
        if self.backend in ("torch", "native"):
            cfg["simulator"] = self.simulator.config()
        cfg["workers"] = getattr(self.simulator, "workers", getattr(self.simulator, "threads", 0))
        return cfg

    def phenotype(self, genotypes: torch.Tensor) -> torch.Tensor:
        """``(B, 36)`` genotypes in [0, 1] -> ``(B, 36)`` genes rounded to 1e-3 (same dtype)."""
        check_params(genotypes)
        return round_genes(genotypes).to(genotypes.dtype)

    def evaluate(self, phenotypes: torch.Tensor) -> Evaluation:
        """``(B, 36)`` controllers -> raw fitness ``(B,)`` in [-pi, 0], descriptors ``(B, 2)``
        in [0, 1], valid ``(B,)`` (False for dead robots and NaN genes)."""
        if not isinstance(phenotypes, torch.Tensor):
            phenotypes = torch.as_tensor(np.asarray(phenotypes), dtype=torch.float32, device=self.device)
        check_params(phenotypes)
        dtype = phenotypes.dtype if phenotypes.is_floating_point() else torch.float32
        bad = ~torch.isfinite(phenotypes).all(1)
        clean = torch.where(bad[:, None], torch.zeros_like(phenotypes), phenotypes).to(dtype)
        if isinstance(self.simulator, SimulatorPool):  # worker processes, numpy in and out
            pose = torch.from_numpy(self.simulator.run(clean.detach().cpu().numpy()))
            pose = pose.to(device=phenotypes.device, dtype=dtype)
        else:
            pose = self.simulator.run(clean)
        result = outcome(pose)
        return Evaluation(result.fitness, result.descriptors, result.valid & ~bad)

    def close(self) -> None:
        """Stop the worker processes or threads, if any (also done when the task is
        garbage-collected)."""
        close = getattr(self.simulator, "close", None)
        if close is not None:
            close()
