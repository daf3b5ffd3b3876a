"""The micro-step of a round of batched adaptive sampling: every job still running moves
through as many protocol phases as it can with at most one evaluation call.

A step reads each job's top frame (``open_step``), settles the phases that need no
sample (START, AFTER), plans the samples (``plan_loop``), asks for them in one request, applies
the bursts (``dgtorch.protocols.rounds.bursts``) and challenges
(``dgtorch.protocols.rounds.challenges``), inserts the individuals that go in and writes
everything back into the round (``close_step``)."""

from __future__ import annotations

import torch

from dgtorch.protocols.rounds.bursts import apply_bursts
from dgtorch.protocols.rounds.challenges import push_drifted, run_challenges
from dgtorch.protocols.rounds.samples import evaluate_samples
from dgtorch.protocols.rounds.state import (
    AFTER,
    CHALLENGE,
    LOOP,
    START,
    Plan,
    Round,
    Step,
    local_cells,
    target_cells,
    workspace_slots,
)
from dgtorch.requests import Requests


def run_round(rnd: Round) -> Requests[None]:
    """Micro-steps until every job of the round is done (a request each, at most)."""
    while True:
        running = torch.nonzero(rnd.frames.top >= 0).squeeze(1)
        if running.numel() == 0:
            return
        yield from micro_step(rnd, running)


def micro_step(rnd: Round, jobs: torch.Tensor) -> Requests[None]:
    """One micro-step of ``jobs (k,)``, those with a frame left."""
    step, phase = open_step(rnd, jobs)
    phase = after_phase(step, phase)
    plan = plan_loop(rnd, step, phase)
    bursts, members = yield from evaluate_samples(rnd, step, plan)
    if bursts is not None:  # there are bursts (plan.b_ids)
        apply_bursts(rnd, step, plan, bursts)
    push = run_challenges(rnd, step, plan, members)
    if bool(plan.final.any()):
        step.insert.logical_or_(accepted(rnd, step, plan.final))
        step.done.logical_or_(plan.final)
    close_step(rnd, step, plan)
    if push is not None:
        push_drifted(rnd, push)


def open_step(rnd: Round, jobs: torch.Tensor) -> tuple[Step, torch.Tensor]:
    """The jobs' top frames and target cells (START settled: see ``start_frames``), and
    their phases."""
    setup, col = rnd.setup, rnd.setup.col
    k = jobs.shape[0]
    frame = rnd.frames.top[jobs]
    current = rnd.frames.rows[jobs, frame]  # (k, P)
    phase = current[:, col.phase].long()
    n_x = current[:, col.n].long()
    mean_x = current[:, col.sumf] / current[:, col.n]
    local = local_cells(setup, current[:, col.sumbd], current[:, col.n])
    valid_x = (current[:, col.dead] == 0) & (local >= 0)
    target = target_cells(setup, jobs, local, current[:, col.first].long())
    rejected = torch.zeros(k, dtype=torch.bool, device=setup.device)
    phase = start_frames(rnd, jobs, frame, current, phase, target, valid_x, rejected)
    done = rejected.clone()  # the frame finishes this step
    slot = workspace_slots(rnd, jobs, torch.where(done, -1, target))
    members = rnd.workspace.members[jobs, slot]  # (k, D, Q)
    count = rnd.workspace.counts[jobs, slot]
    n_m = members[:, :, col.n]
    member_means = members[:, :, col.sumf] / n_m.clamp(min=1)
    worst = member_means.gather(1, (count - 1).clamp(min=0)[:, None]).squeeze(1)
    full = count == setup.depth
    beaten = full & ~(mean_x > worst)  # x no better than the worst of a full cell
    step = Step(jobs, frame, current, n_x, target, slot, members, count, n_m, worst, full, beaten, done, rejected,
                torch.zeros(k, dtype=torch.bool, device=setup.device))
    return step, phase


def start_frames(rnd: Round, jobs: torch.Tensor, frame: torch.Tensor, current: torch.Tensor, phase: torch.Tensor,
                 target: torch.Tensor, valid_x: torch.Tensor, rejected: torch.Tensor) -> torch.Tensor:
    """START: reject the invalid (into ``rejected``), open the visit histogram, then
    straight into the loop; returns the phases."""
    col = rnd.setup.col
    start = phase == START
    if not bool(start.any()):
        return phase
    rejected |= start & ~valid_x
    s = torch.nonzero(start).squeeze(1)
    visits = rnd.visits
    visits.cells[jobs[s], frame[s]] = -2
    visits.counts[jobs[s], frame[s]] = 0
    visits.cells[jobs[s], frame[s], 0] = target[s]
    visits.counts[jobs[s], frame[s], 0] = 1
    current[s, col.total] = 0
    current[s, col.burst] = rnd.setup.first_burst
    return torch.where(start, LOOP, phase)


def after_phase(step: Step, phase: torch.Tensor) -> torch.Tensor:
    """AFTER: a challenge's re-adds are done; settle an emptied cell, give up, or go on
    (in the loop). Returns the phases."""
    after = (phase == AFTER) & ~step.done
    if not bool(after.any()):
        return phase
    settle = after & (step.count == 0)
    lost = after & ~settle & step.beaten
    step.insert.logical_or_(settle)
    step.done.logical_or_(settle | lost)
    return torch.where(after, LOOP, phase)


def plan_loop(rnd: Round, step: Step, phase: torch.Tensor) -> Plan:
    """LOOP: evaluate x again (a burst), or it has as many samples as the best member
    (``final``); CHALLENGE: sample the cell's members."""
    n_best = step.n_m[:, 0].long()
    loop = (phase == LOOP) & ~step.done
    wants = loop & ((step.count == 0) | (step.n_x < n_best))
    final = loop & ~wants
    challenge = (phase == CHALLENGE) & ~step.done
    samples = torch.where(step.count == 0, 1, (n_best - step.n_x).clamp(min=1))
    samples = samples.minimum(step.current[:, rnd.setup.col.burst].long())
    # A burst into a full cell may end with a challenge: its members' next samples are
    # drawn with the burst (keyed, so unused ones cost time only) to run it at once.
    needs_members = challenge | (wants & step.full & rnd.setup.speculate)
    return Plan(phase.clone(), challenge, final, samples, torch.nonzero(wants).squeeze(1),
                torch.nonzero(needs_members).squeeze(1))


def accepted(rnd: Round, step: Step, final: torch.Tensor) -> torch.Tensor:
    """Of the individuals level with their cell's best member (``final (k,)``), those that
    go in: all, or with drift those with more than half of their visits in the cell."""
    accept = final.clone()
    if rnd.setup.drift:
        f = torch.nonzero(final).squeeze(1)
        jobs, frame = step.jobs[f], step.frame[f]
        visits = (rnd.visits.counts[jobs, frame] * (rnd.visits.cells[jobs, frame] == step.target[f, None])).sum(1)
        accept[f] = visits > torch.div(step.current[f, rnd.setup.col.total].long(), 2, rounding_mode="floor")
    return accept


def insert_members(rnd: Round, step: Step) -> None:
    """Insert the top-frame individuals flagged in ``step.insert`` into their cells by
    mean fitness (an empty cell: position 0); a full cell drops its last member."""
    col, d, arange_d = rnd.setup.col, rnd.setup.depth, rnd.setup.arange_d
    members, count, current = step.members, step.count, step.current
    ids = torch.nonzero(step.insert).squeeze(1)
    mean_x = current[:, col.sumf] / current[:, col.n]
    cell = members[ids]
    c_count = count[ids]
    member_means = cell[..., col.sumf] / cell[..., col.n].clamp(min=1)
    occupied = arange_d < c_count[:, None]
    position = (occupied & ~(mean_x[ids, None] > member_means)).sum(dim=1)
    s = arange_d[None, :]
    shifted = cell.gather(1, torch.where(s < position[:, None], s, s - 1).clamp(min=0)[..., None].expand_as(cell))
    newcomer = (s == position[:, None])[..., None]
    members[ids] = torch.where(newcomer, current[ids, None, : col.member], shifted)
    count[ids] = (c_count + 1).clamp(max=d)


def close_step(rnd: Round, step: Step, plan: Plan) -> None:
    """The step's inserts, then its frames, cells and counts written back into the round;
    finished frames popped."""
    if bool(step.insert.any()):
        insert_members(rnd, step)
    jobs = step.jobs
    step.current[:, rnd.setup.col.phase] = plan.next_phase.to(torch.float64)
    rnd.frames.rows[jobs, step.frame] = step.current
    rnd.workspace.members[jobs, step.slot] = step.members
    rnd.workspace.counts[jobs, step.slot] = step.count
    if bool(step.rejected.any()):
        rnd.tallies.rejected.index_add_(0, jobs, step.rejected.long())
    if bool(step.done.any()):
        rnd.frames.top.index_add_(0, jobs, -step.done.long())
