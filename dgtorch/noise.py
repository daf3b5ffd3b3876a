"""The paper's noise model: fitness normalisation, then Gaussian descriptor and fitness noise.

The noise is the paper's benchmark's, not a user's problem's: ``NoisyEvaluator`` adds none
unless asked, and the paper's tasks declare theirs (``synthetic_noise``, ``PAPER_NOISE``),
which ``build_loop`` applies when the caller does not say otherwise.

Noise comes from a ``torch.Generator`` (the usual case), or from integer keys: a keyed
draw is a fixed function of its key (a counter-based generator, splitmix64 + Box-Muller),
so the same (individual, sample number) always gets the same noise, whatever order the
samples are computed in. The adaptive-sampling protocols rely on that to process many
offspring at once and still equal the one-at-a-time protocol exactly.
"""

from __future__ import annotations

import math
import warnings
from typing import Protocol, cast

import torch

from dgtorch.bounds import Bounds, bounds_of
from dgtorch.checks import finite, finite_rows, sampled_check
from dgtorch.interfaces import Task
from dgtorch.kernels import native_form
from dgtorch.keys import SAMPLE_BITS, key_of, shift_right, splitmix64
from dgtorch.scalars import scalar
from dgtorch.task import Evaluation, check_task_output, task_noise_arguments

__all__ = ["EvaluatorCounters", "NoisyEvaluator", "OUT_OF_RANGE_POLICIES", "PAPER_NOISE", "SAMPLE_BITS",
           "SyntheticNoise", "key_of", "keyed_normal", "splitmix64", "synthetic_noise_of"]


class SyntheticNoise(tuple):
    """``(fitness, descriptors)``: the standard deviations of the Gaussian noise added to
    normalised fitness and to descriptors (a task's ``synthetic_noise``)."""

    def __new__(cls, fitness: float, descriptors: float) -> "SyntheticNoise":
        return super().__new__(cls, (float(fitness), float(descriptors)))

    @property
    def fitness(self) -> float:
        return self[0]

    @property
    def descriptors(self) -> float:
        return self[1]


PAPER_NOISE = SyntheticNoise(fitness=0.05, descriptors=0.01)  # the paper's benchmark (Flageat & Cully 2020)


def synthetic_noise_of(task: object, fitness: float | None = None, descriptors: float | None = None
                       ) -> SyntheticNoise:
    """The noise to add on ``task``: each figure given, else the task's declared one (its
    ``synthetic_noise``: the paper's tasks, ``PAPER_NOISE``), none for a task that declares
    none (a user's problem, noisy or not, is evaluated as it is)."""
    declared = getattr(task, "synthetic_noise", None)
    own = SyntheticNoise(0.0, 0.0) if declared is None else SyntheticNoise(*declared)
    return SyntheticNoise(own.fitness if fitness is None else fitness,
                          own.descriptors if descriptors is None else descriptors)


def keyed_normal(keys: torch.Tensor, count: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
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


OUT_OF_RANGE_POLICIES = ("reject", "clip")  # what NoisyEvaluator does with descriptors outside the grid's ranges


class EvaluatorCounters:
    """Cheap diagnostics of a ``NoisyEvaluator`` (shared with its ``with_task`` twins).

    - ``rows``: rows evaluated (an int);
    - ``in_range_rows``: 0-dim long tensor on the device of the latest call, updated in
      place (two small kernels a call, no host sync): rows whose raw descriptors all lay
      in the grid's ranges;
    - ``out_of_range_rows``: ``rows - in_range_rows`` (a 0-dim tensor; read it with
      ``int(...)``): rows whose raw task descriptors were not all in the ranges (a NaN or
      infinite component counts too), whether or not the task marked them valid. Under
      ``"reject"`` each of them is invalid, under ``"clip"`` the finite ones were clamped;
    - ``calls``: evaluator calls so far;
    - ``fitness_warned``, ``descriptors_warned``: the fitness-range and descriptor-range
      warnings have been given.
    """

    def __init__(self):
        with torch.inference_mode(False):  # a normal tensor: updated in place in and out of inference mode
            self.in_range_rows = torch.zeros((), dtype=torch.long)
        self.rows = 0
        self.calls = 0
        self.fitness_warned = False
        self.descriptors_warned = False

    @property
    def out_of_range_rows(self) -> torch.Tensor:
        return self.rows - self.in_range_rows

    def count_rows(self, in_range: torch.Tensor) -> None:
        """Count a call's rows, ``in_range (B,)`` bool those in range (tensor ops only)."""
        self.rows += in_range.shape[0]
        count = torch.count_nonzero(in_range)
        if count.device != self.in_range_rows.device:  # the first call on another device
            with torch.inference_mode(False):
                self.in_range_rows = self.in_range_rows.to(count.device)
        self.in_range_rows.add_(count)


class _KeyedTask(Protocol):
    """A task whose ``evaluate`` takes ``keys=`` (``interfaces.Task``, ``task_noise_arguments``)."""

    def evaluate(self, phenotypes: torch.Tensor, *, keys: torch.Tensor | None = None) -> Evaluation: ...


class _GeneratorTask(Protocol):
    """A task whose ``evaluate`` takes ``generator=`` (``interfaces.Task``, ``task_noise_arguments``)."""

    def evaluate(self, phenotypes: torch.Tensor, *, generator: torch.Generator | None = None) -> Evaluation: ...


class NoisyEvaluator:
    """Evaluates genotypes on a task: normalised fitness, the descriptor policy and, when
    asked, the paper's synthetic noise.

    ``f_n = (f - min) / (max - min)`` with the task's ``fitness_range`` (a task without one,
    or with ``fitness_range=None``, keeps its raw fitness); then
    ``bd = clip(bd + N(0, descriptor_noise^2), low, high)`` within the grid's ranges
    (``task.grid.bounds``, default ``[0, 1]^d``); then ``f_n += N(0, fitness_noise^2)`` (both
    figures are standard deviations, the descriptors' in the grid's units). The defaults add
    no noise: the paper's figures are ``PAPER_NOISE``, which its tasks declare and
    ``build_loop`` applies. The random draws come from the ``generator`` passed to each call,
    so a run is reproducible from its seed.

    **Descriptors outside the grid's ranges** (the task's raw descriptors, before the noise;
    one policy for every path, with or without noise, by generator or by keys, search or
    metrics):

    - ``out_of_range="reject"`` (default): the row is invalid, so the containers reject
      and count it (as the grid would without noise);
    - ``out_of_range="clip"``: its descriptors are clamped into the ranges before the noise
      (into the edge cells, as pyribs does).

    NaN or infinite values make a row invalid under both. ``counters.out_of_range_rows``
    counts such rows (``EvaluatorCounters``), and the evaluator warns once with the count of
    the first call that had any (checked on the calls the fitness check runs on). A
    container warns the same way for rows of its own ``add`` that land in no cell (off a
    polar disk, say), so every path (``run``, ``step``, ``AskTell.tell``, ``add``) says so.

    **Fitness range.** A valid row whose raw fitness falls outside the task's
    ``fitness_range`` gives one ``RuntimeWarning`` per evaluator (its normalised fitness
    leaves ``[0, 1]``; the fitness is kept as it is). The check costs a host sync, so it runs on the calls
    ``dgtorch.checks.sampled_check`` picks (every one up to the 64th, then every 32nd).

    **Task noise.** A task whose ``evaluate`` takes ``generator=`` or ``keys=`` gets the
    call's (see ``dgtorch.task``, "Intrinsic noise"); other tasks are called as
    ``task.evaluate(phenotypes)``.

    Args:
        task: the task (``interfaces.Task``).
        fitness_noise: standard deviation of the noise on normalised fitness, >= 0
            (default 0).
        descriptor_noise: standard deviation of the noise on descriptors, >= 0 (default 0).
        out_of_range: ``"reject"`` or ``"clip"`` (above).
    """

    def __init__(self, task: Task, fitness_noise: float = 0.0, descriptor_noise: float = 0.0,
                 out_of_range: str = "reject"):
        if fitness_noise < 0 or descriptor_noise < 0:
            raise ValueError("noise standard deviations must be >= 0")
        if out_of_range not in OUT_OF_RANGE_POLICIES:
            raise ValueError(f"out_of_range must be one of {OUT_OF_RANGE_POLICIES}, got {out_of_range!r}")
        fitness_range = getattr(task, "fitness_range", None)
        lo, hi = (0.0, math.inf) if fitness_range is None else fitness_range
        if not hi > lo:
            raise ValueError(f"task fitness_range must be (min, max) with max > min, got {task.fitness_range}")
        self.task = task
        self.normalises = fitness_range is not None
        # the box the descriptors must lie in, and are clamped into: the grid's ranges
        self.descriptor_bounds: Bounds = bounds_of(getattr(task, "grid", None), task.descriptor_dim)
        self.fitness_noise = float(fitness_noise)
        self.descriptor_noise = float(descriptor_noise)
        self.out_of_range = out_of_range
        self.fitness_min, self.fitness_scale = float(lo), float(hi - lo) if self.normalises else 1.0
        self.fitness_max = float(hi) if self.normalises else math.inf
        self.task_takes_generator, self.task_takes_keys = task_noise_arguments(task)
        self._plain_task = not (self.task_takes_generator or self.task_takes_keys)
        # A deterministic task is asked for each distinct phenotype of a call once.
        self.distinct_once = self._plain_task and bool(getattr(task, "deterministic", False))
        self.counters = EvaluatorCounters()

    @property
    def noisy(self) -> bool:
        return self.fitness_noise > 0 or self.descriptor_noise > 0

    @property
    def out_of_range_rows(self) -> torch.Tensor:
        """0-dim long tensor: rows whose raw descriptors were not all in ``[0, 1]``
        (``EvaluatorCounters``)."""
        return self.counters.out_of_range_rows

    def config(self) -> dict:
        return {"fitness_noise": self.fitness_noise, "descriptor_noise": self.descriptor_noise}

    def with_task(self, task: Task) -> "NoisyEvaluator":
        """This evaluator (noise, policy and counters shared) around another object with
        the task's attributes, e.g. a task answered from outside (``dgtorch.ask_tell``)."""
        twin = NoisyEvaluator(task, self.fitness_noise, self.descriptor_noise, self.out_of_range)
        twin.counters = self.counters
        return twin

    def __call__(self, genotypes: torch.Tensor, generator: torch.Generator | None = None,
                 keys: torch.Tensor | None = None) -> Evaluation:
        """``(B, G)`` genotypes -> ``Evaluation`` with normalised, noisy fitness ``(B,)`` and
        noisy descriptors ``(B, d)``. Rows the task marks invalid, returns non-finite
        values for or (under ``"reject"``) descriptors outside the grid's ranges for have
        ``valid`` False.

        With ``keys (B,)`` (int64) the noise of each row is ``keyed_normal(keys)`` and the
        generator is not used."""
        if genotypes.ndim != 2 or genotypes.shape[1] != self.task.genotype_dim:
            raise ValueError(f"genotypes must have shape (B, {self.task.genotype_dim}), "
                             f"got {tuple(genotypes.shape)}")
        phenotypes = self.task.phenotype(genotypes)
        if self.distinct_once:
            raw = self._distinct_evaluation(phenotypes)
        elif self._plain_task:
            raw = self.task.evaluate(phenotypes)
        else:
            raw = self._task_evaluation(phenotypes, generator, keys)
        return self.finish(genotypes, raw, generator, keys)

    def finish(self, genotypes: torch.Tensor, raw: Evaluation, generator: torch.Generator | None = None,
               keys: torch.Tensor | None = None) -> Evaluation:
        """What the evaluator does after the task: the task's ``raw`` output for
        ``genotypes (B, G)`` (raw fitness ``(B,)``, descriptors ``(B, d)``, valid ``(B,)``)
        checked, then the out-of-range policy, the counters and warnings, the fitness
        normalisation and the noise (``keyed_normal(keys)`` for ``keys (B,)``, else drawn
        from ``generator``) -> the ``Evaluation`` ``__call__`` returns. ``AskTell.tell``
        hands it the raw outputs it is told."""
        check_task_output(raw, genotypes.shape[0], self.task.descriptor_dim, source=self.task.name)
        descriptors, valid, ok, in_range = self._descriptor_policy(raw)
        counters = self.counters
        counters.calls += 1
        sampled = sampled_check(counters.calls)
        if not counters.fitness_warned and sampled and self.normalises:
            self._check_fitness_range(raw.fitness, ok)
        if not counters.descriptors_warned and sampled:
            self._check_descriptor_range(in_range, ok)
        fitness = raw.fitness
        if self.normalises:  # (f - min) / scale, with the numbers as cached 0-dim tensors (dgtorch.scalars)
            fitness = torch.sub(fitness, scalar(self.fitness_min, fitness)).div_(scalar(self.fitness_scale, fitness))
        if keys is not None and self.noisy:
            noise = keyed_normal(keys, descriptors.shape[1] + 1, descriptors.dtype)
            descriptors = self.descriptor_bounds.clamp(descriptors + self.descriptor_noise * noise[:, 1:])
            return Evaluation(fitness + self.fitness_noise * noise[:, 0], descriptors, valid)
        if self.descriptor_noise > 0:
            noise = torch.randn(descriptors.shape, generator=generator, device=descriptors.device,
                                dtype=descriptors.dtype)  # sd * noise + descriptors: the sum, in place
            noise.mul_(scalar(self.descriptor_noise, noise)).add_(descriptors)
            descriptors = self.descriptor_bounds.clamp(noise)
        if self.fitness_noise > 0:
            noise = torch.randn(fitness.shape, generator=generator, device=fitness.device,
                                dtype=fitness.dtype)
            fitness = noise.mul_(scalar(self.fitness_noise, noise)).add_(fitness)
        return Evaluation(fitness, descriptors, valid)

    def _distinct_evaluation(self, phenotypes: torch.Tensor) -> Evaluation:
        """``task.evaluate`` on the distinct phenotypes ``(B, P)`` only, its rows copied to
        their duplicates (a ``deterministic`` task; batches with non-finite values are
        evaluated as they are)."""
        if phenotypes.shape[0] < 2 or not bool(torch.isfinite(phenotypes).all()):
            return self.task.evaluate(phenotypes)
        distinct, copies = torch.unique(phenotypes, dim=0, return_inverse=True)
        if distinct.shape[0] == phenotypes.shape[0]:
            return self.task.evaluate(phenotypes)
        raw = self.task.evaluate(distinct)
        check_task_output(raw, distinct.shape[0], self.task.descriptor_dim, source=self.task.name)
        return Evaluation(raw.fitness.index_select(0, copies), raw.descriptors.index_select(0, copies),
                          raw.valid.index_select(0, copies))

    def _task_evaluation(self, phenotypes: torch.Tensor, generator: torch.Generator | None,
                         keys: torch.Tensor | None) -> Evaluation:
        """``task.evaluate`` with the noise source it declares (``dgtorch.task``)."""
        if keys is not None:
            if self.task_takes_keys:
                return cast(_KeyedTask, self.task).evaluate(phenotypes, keys=keys)
            if self.task_takes_generator:
                raise TypeError(f"task {self.task.name!r} draws its noise from a generator (its evaluate takes "
                                f"generator= but not keys=), but this call evaluates by keys (adaptive "
                                f"sampling), whose samples must come out the same when drawn again: "
                                f"let evaluate take keys= and draw with dgtorch.noise.keyed_normal")
            return self.task.evaluate(phenotypes)
        if self.task_takes_generator:
            return cast(_GeneratorTask, self.task).evaluate(phenotypes, generator=generator)
        if self.task_takes_keys:  # a keyed task on a generator call: keys from the generator
            drawn = torch.randint(-(2 ** 62), 2 ** 62, (phenotypes.shape[0],), generator=generator,
                                  device=phenotypes.device)
            return cast(_KeyedTask, self.task).evaluate(phenotypes, keys=drawn)
        return self.task.evaluate(phenotypes)

    def _descriptor_policy(self, raw: Evaluation) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The out-of-range policy on the task's raw rows.

        Returns:
            descriptors ``(B, d)`` (clamped under ``"clip"``), valid ``(B,)`` (the task's
            validity, finite values, and under ``"reject"`` descriptors in the ranges),
            ``ok (B,)`` (the task's validity with finite fitness) and ``in_range (B,)`` (the
            raw descriptors lay in the grid's ranges, finite: what the counters count).
        """
        ok = raw.valid & finite(raw.fitness)
        descriptors = raw.descriptors
        if self.out_of_range == "reject":
            in_range = self.descriptor_bounds.contains(descriptors)  # in range implies finite
            self.counters.count_rows(in_range)
            return descriptors, ok & in_range, ok, in_range
        clamped = self.descriptor_bounds.clamp(descriptors)
        in_range = (clamped == descriptors).all(dim=1)  # the clamp changed nothing (NaN: never equal)
        self.counters.count_rows(in_range)
        return clamped, ok & finite_rows(descriptors), ok, in_range

    def _check_descriptor_range(self, in_range: torch.Tensor, ok: torch.Tensor) -> None:
        """Warn (once per evaluator) if rows of ``ok (B,)`` had raw descriptors outside the
        grid's ranges (``in_range (B,)`` False): rejected under ``"reject"``, clamped into the
        edge cells under ``"clip"``. One host sync, on the calls the fitness check runs on."""
        outside = ok & ~in_range
        count = int(outside.sum())
        if not count:
            return
        self.counters.descriptors_warned = True
        box = self.descriptor_bounds.describe()
        what = ("were rejected (pass out_of_range='clip' to clamp them into the edge cells instead)"
                if self.out_of_range == "reject" else f"were clamped into {box} (out_of_range='clip')")
        warnings.warn(f"task {self.task.name!r} returned descriptors outside the grid's ranges {box}: {count} of "
                      f"{in_range.shape[0]} rows of one call {what}; evaluator.counters.out_of_range_rows "
                      f"counts every such row (this evaluator warns once)", RuntimeWarning, stacklevel=4)

    def _check_fitness_range(self, fitness: torch.Tensor, ok: torch.Tensor) -> None:
        """Warn (once per evaluator) if a row of ``ok (B,)`` has raw ``fitness (B,)``
        outside the task's ``fitness_range``. One host sync: ``__call__`` samples the calls
        it runs on (the class docstring)."""
        outside = ok & ((fitness < self.fitness_min) | (fitness > self.fitness_max))
        if not bool(outside.any()):
            return
        self.counters.fitness_warned = True
        example, count = float(fitness[outside][0]), int(outside.sum())
        warnings.warn(f"task {self.task.name!r} returned raw fitness outside its fitness_range "
                      f"({self.fitness_min:g}, {self.fitness_max:g}): {count} of {fitness.shape[0]} rows of "
                      f"one call, e.g. {example:g}; their normalised fitness leaves [0, 1] (widen the task's "
                      f"fitness_range; this evaluator warns once)", RuntimeWarning, stacklevel=4)
