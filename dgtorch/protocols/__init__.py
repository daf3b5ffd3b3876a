"""Evaluation protocols: how a batch of offspring is evaluated and handed to a container.

A protocol is written once, as a generator of evaluation requests (``requests(container,
genotypes, replication, generator)``, ``dgtorch.requests``: it yields each batch it wants
evaluated and is sent its ``Evaluation``), and is also a callable ``protocol(container,
genotypes, replication, evaluator, generator)`` that drives that generator with the
evaluator (``base.RequestProtocol``); both return the number of evaluations it spent per
replication, ``(R,)`` long (``dgtorch.interfaces.EvaluationProtocol``). ``step()`` answers
the requests with the loop's evaluator, ``AskTell`` hands them out. Every evaluation of a
genotype counts: that is the budget the paper's comparison is run on. What an evaluator
returns is checked (``dgtorch.task.check_evaluator_output``): an ``Evaluation`` of the
right shapes and dtypes, else a ``TypeError``/``ValueError`` that says so. Each protocol names the
containers it accepts in its ``accepts`` class attribute; any other is refused with a
``TypeError`` before anything is evaluated (``check_container``).

- ``once``: ``SingleEvaluation`` (MAP-Elites, Deep-Grid);
- ``averaging``: ``ExplicitAveraging`` (Naive-N) and ``LowSpreadSampling`` (ME-LS);
- ``adaptive``: ``AdaptiveSampling``, with and without drifting elites; its batched torch
  form runs in rounds (``dgtorch.protocols.rounds``), its native forms in C;
- ``archive_sampling``: ``ArchiveSampling``, ``ParallelAdaptiveSampling``, ``ExtractMapElites``;
- ``base``: what they share (``PROTOCOLS``, the registry by name each module registers its
  protocols in; ``RequestProtocol``, ``protocol_requests``; ``check_container``,
  ``evaluations_per_replication``).
"""

from dgtorch.protocols.adaptive import AdaptiveSampling
from dgtorch.protocols.archive_sampling import ArchiveSampling, ExtractMapElites, ParallelAdaptiveSampling
from dgtorch.protocols.averaging import ExplicitAveraging, LowSpreadSampling, mean_pairwise_distance, most_frequent
from dgtorch.protocols.base import (
    PROTOCOLS,
    RequestProtocol,
    check_container,
    evaluations_per_replication,
    protocol_requests,
)
from dgtorch.protocols.once import SingleEvaluation
from dgtorch.types import AdaptiveStats, OptimisticPass

__all__ = ["PROTOCOLS", "AdaptiveSampling", "AdaptiveStats", "ArchiveSampling", "ExplicitAveraging", "ExtractMapElites",
           "LowSpreadSampling", "OptimisticPass", "ParallelAdaptiveSampling", "RequestProtocol", "SingleEvaluation",
           "check_container", "evaluations_per_replication", "mean_pairwise_distance", "most_frequent",
           "protocol_requests"]
