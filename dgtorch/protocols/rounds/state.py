"""The state of one round of the batched adaptive-sampling protocol, as records, and the
functions that build, grow and load it (``dgtorch.protocols.rounds``).

A round runs ``J`` offspring ("jobs") side by side, each on a private workspace of cells.
Every individual in play is one packed float64 row (``Layout``). The records:

- ``RoundSetup`` (frozen): what a round never changes: the container and the call's
  seed, the protocol's burst settings, each job's replication ``(J,)``;
- ``Frames``: per job a stack of ``S`` frames ``rows (J, S, P)``, the individuals being
  added (the offspring, then drifted members re-added on top), and ``top (J,)``, the top
  frame (-1 once the job is done);
- ``Visits``: per frame a histogram of the cells its individual visited, ``cells (J, S, H)``
  (-2 in free entries) and ``counts (J, S, H)``;
- ``Workspace``: copies of the cells each job has touched: ``members (J, W, D, Q)``, their
  flat ids ``cells (J, W)`` (-1 unused), member ``counts (J, W)`` and ``used (J,)`` slots;
- ``Tallies`` (frozen): evaluations and rejections per job, ``(J,)`` each;
- ``Round`` (frozen): the above together. ``Frames``, ``Visits`` and ``Workspace`` are
  plain dataclasses: growing one replaces its tensors (``grown``).

A micro-step (``dgtorch.protocols.rounds.step``) works on ``k`` of the jobs: ``Step`` is
its view of them (their top frames and target cells), ``Plan`` what it evaluates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import torch

from dgtorch.grouping import rank_in_runs
from dgtorch.types import Offspring

if TYPE_CHECKING:
    from dgtorch.containers.adaptive import AdaptiveGrid

START, LOOP, CHALLENGE, AFTER = range(4)  # protocol phases of a frame


class BurstSettings(Protocol):
    """The protocol's settings a round reads (``AdaptiveSampling`` has them)."""

    max_burst: int
    first_burst: int
    speculate_challenges: bool


@dataclass(frozen=True)
class Layout:
    """Column layout of the packed float64 rows: an individual (a member row, ``member``
    wide) is ``[genotype (G) | uid | n | sum_f | sum_bd (d)]``; a frame (``frame`` wide)
    adds ``[dead | first | phase | burst | total]``. Integers up to 2^53 are exact in float64."""

    geno: slice
    uid: int
    n: int
    sumf: int
    sumbd: slice
    member: int
    dead: int
    first: int
    phase: int
    burst: int
    total: int
    frame: int


def layout(g: int, d: int) -> Layout:
    """The ``Layout`` of rows for ``g`` genes and ``d`` descriptor dimensions."""
    member = g + 3 + d
    return Layout(geno=slice(0, g), uid=g, n=g + 1, sumf=g + 2, sumbd=slice(g + 3, g + 3 + d), member=member,
                  dead=member, first=member + 1, phase=member + 2, burst=member + 3, total=member + 4,
                  frame=member + 5)


@dataclass(frozen=True)
class RoundSetup:
    """What a round never changes: the ``AdaptiveGrid``, the call's noise ``seed``, the
    protocol's ``max_burst``, ``first_burst`` and ``speculate`` (sample a full cell's
    members with a burst into it), each job's ``replication (J,)``, the row ``col`` layout
    and ``arange_d (D,)``."""

    container: AdaptiveGrid
    seed: int
    max_burst: int
    first_burst: int
    speculate: bool
    replication: torch.Tensor
    col: Layout
    arange_d: torch.Tensor

    @property
    def drift(self) -> bool:
        return self.container.drift

    @property
    def depth(self) -> int:
        return self.container.depth

    @property
    def cells(self) -> int:
        """``C``, the cells of one replication."""
        return self.container.num_cells

    @property
    def device(self) -> torch.device:
        return self.container.device

    @property
    def num_jobs(self) -> int:
        return self.replication.shape[0]


@dataclass
class Frames:
    """Per job a stack of individuals being added: ``rows (J, S, P)``, ``top (J,)``."""

    rows: torch.Tensor
    top: torch.Tensor


@dataclass
class Visits:
    """Per frame the cells its individual visited: ``cells (J, S, H)`` (-2: free) and
    ``counts (J, S, H)``."""

    cells: torch.Tensor
    counts: torch.Tensor


@dataclass
class Workspace:
    """Per job private copies of the cells it touched: ``members (J, W, D, Q)`` (member
    rows), ``cells (J, W)`` flat ids (-1: unused), ``counts (J, W)``, ``used (J,)``."""

    members: torch.Tensor
    cells: torch.Tensor
    counts: torch.Tensor
    used: torch.Tensor


@dataclass(frozen=True)
class Tallies:
    """Per job ``evals (J,)`` evaluations spent and ``rejected (J,)`` rows rejected (in place)."""

    evals: torch.Tensor
    rejected: torch.Tensor


@dataclass(frozen=True)
class Round:
    """One round: its setup, frames, visit histograms, workspace and tallies."""

    setup: RoundSetup
    frames: Frames
    visits: Visits
    workspace: Workspace
    tallies: Tallies


@dataclass(frozen=True)
class Step:
    """A micro-step's view of its ``k`` jobs (tensors edited in place by the step):
    ``jobs (k,)``, their top ``frame (k,)``, the row ``current (k, P)`` each is adding, its
    ``n_x (k,)`` samples, ``target (k,)`` flat cell and workspace ``slot (k,)``, that
    cell's ``members (k, D, Q)``, ``count (k,)``, member sample counts ``n_m (k, D)`` (a
    view of ``members``) and worst mean ``worst (k,)``; ``full``/``beaten (k,)``: the cell
    is full / and x is no better than its worst; the outcome flags ``done``, ``rejected``
    and ``insert (k,)``."""

    jobs: torch.Tensor
    frame: torch.Tensor
    current: torch.Tensor
    n_x: torch.Tensor
    target: torch.Tensor
    slot: torch.Tensor
    members: torch.Tensor
    count: torch.Tensor
    n_m: torch.Tensor
    worst: torch.Tensor
    full: torch.Tensor
    beaten: torch.Tensor
    done: torch.Tensor
    rejected: torch.Tensor
    insert: torch.Tensor


@dataclass(frozen=True)
class Plan:
    """What a micro-step does after its phase checks, all ``(k,)`` (edited in place):
    ``next_phase``, ``challenge`` (re-evaluate the cell's members), ``final`` (x has as
    many samples as the cell's best member), ``samples`` per burst; ``b_ids`` the bursting
    jobs' positions and ``m_ids`` those whose cell's members are sampled."""

    next_phase: torch.Tensor
    challenge: torch.Tensor
    final: torch.Tensor
    samples: torch.Tensor
    b_ids: torch.Tensor
    m_ids: torch.Tensor


def new_round(container: AdaptiveGrid, seed: int, settings: BurstSettings, offspring: Offspring,
              replication: torch.Tensor) -> Round:
    """A round of ``offspring`` (``J`` jobs, ``replication (J,)``), one frame each, with an
    empty workspace."""
    device, j, depth = container.device, replication.shape[0], container.depth
    col = layout(container.genotype_dim, container.descriptor_dim)
    setup = RoundSetup(container, seed, settings.max_burst, settings.first_burst,
                       settings.speculate_challenges, replication, col, torch.arange(depth, device=device))
    tallies = Tallies(torch.zeros(j, dtype=torch.long, device=device), torch.zeros(j, dtype=torch.long, device=device))
    rows = torch.zeros(j, 1, col.frame, dtype=torch.float64, device=device)
    rows[:, 0, col.geno] = offspring.genotypes.to(torch.float64)
    rows[:, 0, col.uid] = offspring.uids.to(torch.float64)
    rows[:, 0, col.n] = offspring.samples.to(torch.float64)
    rows[:, 0, col.sumf] = offspring.sum_fitness
    rows[:, 0, col.sumbd] = offspring.sum_descriptors
    rows[:, 0, col.dead] = offspring.dead.to(torch.float64)
    rows[:, 0, col.first] = offspring.first_cell.to(torch.float64)
    rows[:, 0, col.phase] = START
    rows[:, 0, col.burst] = 1
    frames = Frames(rows, torch.zeros(j, dtype=torch.long, device=device))
    visits = Visits(torch.full((j, 1, 4), -2, dtype=torch.long, device=device),
                    torch.zeros(j, 1, 4, dtype=torch.long, device=device))
    workspace = Workspace(torch.zeros(j, 1, depth, col.member, dtype=torch.float64, device=device),
                          torch.full((j, 1), -1, dtype=torch.long, device=device),
                          torch.zeros(j, 1, dtype=torch.long, device=device),
                          torch.zeros(j, dtype=torch.long, device=device))
    return Round(setup, frames, visits, workspace, tallies)


def grown(tensor: torch.Tensor, dim: int, size: int, fill: float) -> torch.Tensor:
    """``tensor`` with at least ``size`` entries along ``dim`` (at least doubled when it
    grows), the new ones ``fill``; ``tensor`` itself when it is large enough."""
    if size <= tensor.shape[dim]:
        return tensor
    shape = list(tensor.shape)
    shape[dim] = max(size, 2 * tensor.shape[dim]) - tensor.shape[dim]
    pad = torch.full(shape, fill, dtype=tensor.dtype, device=tensor.device)
    return torch.cat([tensor, pad], dim=dim)


def grow_frames(rnd: Round, size: int) -> None:
    """Room for ``size`` frames per job, with their visit histograms."""
    rnd.frames.rows = grown(rnd.frames.rows, 1, size, 0)
    rnd.visits.cells = grown(rnd.visits.cells, 1, size, -2)
    rnd.visits.counts = grown(rnd.visits.counts, 1, size, 0)


def grow_histograms(rnd: Round, size: int) -> None:
    """Room for ``size`` cells in every visit histogram."""
    rnd.visits.cells = grown(rnd.visits.cells, 2, size, -2)
    rnd.visits.counts = grown(rnd.visits.counts, 2, size, 0)


def workspace_slots(rnd: Round, jobs: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Workspace slot of flat ``cells (k,)`` for ``jobs (k,)``, loading missing ones.

    A cell of -1 (an individual whose mean left the grid, about to be rejected) gets
    slot 0 unloaded: nothing reads it."""
    space = rnd.workspace
    match = (space.cells[jobs] == cells[:, None]) & (cells[:, None] >= 0)
    found = match.any(dim=1) | (cells < 0)
    slot = match.long().argmax(dim=1)
    if not bool(found.all()):
        miss = torch.nonzero(~found).squeeze(1)
        # distinct (job, cell) pairs; a job loads its new cells into consecutive slots
        span = rnd.setup.container.scratch_cell + 1
        unique, inverse = torch.unique(jobs[miss] * span + cells[miss], return_inverse=True)
        uj = torch.div(unique, span, rounding_mode="floor")
        uc = unique - uj * span
        new_slot = space.used[uj] + rank_in_runs(uj)  # unique keys come sorted by job
        space.cells = grown(space.cells, 1, int(new_slot.max()) + 1, -1)
        space.counts = grown(space.counts, 1, space.cells.shape[1], 0)
        space.members = grown(space.members, 1, space.cells.shape[1], 0.0)
        load_cells(rnd, uj, new_slot, uc)
        space.used.index_add_(0, uj, torch.ones_like(uj))
        slot[miss] = new_slot[inverse]
    return slot


def load_cells(rnd: Round, jobs: torch.Tensor, slots: torch.Tensor, cells: torch.Tensor) -> None:
    """Copy flat ``cells (k,)`` of the shared container into workspace ``(jobs, slots)``."""
    store, d, col = rnd.setup.container.store, rnd.setup.depth, rnd.setup.col
    index = (cells[:, None] * d + rnd.setup.arange_d).reshape(-1)
    rows = torch.cat([store.genotypes[index].to(torch.float64), store.uids[index, None].to(torch.float64),
                      store.samples[index, None].to(torch.float64), store.sum_fitness[index, None],
                      store.sum_descriptors[index]], dim=1)
    rnd.workspace.cells[jobs, slots] = cells
    rnd.workspace.counts[jobs, slots] = store.counts[cells]
    rnd.workspace.members[jobs, slots] = rows.view(-1, d, col.member)


def local_cells(setup: RoundSetup, sumbd: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """The grid's cell of each mean descriptor ``sumbd / n`` (-1 off the grid)."""
    return setup.container.grid.index(sumbd / n[..., None])


def target_cells(setup: RoundSetup, jobs: torch.Tensor, local: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
    """The flat cell each individual aims at: its first cell without drift, else the
    ``local`` cell of its mean in its job's replication (-1 off the grid)."""
    if not setup.drift:
        return first
    return torch.where(local >= 0, setup.replication[jobs] * setup.cells + local, -1)
