"""What the library expects of a task, and the checks applied to what a task returns.

A task is any object with these attributes (see ``tasks/`` for the benchmark tasks, and
``dgtorch.problem.Problem`` to declare one without writing a class):

- ``name``: short identifier used in logs and checkpoints.
- ``genotype_dim``: G.
- ``genotype_bounds`` (optional): the genes' box, ``(low, high)`` or one pair per gene
  (``dgtorch.bounds``); default ``[0, 1]^G``. Initial genotypes are uniform in it, the
  mutations ``build_loop`` builds keep offspring in it, and its container refuses rows
  outside it.
- ``descriptor_dim``: d.
- ``fitness_range`` (optional): ``(min, max)`` of the raw fitness, used to normalise it to
  ``[0, 1]`` (``NoisyEvaluator`` warns once when a valid row's raw fitness falls outside
  it); without one (or None) the fitness is kept raw.
- ``synthetic_noise`` (optional): ``(fitness std, descriptor std)`` of the synthetic noise
  ``build_loop`` adds by default (the paper's tasks: ``dgtorch.noise.PAPER_NOISE``); none
  without one.
- ``grid``: the grid (``CartesianGrid``/``PolarGrid``/``CVTGrid``) its descriptors are
  binned on; its ``ranges`` are the descriptors' units.
- ``phenotype(genotypes)``: ``(B, G)`` genotypes -> ``(B, P)`` phenotypes.
- ``evaluate(phenotypes)``: ``(B, P)`` -> ``Evaluation`` of raw fitness ``(B,)``,
  descriptors ``(B, d)`` in the grid's ranges and validity ``(B,)``. A row whose
  descriptors leave the ranges is rejected by default
  (``NoisyEvaluator(out_of_range="reject")``; with ``"clip"`` it is clamped into them).

**Intrinsic noise.** A task with noise of its own declares where it draws it from by
taking keyword arguments in ``evaluate`` (``NoisyEvaluator`` looks at the signature once,
``task_noise_arguments``; a ``**kwargs`` task takes both):

- ``evaluate(phenotypes, generator=None)``: the ``torch.Generator`` of the evaluator call,
  the loop's, so that a run is reproducible from its seed;
- ``evaluate(phenotypes, keys=None)``: the call's int64 noise keys ``(B,)`` when the
  protocol evaluates by keys (adaptive sampling: a sample drawn again must be the same
  sample). Draw with ``dgtorch.noise.keyed_normal`` from keys mixed with a constant of the
  task's own, e.g. ``keyed_normal(splitmix64(keys ^ MY_CONSTANT), count)``, so the task's
  noise is independent of the evaluator's (which is ``keyed_normal(keys, d + 1)``).

A keyed call of a task that takes only ``generator`` is an error (its samples could not be
drawn again); a generator call of a task that takes only ``keys`` passes keys drawn from
the generator (one int64 per row). A task that takes neither is called as
``evaluate(phenotypes)``.

Tasks work on the device and dtype of their input. ``dgtorch.interfaces.Task`` is this
contract as a typed protocol (``isinstance(task, Task)`` checks the members exist).
"""

from __future__ import annotations

import inspect

import torch

from dgtorch.checks import finite, finite_rows
from dgtorch.types import Evaluation  # the record lives at the bottom of the library


def task_noise_arguments(task: object) -> tuple[bool, bool]:
    """Whether ``task.evaluate`` takes a ``generator`` and a ``keys`` keyword argument.

    Returns:
        ``(takes_generator, takes_keys)``: a parameter of that name that can be passed by
        keyword, or a ``**kwargs`` parameter (both True). ``(False, False)`` when the
        signature cannot be read (a builtin, say) or the task has no ``evaluate`` (one
        answered from outside, ``dgtorch.ask_tell``).
    """
    evaluate = getattr(task, "evaluate", None)
    if evaluate is None:
        return False, False
    try:
        parameters = inspect.signature(evaluate).parameters.values()
    except (TypeError, ValueError):
        return False, False
    keyword = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    names = {p.name for p in parameters if p.kind in keyword}
    if any(p.kind == inspect.Parameter.VAR_KEYWORD for p in parameters):
        return True, True
    return "generator" in names, "keys" in names


def check_evaluation(evaluation: Evaluation, batch_size: int, descriptor_dim: int,
                     source: str = "task") -> Evaluation:
    """Validate a task's output and fold non-finite values into ``valid``.

    Wrong types or shapes raise a ``ValueError`` naming the culprit; NaN or inf fitness or
    descriptors are not an error: those rows become invalid, and the containers count them
    as rejected.
    """
    check_task_output(evaluation, batch_size, descriptor_dim, source)
    f, bd = evaluation.fitness, evaluation.descriptors
    return Evaluation(f, bd, evaluation.valid & finite(f) & finite_rows(bd))


def check_task_output(evaluation: object, batch_size: int, descriptor_dim: int, source: str = "task") -> None:
    """Raise unless ``evaluation`` is an ``Evaluation`` of ``batch_size`` rows with float
    fitness ``(B,)``, float descriptors ``(B, d)`` and bool valid ``(B,)``.

    Raises:
        TypeError: not an ``Evaluation`` (``{source}.evaluate must return an Evaluation``).
        ValueError: a field of the wrong type, dtype or shape, named with the expected and
            the given shape.
    """
    if not isinstance(evaluation, Evaluation):
        raise TypeError(f"{source}.evaluate must return an Evaluation, got {type(evaluation).__name__}: "
                        f"return dgtorch.Evaluation(fitness, descriptors, valid)")
    _check_fields(evaluation, batch_size, descriptor_dim, source)


def check_evaluator_output(evaluation: object, evaluator: object, batch_size: int, descriptor_dim: int) -> Evaluation:
    """What ``evaluator`` returned, checked where the library calls an evaluator (the
    protocols, adaptive sampling, the metrics); returned unchanged.

    A few attribute and shape tests, no tensor op and no host sync: cheap on every call.

    Args:
        evaluation: the evaluator's return value.
        evaluator: the evaluator (named in the errors).
        batch_size: ``B``, the genotypes it was given.
        descriptor_dim: ``d`` of the container the rows go to.

    Returns:
        ``evaluation``.

    Raises:
        TypeError: not a ``dgtorch.Evaluation`` (a tuple, say).
        ValueError: fitness, descriptors or valid of the wrong type, dtype or shape.
    """
    if not isinstance(evaluation, Evaluation):
        raise TypeError(f"the evaluator ({describe_callable(evaluator)}) returned {type(evaluation).__name__}, "
                        f"not an Evaluation: an evaluator must return "
                        f"dgtorch.Evaluation(fitness, descriptors, valid)")
    f, bd, valid = evaluation.fitness, evaluation.descriptors, evaluation.valid
    if (isinstance(f, torch.Tensor) and isinstance(bd, torch.Tensor) and isinstance(valid, torch.Tensor)
            and f.shape == (batch_size,) and bd.shape == (batch_size, descriptor_dim)
            and valid.shape == (batch_size,) and f.is_floating_point() and bd.is_floating_point()
            and valid.dtype == torch.bool):
        return evaluation
    _check_fields(evaluation, batch_size, descriptor_dim, f"the {describe_callable(evaluator)} evaluator's")
    return evaluation


def _check_fields(evaluation: Evaluation, batch_size: int, descriptor_dim: int, source: str) -> None:
    """Raise a ``ValueError`` naming the first field of the wrong type, dtype or shape."""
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


def describe_callable(obj: object) -> str:
    """A short name for an evaluator in error messages: its class, or ``function name``."""
    if inspect.isfunction(obj) or inspect.ismethod(obj):
        return f"function {obj.__qualname__}"
    return type(obj).__qualname__


def _describe(x: object) -> str:
    if isinstance(x, torch.Tensor):
        return f"{x.dtype} tensor of shape {tuple(x.shape)}"
    return type(x).__name__
