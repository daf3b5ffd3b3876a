"""Challenges in a round of batched adaptive sampling: every member of a cell is
re-evaluated, invalid members are dropped, drifted ones (with drift) leave to be re-added
where their mean now belongs, and the cell is re-sorted by mean fitness. The drifted
members are stacked as new frames on top of the challenger's (``push_drifted``), the
first-ranked on top, and re-added before it goes on."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dgtorch.protocols.rounds.samples import slice_evaluation
from dgtorch.protocols.rounds.state import AFTER, LOOP, START, Plan, Round, Step, grow_frames
from dgtorch.task import Evaluation


@dataclass(frozen=True)
class Push:
    """Drifted members to stack: the challenged ``cell (e, D, Q)`` rows (re-evaluated,
    before re-sorting), which of them drifted ``(e, D)``, and the ``jobs (e,)`` pushing them."""

    cell: torch.Tensor
    drifted: torch.Tensor
    jobs: torch.Tensor


def run_challenges(rnd: Round, step: Step, plan: Plan, rows: Evaluation | None) -> Push | None:
    """The challenges of the step (``plan.challenge``), with the members' samples ``rows``
    (those of the cells of ``plan.m_ids``, row-major). Returns the drifted members to
    stack once the step is written back (None: none drifted)."""
    c_ids = torch.nonzero(plan.challenge).squeeze(1)
    if not c_ids.numel():
        return None
    assert rows is not None  # a challenged cell's members were sampled
    owner = torch.repeat_interleave(plan.m_ids, step.count[plan.m_ids])  # the member rows' jobs
    pushed, settle, lost, push = challenge(rnd, step, c_ids, slice_evaluation(rows, 0, owner.shape[0],
                                                                              plan.challenge[owner]))
    step.insert[c_ids] |= settle
    step.done[c_ids] |= settle | lost
    plan.next_phase[c_ids] = torch.where(pushed, AFTER, LOOP)
    return push


def challenge(rnd: Round, step: Step, ids: torch.Tensor, rows: Evaluation
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, Push | None]:
    """Re-evaluate every member of the cells of ``ids``, drop the invalid, move the
    drifted, re-sort (``step.members``/``step.count`` in place).

    Returns, per challenge: drifted members were pushed (x waits for them), the cell
    emptied (x settles it), x lost (still no better than the worst of a full cell); and
    the drifted members to stack."""
    setup, col, d = rnd.setup, rnd.setup.col, rnd.setup.depth
    jobs = step.jobs[ids]
    cell = step.members[ids]  # (e, D, Q)
    c_count = step.count[ids]
    occupied = setup.arange_d < c_count[:, None]
    ok = torch.ones(occupied.shape, dtype=torch.bool, device=setup.device)
    ok[occupied] = rows.valid
    cell[..., col.sumf][occupied] += rows.fitness.to(torch.float64)
    cell[..., col.sumbd][occupied] += rows.descriptors.to(torch.float64)
    cell[..., col.n] += occupied.to(torch.float64)
    rnd.tallies.evals.index_add_(0, jobs, c_count)
    n = cell[..., col.n].clamp(min=1)
    dd = setup.container.descriptor_dim
    local = setup.container.grid.index((cell[..., col.sumbd] / n[..., None]).reshape(-1, dd)).view(occupied.shape)
    valid = occupied & ok & (local >= 0)
    if setup.drift:
        drifted = valid & (setup.replication[jobs][:, None] * setup.cells + local != step.target[ids, None])
    else:
        drifted = torch.zeros_like(valid)
    kept = valid & ~drifted
    mean = torch.where(kept, cell[..., col.sumf] / n, float("-inf"))
    order = torch.argsort(mean, dim=1, descending=True, stable=True)
    new_count = kept.sum(dim=1)
    sorted_cell = cell.gather(1, order[..., None].expand_as(cell))
    sorted_cell[setup.arange_d >= new_count[:, None]] = 0.0
    step.members[ids] = sorted_cell
    step.count[ids] = new_count
    pushed = drifted.any(dim=1)
    push = Push(cell[pushed], drifted[pushed], jobs[pushed]) if bool(pushed.any()) else None
    # no re-adds to wait for: settle an emptied cell, or give up, now
    worst = (sorted_cell[..., col.sumf] / sorted_cell[..., col.n].clamp(min=1)).gather(
        1, (new_count - 1).clamp(min=0)[:, None]).squeeze(1)
    mean_x = step.current[ids, col.sumf] / step.current[ids, col.n]
    settle = ~pushed & (new_count == 0)
    lost = ~pushed & ~settle & (new_count == d) & ~(mean_x > worst)
    return pushed, settle, lost, push


def push_drifted(rnd: Round, push: Push) -> None:
    """Stack the drifted members of the step's challenges as new frames (first-ranked on top)."""
    col, frames = rnd.setup.col, rnd.frames
    jobs, cell, drifted = push.jobs, push.cell, push.drifted
    per_job = drifted.sum(dim=1)
    grow_frames(rnd, int((frames.top[jobs] + per_job).max()) + 1)
    owner, rank = torch.nonzero(drifted, as_tuple=True)
    before = torch.cumsum(drifted.long(), dim=1)[owner, rank] - 1
    depth = frames.top[jobs][owner] + per_job[owner] - before
    rows = torch.zeros(owner.shape[0], col.frame, dtype=torch.float64, device=rnd.setup.device)
    rows[:, : col.member] = cell[owner, rank]
    rows[:, col.first] = -1
    rows[:, col.phase] = START
    rows[:, col.burst] = 1
    rnd.frames.rows[jobs[owner], depth] = rows
    frames.top.index_add_(0, jobs, per_job)
