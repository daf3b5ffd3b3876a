"""Bursts of plain re-evaluations in a round of batched adaptive sampling.

A burst gives an individual up to ``samples`` next samples at once; it is cut at the first
sample that changes the course of the protocol (an invalid sample, a move to another cell,
an empty cell to settle, a full cell whose worst member it does not beat). Samples after the
cut are discarded, not counted: being keyed, they are drawn again identically if needed.
With drift, the visits of each cell are counted in the frame's histogram (``visit``)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dgtorch.protocols.rounds.state import (
    CHALLENGE,
    LOOP,
    Plan,
    Round,
    Step,
    grow_histograms,
    local_cells,
    target_cells,
    workspace_slots,
)
from dgtorch.task import Evaluation


@dataclass(frozen=True)
class Course:
    """Where ``e`` bursts would take their individuals, sample by sample (``K`` columns,
    the first ``samples`` of a row real: ``inside (e, K)``): running ``sums (e, K, 1 + d)``
    of fitness and descriptors, ``dead``/``valid (e, K)``, the flat ``cell (e, K)`` aimed
    at, ``beaten (e, K)`` (no better than the worst of a full cell) and ``event (e, K)``,
    the samples that change the course."""

    inside: torch.Tensor
    sums: torch.Tensor
    dead: torch.Tensor
    valid: torch.Tensor
    cell: torch.Tensor
    beaten: torch.Tensor
    event: torch.Tensor


def burst_course(rnd: Round, step: Step, plan: Plan, rows: Evaluation) -> Course:
    """The course of the bursts of ``plan.b_ids`` given their samples ``rows`` (row-major)."""
    setup, col, ids = rnd.setup, rnd.setup.col, plan.b_ids
    x = step.current[ids]
    e, kmax = ids.shape[0], int(plan.samples[ids].max())
    position = torch.arange(kmax, device=setup.device)
    inside = position < plan.samples[ids][:, None]
    dd = setup.container.descriptor_dim
    values = torch.zeros(e, kmax, 1 + dd, dtype=torch.float64, device=setup.device)
    ok = torch.ones(e, kmax, dtype=torch.bool, device=setup.device)
    values[inside] = torch.cat([rows.fitness[:, None], rows.descriptors], dim=1).to(torch.float64)
    ok[inside] = rows.valid
    start = torch.cat([x[:, col.sumf, None], x[:, col.sumbd]], dim=1)[:, None]
    sums = torch.cumsum(torch.cat([start, values], dim=1), dim=1)[:, 1:]  # in order, from x's sums
    n = x[:, col.n, None] + position + 1
    mean_f = sums[..., 0] / n
    dead = (x[:, col.dead, None] > 0) | (~ok).cumsum(dim=1).bool()
    local = setup.container.grid.index((sums[..., 1:] / n[..., None]).reshape(-1, dd)).view(e, kmax)
    valid = ~dead & (local >= 0)
    t = step.target[ids]
    if setup.drift:
        cell = torch.where(local >= 0, setup.replication[step.jobs[ids]][:, None] * setup.cells + local, -1)
    else:
        cell = t[:, None].expand(e, kmax)
    c_count, c_worst = step.count[ids], step.worst[ids]
    beaten = (c_count == setup.depth)[:, None] & ~(mean_f > c_worst[:, None])
    event = (~valid | (cell != t[:, None]) | (c_count == 0)[:, None] | beaten) & inside
    return Course(inside, sums, dead, valid, cell, beaten, event)


def burst(rnd: Round, step: Step, plan: Plan, rows: Evaluation) -> tuple[torch.Tensor, ...]:
    """Apply each burst up to its first eventful sample, then decide what comes next.

    Returns, per burst: x moved to another cell, rejected, settles an empty cell,
    challenges its cell."""
    setup, col, ids = rnd.setup, rnd.setup.col, plan.b_ids
    course = burst_course(rnd, step, plan, rows)
    x = step.current[ids]
    jobs, t, dd = step.jobs[ids], step.target[ids], setup.container.descriptor_dim
    has_event = course.event.any(dim=1)
    last = torch.where(has_event, course.event.long().argmax(dim=1), plan.samples[ids] - 1)
    pick = last[:, None]
    taken = last + 1
    x[:, col.n] += taken
    x[:, col.sumf] = course.sums[..., 0].gather(1, pick).squeeze(1)
    x[:, col.sumbd] = course.sums[..., 1:].gather(1, pick[..., None].expand(-1, 1, dd)).squeeze(1)
    x[:, col.dead] = course.dead.gather(1, pick).squeeze(1).to(torch.float64)
    x[:, col.total] += taken
    x[:, col.burst] = torch.where(has_event, float(setup.first_burst), (2 * x[:, col.burst]).clamp(max=setup.max_burst))
    step.current[ids] = x
    rnd.tallies.evals.index_add_(0, jobs, taken)
    final_cell = course.cell.gather(1, pick).squeeze(1)
    moved = final_cell != t
    if setup.drift:  # visits: every sample before the cut stayed in the target
        visit(rnd, jobs, step.frame[ids], t, last + (~moved).long())
        m = torch.nonzero(moved).squeeze(1)
        if m.numel():
            visit(rnd, jobs[m], step.frame[ids][m], final_cell[m], torch.ones_like(m))
    # what the event means, when x is still aiming at the same cell
    still = has_event & ~moved
    ok_last = course.valid.gather(1, pick).squeeze(1)
    reject = still & ~ok_last
    settle = still & ok_last & (step.count[ids] == 0)
    challenge = still & ok_last & ~settle & course.beaten.gather(1, pick).squeeze(1)
    return has_event & moved, reject, settle, challenge


def apply_bursts(rnd: Round, step: Step, plan: Plan, rows: Evaluation) -> None:
    """The bursts' outcomes into the step's flags and the plan (in place)."""
    b_ids = plan.b_ids
    moved, reject_b, settle_b, challenge_b = burst(rnd, step, plan, rows)
    step.rejected[b_ids] |= reject_b
    step.insert[b_ids] |= settle_b
    step.done[b_ids] |= reject_b | settle_b
    if rnd.setup.speculate:  # the members were sampled with the burst: challenge now
        plan.next_phase[b_ids] = LOOP
        plan.challenge[b_ids] |= challenge_b
    else:
        plan.next_phase[b_ids] = torch.where(challenge_b, CHALLENGE, LOOP)
    # a plain burst that brought x level with the best member: insert it now
    n_x = step.current[b_ids, rnd.setup.col.n].long()
    level = ~(moved | reject_b | settle_b | challenge_b) & (n_x >= step.n_m[b_ids, 0].long())
    plan.final[b_ids] |= level
    if bool(moved.any()):
        check_moved(rnd, step, plan, b_ids[moved])


def check_moved(rnd: Round, step: Step, plan: Plan, ids: torch.Tensor) -> None:
    """After a burst took x to another cell: the checks of that cell, at once."""
    setup, col, space = rnd.setup, rnd.setup.col, rnd.workspace
    x = step.current[ids]
    jobs = step.jobs[ids]
    local = local_cells(setup, x[:, col.sumbd], x[:, col.n])
    valid = (x[:, col.dead] == 0) & (local >= 0)
    target = target_cells(setup, jobs, local, x[:, col.first].long())
    slot = workspace_slots(rnd, jobs, torch.where(valid, target, -1))
    count = space.counts[jobs, slot]
    cell = space.members[jobs, slot]
    member_means = cell[..., col.sumf] / cell[..., col.n].clamp(min=1)
    worst = member_means.gather(1, (count - 1).clamp(min=0)[:, None]).squeeze(1)
    settle = valid & (count == 0)
    beaten = valid & ~settle & (count == setup.depth) & ~(x[:, col.sumf] / x[:, col.n] > worst)
    step.rejected[ids] |= ~valid
    step.done[ids] |= ~valid | settle
    plan.next_phase[ids] = torch.where(beaten, CHALLENGE, LOOP)
    if bool(settle.any()):  # an empty cell: x is its first member
        s = torch.nonzero(settle).squeeze(1)
        new = torch.zeros_like(cell[s])
        new[:, 0] = x[s, : col.member]
        space.members[jobs[s], slot[s]] = new
        space.counts[jobs[s], slot[s]] = 1


def visit(rnd: Round, jobs: torch.Tensor, frame: torch.Tensor, cells: torch.Tensor, counts: torch.Tensor) -> None:
    """Add ``counts (k,)`` visits of flat ``cells (k,)`` to the histograms of ``(jobs, frame)``."""
    visits = rnd.visits
    table = visits.cells[jobs, frame]
    match = table == cells[:, None]
    found = match.any(dim=1)
    free = table == -2
    if bool((~found & ~free.any(dim=1)).any()):
        grow_histograms(rnd, 2 * table.shape[1])
        return visit(rnd, jobs, frame, cells, counts)
    slot = torch.where(found, match.long().argmax(dim=1), free.long().argmax(dim=1))
    visits.cells[jobs, frame, slot] = cells
    visits.counts[jobs, frame, slot] += counts
