"""Keyed samples for adaptive sampling: the keyed request, slices of an evaluation, and
the samples one micro-step of a round asks for in one request.

Every sample is keyed by (individual, sample number) (``dgtorch.noise.key_of``), so a
sample drawn again, in another batch or order, is the same sample."""

from __future__ import annotations

import torch

from dgtorch.checks import finite, finite_rows
from dgtorch.keys import key_of
from dgtorch.protocols.rounds.state import Plan, Round, Step
from dgtorch.requests import Request, Requests
from dgtorch.task import Evaluation


def evaluate_keyed(genotypes: torch.Tensor, keys: torch.Tensor) -> Requests[Evaluation]:
    """Keyed evaluation of ``genotypes (n, G)`` with ``keys (n,)``, in one request (its
    driver checks the answer); non-finite values make a sample invalid."""
    evaluation = yield Request(genotypes, keys)
    valid = evaluation.valid & finite(evaluation.fitness) & finite_rows(evaluation.descriptors)
    return Evaluation(evaluation.fitness, evaluation.descriptors, valid)


def slice_evaluation(evaluation: Evaluation, start: int, stop: int, keep: torch.Tensor | None = None) -> Evaluation:
    """Rows ``start:stop`` of an evaluation, optionally only those flagged in ``keep``."""
    parts: tuple[torch.Tensor, ...] = (evaluation.fitness[start:stop], evaluation.descriptors[start:stop],
                                       evaluation.valid[start:stop])
    if keep is not None:
        parts = tuple(p[keep] for p in parts)
    return Evaluation(*parts)


def evaluate_samples(rnd: Round, step: Step,
                     plan: Plan) -> Requests[tuple[Evaluation | None, Evaluation | None]]:
    """The samples of a micro-step, in one request: ``plan.samples`` next samples of each
    bursting individual (``plan.b_ids``), and the next sample of every member of the cells
    of ``plan.m_ids``. Returns both evaluations (None where nobody asked)."""
    setup, col = rnd.setup, rnd.setup.col
    current, b_ids, m_ids = step.current, plan.b_ids, plan.m_ids
    genotypes, keys = [], []
    if b_ids.numel():
        k = plan.samples[b_ids]
        owner = torch.repeat_interleave(b_ids, k)
        offset = (torch.arange(owner.numel(), device=setup.device)
                  - torch.repeat_interleave(torch.cumsum(k, 0) - k, k))
        genotypes.append(current[owner, col.geno])
        keys.append(key_of(setup.seed, current[owner, col.uid].long(), current[owner, col.n].long() + offset))
    if m_ids.numel():
        occupied = setup.arange_d < step.count[m_ids][:, None]
        rows = step.members[m_ids][occupied]  # (members, Q), row-major over challenged jobs
        genotypes.append(rows[:, col.geno])
        keys.append(key_of(setup.seed, rows[:, col.uid].long(), rows[:, col.n].long()))
    if not genotypes:
        return None, None
    evaluation = yield from evaluate_keyed(torch.cat(genotypes).to(setup.container.dtype), torch.cat(keys))
    split = genotypes[0].shape[0] if b_ids.numel() else 0
    total = evaluation.fitness.shape[0]
    return (slice_evaluation(evaluation, 0, split) if b_ids.numel() else None,
            slice_evaluation(evaluation, split, total) if m_ids.numel() else None)
