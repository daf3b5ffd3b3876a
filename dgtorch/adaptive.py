"""Adaptive sampling (Justesen et al. 2019), with and without drifting elites, batched.

The protocol inserts one offspring at a time in the reference: it is re-evaluated until it
has as many samples as its cell's best member, the cell's members are re-evaluated whenever
it looks no better than the worst of a full cell, and (with drift) members whose mean
descriptor moves are re-added where they now belong. ``docs/variants.md`` gives the exact
rules; ``tests/qd_oracles.py`` holds them as a sequential program.

Batching. Every sample is keyed by (individual, sample number) (``dgtorch.noise``), so the
same sample always has the same noise, whatever order samples are computed in. Offspring
are run in rounds, many at once, each on a private copy of the cells it touches:

- without drift an offspring only ever touches the cell of its first descriptor, so each
  round runs the earliest pending offspring of every cell and all of them commit;
- with drift the cells an offspring touches are only known once it has run: a round runs
  the earliest pending offspring of each replication (all of them at first, then about
  twice what the last round committed), then commits, per replication, the longest
  arrival-order prefix whose touched cells are pairwise disjoint. Those ran exactly as
  they would have one by one; the rest run again (their samples, being keyed, come out
  the same). The commit stops at the first conflict, so with drift a replication advances
  by about sqrt(cells / cells touched) offspring per round: it is the variant that
  batches least within one replication (replications run side by side all the same).

Inside a round offspring advance in lock-step "micro-steps": each takes as many protocol
actions as it can with at most one evaluation call. Runs of plain re-evaluations are taken
in bursts (``first_burst`` samples, doubling up to ``max_burst``) cut at the first sample
that changes the course of the protocol; a burst into a full cell also samples the cell's
members, for the challenge it may end with. Samples past a cut, or for a challenge that
did not happen, are discarded, not counted, and drawn again identically when needed.
Evaluation counts are exact: every sample the sequential protocol takes is counted once.

On a CPU the two protocols have native forms (``dgtorch.kernels``: ``_insert_without_drift``
and ``_insert_with_drift`` below are the torch rules, ``dgtorch/native/adaptive.py`` their C
forms), for any grid; they give the same containers, counts and streams, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dgtorch.checks import finite, finite_rows
from dgtorch.grouping import first_of_runs, rank_in_runs
from dgtorch.kernels import native_form
from dgtorch.noise import key_of
from dgtorch.protocols import evaluations_per_replication
from dgtorch.task import Evaluation, check_evaluator_output

START, LOOP, CHALLENGE, AFTER = range(4)  # protocol phases of a frame


@dataclass(frozen=True)
class Offspring:
    """Offspring after their first sample, all ``(n,)`` but ``genotypes (n, G)`` (the
    container's dtype) and ``sum_descriptors (n, d)``: ids, sample counts, float64 sums of
    their sampled fitness and descriptors, whether a sample was invalid, and the flat cell
    ``replication * C + cell`` of the first descriptor (-1 off the grid)."""

    genotypes: torch.Tensor
    uids: torch.Tensor
    samples: torch.Tensor
    sum_fitness: torch.Tensor
    sum_descriptors: torch.Tensor
    dead: torch.Tensor
    first_cell: torch.Tensor

    def rows(self, index: torch.Tensor) -> "Offspring":
        return Offspring(*(getattr(self, name)[index] for name in self.__dataclass_fields__))


class AdaptiveSampling:
    """The insertion protocol of adaptive sampling; ``container`` is an ``AdaptiveGrid``
    (its ``drift`` flag selects the drifting-elites variant).

    ``first_burst``/``max_burst``: how many plain re-evaluations of one offspring are
    computed in one go; ``speculate_challenges``: sample a full cell's members along with a
    burst into it; ``lookahead``: with drift on a CPU (the native kernel), how many of the
    next offspring have their likely samples drawn along with each batch;
    ``optimistic_passes``: with drift on a CPU, how many guessing passes over the whole
    batch gather the samples it needs before the exact run (see
    ``dgtorch.native.adaptive.adaptive_drift_run``); ``backup_cells``: how many cells such
    a pass may edit (None: the kernel's default). All trade discarded evaluations for
    fewer, larger steps; the result is the same either way.
    """

    name = "adaptive-sampling"

    def __init__(self, max_burst: int = 64, first_burst: int = 4, speculate_challenges: bool = True,
                 lookahead: int = 64, optimistic_passes: int = 8):
        if not 1 <= first_burst <= max_burst:
            raise ValueError(f"need 1 <= first_burst <= max_burst, got {first_burst} and {max_burst}")
        if lookahead < 0:
            raise ValueError(f"lookahead must be >= 0, got {lookahead}")
        if optimistic_passes < 0:
            raise ValueError(f"optimistic_passes must be >= 0, got {optimistic_passes}")
        self.optimistic_passes = int(optimistic_passes)
        self.backup_cells = None  # cells an optimistic pass may edit (None: the kernel's default)
        self.max_burst, self.first_burst = int(max_burst), int(first_burst)
        self.speculate_challenges = bool(speculate_challenges)
        self.lookahead = int(lookahead)
        self.last_rounds = 0  # rounds (or fetches) the last call needed (diagnostics)
        self.last_passes: list[dict] = []  # the last call's optimistic passes (diagnostics)

    def config(self) -> dict:
        return {"name": self.name, "max_burst": self.max_burst, "first_burst": self.first_burst,
                "speculate_challenges": self.speculate_challenges, "lookahead": self.lookahead,
                "optimistic_passes": self.optimistic_passes}

    def __call__(self, container, genotypes, replication, evaluator, generator=None) -> torch.Tensor:
        if getattr(container, "kind", None) != "adaptive":
            raise TypeError("AdaptiveSampling inserts into an AdaptiveGrid")
        device = container.device
        n = genotypes.shape[0]
        if replication is None:
            replication = torch.zeros(n, dtype=torch.long, device=device)
        seed = int(torch.randint(-(2 ** 62), 2 ** 62, (1,), generator=generator, device=device).item())
        uids = container.allocate_uids(n)
        first = _evaluate(evaluator, genotypes, key_of(seed, uids, 0), container.descriptor_dim)
        evals = evaluations_per_replication(replication, 1, container.num_replications)
        mean_bd = first.descriptors.to(torch.float64)
        local = container.grid.index(mean_bd)
        off = (local < -1) | (local >= container.num_cells)
        if bool(off.any()):
            row = int(torch.nonzero(off)[0, 0])
            raise ValueError(f"the grid returned cell id {int(local[row])} for row {row}, outside "
                             f"[0, {container.num_cells}) and not -1")
        offspring = Offspring(genotypes.to(container.dtype), uids, torch.ones(n, dtype=torch.long, device=device),
                              first.fitness.to(torch.float64), mean_bd, ~first.valid,
                              torch.where(local >= 0, replication * container.num_cells + local, -1))
        insert = _insert_with_drift if container.drift else _insert_without_drift
        return evals + insert(self, container, offspring, replication, evaluator, seed)


def _batched_rounds(protocol, container, offspring, replication, evaluator, seed) -> torch.Tensor:
    """The batched torch protocol (any device, any grid): rounds of offspring run side by
    side, each on a private copy of the cells it touches (module docstring). Returns the
    evaluations ``(R,)`` after the first ones."""
    device = container.device
    n = replication.shape[0]
    pending = torch.arange(n, device=device)
    # drift: per replication, how many of the earliest pending offspring to run (about
    # twice what the last round could commit: committing stops at the first conflict)
    window = torch.full((container.num_replications,), n, dtype=torch.long, device=device)
    evals = torch.zeros(container.num_replications, dtype=torch.long, device=device)
    rounds = 0
    while pending.numel():
        rounds += 1
        if container.drift:
            rep = replication[pending]
            order = torch.argsort(rep, stable=True)
            rank = torch.empty_like(order)
            rank[order] = rank_in_runs(rep[order])
            active = pending[rank < window[rep]]
        else:  # the earliest pending offspring of each cell (all with no valid cell)
            cells = offspring.first_cell[pending]
            key = torch.where(cells >= 0, cells, container.scratch_cell + pending)
            earliest = torch.full((int(key.max()) + 1,), n, dtype=torch.long, device=device)
            earliest.scatter_reduce_(0, key, pending, reduce="amin")
            active = pending[earliest[key] == pending]
        batch = _Round(container, evaluator, seed, protocol, offspring.rows(active), replication[active])
        batch.run()
        committed = batch.committable()
        batch.commit(committed)
        committed_per_replication = torch.bincount(replication[active][committed],
                                                   minlength=container.num_replications)
        window = (2 * committed_per_replication).clamp(min=16)
        evals += evaluations_per_replication(replication[active][committed], batch.evals[committed],
                                             container.num_replications)
        done = torch.zeros(n, dtype=torch.bool, device=device)
        done[active[committed]] = True
        pending = pending[~done[pending]]
    protocol.last_rounds = rounds
    return evals


def _reads(protocol, container, *rest) -> tuple[torch.Tensor, ...]:
    return (container.store.fitness,)


@native_form("adaptive_advance", reads=_reads)
def _insert_without_drift(protocol, container, offspring, replication, evaluator, seed) -> torch.Tensor:
    """Adaptive sampling without drift; on a CPU its native form runs instead (adaptive.c:
    lanes of one cell's offspring, samples fetched in batches as the lanes ask for them)."""
    return _batched_rounds(protocol, container, offspring, replication, evaluator, seed)


@native_form("adaptive_drift_run", reads=_reads)
def _insert_with_drift(protocol, container, offspring, replication, evaluator, seed) -> torch.Tensor:
    """Adaptive sampling with drift; on a CPU its native form runs instead (drift.c: the
    sequential program, optimistic passes first)."""
    return _batched_rounds(protocol, container, offspring, replication, evaluator, seed)


def _evaluate(evaluator, genotypes, keys, descriptor_dim: int) -> Evaluation:
    """Keyed evaluation of ``genotypes (n, G)`` with ``keys (n,)``, its output checked
    (``check_evaluator_output``); non-finite values make a sample invalid."""
    evaluation = check_evaluator_output(evaluator(genotypes, keys=keys), evaluator, genotypes.shape[0],
                                        descriptor_dim)
    valid = evaluation.valid & finite(evaluation.fitness) & finite_rows(evaluation.descriptors)
    return Evaluation(evaluation.fitness, evaluation.descriptors, valid)


class _Layout:
    """Column layout of the packed float64 rows: an individual is
    ``[genotype (G) | uid | n | sum_f | sum_bd (d)]``; a frame adds
    ``[dead | first | phase | burst | total]``. Integers up to 2^53 are exact in float64."""

    def __init__(self, g: int, d: int):
        self.geno = slice(0, g)
        self.uid, self.n, self.sumf = g, g + 1, g + 2
        self.sumbd = slice(g + 3, g + 3 + d)
        self.member = g + 3 + d  # width of a member row
        self.dead, self.first, self.phase, self.burst, self.total = range(self.member, self.member + 5)
        self.frame = self.member + 5


class _Round:
    """A set of offspring ("jobs") run together, each on a private workspace of cells.

    ``num_jobs`` jobs ``(J,)``; ``frames (J, S, P)``: a stack of individuals being added
    (the offspring, then drifted members re-added on top), one packed row each (columns:
    ``col``, a ``_Layout``), ``sp (J,)`` the top frame; ``workspace (J, W, D, Q)``: copies
    of the cells a job has touched, ``ws_cell (J, W)`` their flat ids, ``ws_count (J, W)``
    their member counts. A micro-step moves every job through as many protocol phases as
    it can without a second evaluation; in it ``current (k, P)`` is the row each stepping
    job is adding (its top frame) and ``members (k, D, Q)`` its target cell.
    """

    def __init__(self, container, evaluator, seed, protocol, offspring, replication):
        self.c, self.evaluator, self.seed = container, evaluator, seed
        self.max_burst, self.first_burst = protocol.max_burst, protocol.first_burst
        self.speculate = protocol.speculate_challenges
        self.drift, self.depth, self.cells = container.drift, container.depth, container.num_cells
        self.rep = replication
        device, j = container.device, replication.shape[0]
        self.device, self.num_jobs = device, j
        self.col = col = _Layout(container.genotype_dim, container.descriptor_dim)
        self.evals = torch.zeros(j, dtype=torch.long, device=device)
        self.rejected = torch.zeros(j, dtype=torch.long, device=device)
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
        self.frames = rows
        self.sp = torch.zeros(j, dtype=torch.long, device=device)
        self.hist_cell = torch.full((j, 1, 4), -2, dtype=torch.long, device=device)
        self.hist_count = torch.zeros(j, 1, 4, dtype=torch.long, device=device)
        self.ws_cell = torch.full((j, 1), -1, dtype=torch.long, device=device)
        self.ws_used = torch.zeros(j, dtype=torch.long, device=device)
        self.ws_count = torch.zeros(j, 1, dtype=torch.long, device=device)
        self.workspace = torch.zeros(j, 1, self.depth, col.member, dtype=torch.float64, device=device)
        self.arange_d = torch.arange(self.depth, device=device)

    # ------------------------------------------------------------ storage
    def _grow(self, name: str, dim: int, size: int, fill) -> None:
        tensor = getattr(self, name)
        if size <= tensor.shape[dim]:
            return
        shape = list(tensor.shape)
        shape[dim] = max(size, 2 * tensor.shape[dim]) - tensor.shape[dim]
        pad = torch.full(shape, fill, dtype=tensor.dtype, device=self.device)
        setattr(self, name, torch.cat([tensor, pad], dim=dim))

    def _grow_frames(self, size: int) -> None:
        self._grow("frames", 1, size, 0)
        self._grow("hist_cell", 1, size, -2)
        self._grow("hist_count", 1, size, 0)

    def _slots(self, jobs: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """Workspace slot of flat ``cells (k,)`` for ``jobs (k,)``, loading missing ones.

        A cell of -1 (an individual whose mean left the grid, about to be rejected) gets
        slot 0 unloaded: nothing reads it."""
        match = (self.ws_cell[jobs] == cells[:, None]) & (cells[:, None] >= 0)
        found = match.any(dim=1) | (cells < 0)
        slot = match.long().argmax(dim=1)
        if not bool(found.all()):
            miss = torch.nonzero(~found).squeeze(1)
            # distinct (job, cell) pairs; a job loads its new cells into consecutive slots
            span = self.c.scratch_cell + 1
            unique, inverse = torch.unique(jobs[miss] * span + cells[miss], return_inverse=True)
            uj = torch.div(unique, span, rounding_mode="floor")
            uc = unique - uj * span
            new_slot = self.ws_used[uj] + rank_in_runs(uj)  # unique keys come sorted by job
            self._grow("ws_cell", 1, int(new_slot.max()) + 1, -1)
            self._grow("ws_count", 1, self.ws_cell.shape[1], 0)
            self._grow("workspace", 1, self.ws_cell.shape[1], 0.0)
            self._load(uj, new_slot, uc)
            self.ws_used.index_add_(0, uj, torch.ones_like(uj))
            slot[miss] = new_slot[inverse]
        return slot

    def _load(self, jobs, slots, cells) -> None:
        """Copy flat ``cells`` of the shared container into workspace ``(jobs, slots)``."""
        store, d, col = self.c.store, self.depth, self.col
        index = (cells[:, None] * d + self.arange_d).reshape(-1)
        rows = torch.cat([store.genotypes[index].to(torch.float64), store.uids[index, None].to(torch.float64),
                          store.samples[index, None].to(torch.float64), store.sum_fitness[index, None],
                          store.sum_descriptors[index]], dim=1)
        self.ws_cell[jobs, slots] = cells
        self.ws_count[jobs, slots] = store.counts[cells]
        self.workspace[jobs, slots] = rows.view(-1, d, col.member)

    # --------------------------------------------------------------- run
    def run(self) -> None:
        while True:
            running = torch.nonzero(self.sp >= 0).squeeze(1)
            if running.numel() == 0:
                return
            self._micro_step(running)

    def _local(self, sumbd, n) -> torch.Tensor:
        return self.c.grid.index(sumbd / n[..., None])

    def _target(self, jobs, local, first) -> torch.Tensor:
        if not self.drift:
            return first
        return torch.where(local >= 0, self.rep[jobs] * self.cells + local, -1)

    def _micro_step(self, jobs) -> None:
        col, d, k = self.col, self.depth, jobs.shape[0]
        frame = self.sp[jobs]
        current = self.frames[jobs, frame]  # (k, P)
        phase = current[:, col.phase].long()
        n_x = current[:, col.n].long()
        mean_x = current[:, col.sumf] / current[:, col.n]
        local = self._local(current[:, col.sumbd], current[:, col.n])
        valid_x = (current[:, col.dead] == 0) & (local >= 0)
        target = self._target(jobs, local, current[:, col.first].long())
        done = torch.zeros(k, dtype=torch.bool, device=self.device)  # frame finishes this step
        rejected = torch.zeros(k, dtype=torch.bool, device=self.device)
        insert = torch.zeros(k, dtype=torch.bool, device=self.device)

        phase = self._start(jobs, frame, current, phase, target, valid_x, rejected)
        done |= rejected

        slot = self._slots(jobs, torch.where(done, -1, target))
        members = self.workspace[jobs, slot]  # (k, D, Q)
        count = self.ws_count[jobs, slot]
        n_m = members[:, :, col.n]
        member_means = members[:, :, col.sumf] / n_m.clamp(min=1)
        worst = member_means.gather(1, (count - 1).clamp(min=0)[:, None]).squeeze(1)
        full = count == d
        beaten = full & ~(mean_x > worst)  # x no better than the worst of a full cell

        # AFTER: a challenge's re-adds are done; settle an emptied cell, give up, or go on
        after = (phase == AFTER) & ~done
        if bool(after.any()):
            settle = after & (count == 0)
            lost = after & ~settle & beaten
            insert |= settle
            done |= settle | lost
            phase = torch.where(after, LOOP, phase)

        # LOOP: evaluate x again, or it has as many samples as the best member: insert
        loop = (phase == LOOP) & ~done
        wants = loop & ((count == 0) | (n_x < n_m[:, 0].long()))
        final = loop & ~wants
        challenge = (phase == CHALLENGE) & ~done
        samples = torch.where(count == 0, 1, (n_m[:, 0].long() - n_x).clamp(min=1))
        samples = samples.minimum(current[:, col.burst].long())
        # A burst into a full cell may end with a challenge: its members' next samples are
        # drawn with the burst (keyed, so unused ones cost time only) to run it at once.
        needs_members = challenge | (wants & full & self.speculate)
        b_ids = torch.nonzero(wants).squeeze(1)
        m_ids = torch.nonzero(needs_members).squeeze(1)
        b_rows, m_rows = self._evaluate(current, members, count, samples, b_ids, m_ids)
        next_phase = phase.clone()

        if b_ids.numel():
            self._apply_bursts(jobs, frame, current, b_ids, target, count, worst, samples, b_rows, n_m,
                               rejected, insert, done, challenge, final, next_phase)
        c_ids = torch.nonzero(challenge).squeeze(1)
        if c_ids.numel():
            owner = torch.repeat_interleave(m_ids, count[m_ids])  # the member rows' jobs
            rows = _slice(m_rows, 0, owner.shape[0], challenge[owner])
            pushed, settle_c, lost_c = self._challenge(jobs, current, members, count, c_ids, target, rows)
            insert[c_ids] |= settle_c
            done[c_ids] |= settle_c | lost_c
            next_phase[c_ids] = torch.where(pushed, AFTER, LOOP)
        if bool(final.any()):
            insert |= self._accepted(jobs, frame, current, final, target)
            done |= final

        # inserts: by mean fitness (an empty cell: position 0); a full cell drops its last
        if bool(insert.any()):
            self._insert(members, count, current, insert)
        current[:, col.phase] = next_phase.to(torch.float64)
        self.frames[jobs, frame] = current
        self.workspace[jobs, slot] = members
        self.ws_count[jobs, slot] = count
        if bool(rejected.any()):
            self.rejected.index_add_(0, jobs, rejected.long())
        if bool(done.any()):
            self.sp.index_add_(0, jobs, -done.long())
        if c_ids.numel() and bool(pushed.any()):
            self._push(jobs[c_ids][pushed])

    def _start(self, jobs, frame, current, phase, target, valid_x, rejected) -> torch.Tensor:
        """START: reject the invalid, open the visit histogram, then straight into the
        loop; returns the phases."""
        col = self.col
        start = phase == START
        if not bool(start.any()):
            return phase
        rejected |= start & ~valid_x
        s = torch.nonzero(start).squeeze(1)
        self.hist_cell[jobs[s], frame[s]] = -2
        self.hist_count[jobs[s], frame[s]] = 0
        self.hist_cell[jobs[s], frame[s], 0] = target[s]
        self.hist_count[jobs[s], frame[s], 0] = 1
        current[s, col.total] = 0
        current[s, col.burst] = self.first_burst
        return torch.where(start, LOOP, phase)

    def _apply_bursts(self, jobs, frame, current, b_ids, target, count, worst, samples, b_rows, n_m,
                      rejected, insert, done, challenge, final, next_phase) -> None:
        """The bursts' outcomes into the step's flags (in place)."""
        col = self.col
        moved, reject_b, settle_b, challenge_b = self._burst(
            jobs, frame, current, b_ids, target, count, worst, samples, b_rows)
        rejected[b_ids] |= reject_b
        insert[b_ids] |= settle_b
        done[b_ids] |= reject_b | settle_b
        if self.speculate:  # the members were sampled with the burst: challenge now
            next_phase[b_ids] = LOOP
            challenge[b_ids] |= challenge_b
        else:
            next_phase[b_ids] = torch.where(challenge_b, CHALLENGE, LOOP)
        # a plain burst that brought x level with the best member: insert it now
        level = ~(moved | reject_b | settle_b | challenge_b) & (current[b_ids, col.n].long() >= n_m[b_ids, 0].long())
        final[b_ids] |= level
        if bool(moved.any()):
            self._check_moved(jobs, frame, current, b_ids[moved], rejected, done, next_phase)

    def _accepted(self, jobs, frame, current, final, target) -> torch.Tensor:
        """Of the individuals level with their cell's best member (``final``), those that
        go in: all, or with drift those with more than half of their visits in the cell."""
        accept = final.clone()
        if self.drift:
            f = torch.nonzero(final).squeeze(1)
            visits = (self.hist_count[jobs[f], frame[f]]
                      * (self.hist_cell[jobs[f], frame[f]] == target[f, None])).sum(1)
            accept[f] = visits > torch.div(current[f, self.col.total].long(), 2, rounding_mode="floor")
        return accept

    def _check_moved(self, jobs, frame, current, ids, rejected, done, next_phase) -> None:
        """After a burst took x to another cell: the checks of that cell, at once."""
        col = self.col
        x = current[ids]
        local = self._local(x[:, col.sumbd], x[:, col.n])
        valid = (x[:, col.dead] == 0) & (local >= 0)
        target = self._target(jobs[ids], local, x[:, col.first].long())
        slot = self._slots(jobs[ids], torch.where(valid, target, -1))
        count = self.ws_count[jobs[ids], slot]
        cell = self.workspace[jobs[ids], slot]
        member_means = cell[..., col.sumf] / cell[..., col.n].clamp(min=1)
        worst = member_means.gather(1, (count - 1).clamp(min=0)[:, None]).squeeze(1)
        settle = valid & (count == 0)
        beaten = valid & ~settle & (count == self.depth) & ~(x[:, col.sumf] / x[:, col.n] > worst)
        rejected[ids] |= ~valid
        done[ids] |= ~valid | settle
        next_phase[ids] = torch.where(beaten, CHALLENGE, LOOP)
        if bool(settle.any()):  # an empty cell: x is its first member
            s = torch.nonzero(settle).squeeze(1)
            new = torch.zeros_like(cell[s])
            new[:, 0] = x[s, : col.member]
            self.workspace[jobs[ids][s], slot[s]] = new
            self.ws_count[jobs[ids][s], slot[s]] = 1

    # ------------------------------------------------------------ phases
    def _evaluate(self, current, members, count, samples, b_ids, c_ids):
        """Samples of the bursting individuals and of the members of ``c_ids``' cells."""
        col = self.col
        genotypes, keys = [], []
        if b_ids.numel():
            k = samples[b_ids]
            owner = torch.repeat_interleave(b_ids, k)
            offset = (torch.arange(owner.numel(), device=self.device)
                      - torch.repeat_interleave(torch.cumsum(k, 0) - k, k))
            genotypes.append(current[owner, col.geno])
            keys.append(key_of(self.seed, current[owner, col.uid].long(), current[owner, col.n].long() + offset))
        if c_ids.numel():
            occupied = self.arange_d < count[c_ids][:, None]
            rows = members[c_ids][occupied]  # (members, Q), row-major over challenged jobs
            genotypes.append(rows[:, col.geno])
            keys.append(key_of(self.seed, rows[:, col.uid].long(), rows[:, col.n].long()))
        if not genotypes:
            return None, None
        evaluation = _evaluate(self.evaluator, torch.cat(genotypes).to(self.c.dtype), torch.cat(keys),
                               self.c.descriptor_dim)
        split = genotypes[0].shape[0] if b_ids.numel() else 0
        total = evaluation.fitness.shape[0]
        return (_slice(evaluation, 0, split) if b_ids.numel() else None,
                _slice(evaluation, split, total) if c_ids.numel() else None)

    def _burst(self, jobs, frame, current, ids, target, count, worst, samples, rows):
        """Apply each burst up to its first eventful sample, then decide what comes next.

        Returns, per burst: x moved to another cell, rejected, settles an empty cell,
        challenges its cell."""
        col = self.col
        x = current[ids]
        e, kmax = ids.shape[0], int(samples[ids].max())
        position = torch.arange(kmax, device=self.device)
        inside = position < samples[ids][:, None]
        dd = self.c.descriptor_dim
        values = torch.zeros(e, kmax, 1 + dd, dtype=torch.float64, device=self.device)
        ok = torch.ones(e, kmax, dtype=torch.bool, device=self.device)
        values[inside] = torch.cat([rows.fitness[:, None], rows.descriptors], dim=1).to(torch.float64)
        ok[inside] = rows.valid
        start = torch.cat([x[:, col.sumf, None], x[:, col.sumbd]], dim=1)[:, None]
        sums = torch.cumsum(torch.cat([start, values], dim=1), dim=1)[:, 1:]  # in order, from x's sums
        n = x[:, col.n, None] + position + 1
        mean_f = sums[..., 0] / n
        dead = (x[:, col.dead, None] > 0) | (~ok).cumsum(dim=1).bool()
        local = self.c.grid.index((sums[..., 1:] / n[..., None]).reshape(-1, dd)).view(e, kmax)
        valid = ~dead & (local >= 0)
        t = target[ids]
        if self.drift:
            cell = torch.where(local >= 0, self.rep[jobs[ids]][:, None] * self.cells + local, -1)
        else:
            cell = t[:, None].expand(e, kmax)
        c_count, c_worst = count[ids], worst[ids]
        beaten = (c_count == self.depth)[:, None] & ~(mean_f > c_worst[:, None])
        event = (~valid | (cell != t[:, None]) | (c_count == 0)[:, None] | beaten) & inside
        has_event = event.any(dim=1)
        last = torch.where(has_event, event.long().argmax(dim=1), samples[ids] - 1)
        pick = last[:, None]
        taken = last + 1
        x[:, col.n] += taken
        x[:, col.sumf] = sums[..., 0].gather(1, pick).squeeze(1)
        x[:, col.sumbd] = sums[..., 1:].gather(1, pick[..., None].expand(-1, 1, dd)).squeeze(1)
        x[:, col.dead] = dead.gather(1, pick).squeeze(1).to(torch.float64)
        x[:, col.total] += taken
        x[:, col.burst] = torch.where(has_event, float(self.first_burst),
                                      (2 * x[:, col.burst]).clamp(max=self.max_burst))
        current[ids] = x
        self.evals.index_add_(0, jobs[ids], taken)
        final_cell = cell.gather(1, pick).squeeze(1)
        moved = final_cell != t
        if self.drift:  # visits: every sample before the cut stayed in the target
            self._visit(jobs[ids], frame[ids], t, last + (~moved).long())
            m = torch.nonzero(moved).squeeze(1)
            if m.numel():
                self._visit(jobs[ids][m], frame[ids][m], final_cell[m], torch.ones_like(m))
        # what the event means, when x is still aiming at the same cell
        still = has_event & ~moved
        ok_last = valid.gather(1, pick).squeeze(1)
        reject = still & ~ok_last
        settle = still & ok_last & (c_count == 0)
        challenge = still & ok_last & ~settle & beaten.gather(1, pick).squeeze(1)
        return has_event & moved, reject, settle, challenge

    def _visit(self, jobs, frame, cells, counts) -> None:
        """Add ``counts`` visits of ``cells`` to the frames' visit histograms."""
        table = self.hist_cell[jobs, frame]
        match = table == cells[:, None]
        found = match.any(dim=1)
        free = table == -2
        if bool((~found & ~free.any(dim=1)).any()):
            self._grow("hist_cell", 2, 2 * table.shape[1], -2)
            self._grow("hist_count", 2, 2 * table.shape[1], 0)
            return self._visit(jobs, frame, cells, counts)
        slot = torch.where(found, match.long().argmax(dim=1), free.long().argmax(dim=1))
        self.hist_cell[jobs, frame, slot] = cells
        self.hist_count[jobs, frame, slot] += counts

    def _challenge(self, jobs, current, members, count, ids, target, rows):
        """Re-evaluate every member of the cell, drop the invalid, move the drifted, re-sort.

        Returns, per challenge: drifted members were pushed (x waits for them), the cell
        emptied (x settles it), x lost (still no better than the worst of a full cell)."""
        col, d = self.col, self.depth
        cell = members[ids]  # (e, D, Q)
        c_count = count[ids]
        occupied = self.arange_d < c_count[:, None]
        ok = torch.ones(occupied.shape, dtype=torch.bool, device=self.device)
        ok[occupied] = rows.valid
        cell[..., col.sumf][occupied] += rows.fitness.to(torch.float64)
        cell[..., col.sumbd][occupied] += rows.descriptors.to(torch.float64)
        cell[..., col.n] += occupied.to(torch.float64)
        self.evals.index_add_(0, jobs[ids], c_count)
        n = cell[..., col.n].clamp(min=1)
        local = self.c.grid.index((cell[..., col.sumbd] / n[..., None]).reshape(-1, self.c.descriptor_dim))
        local = local.view(occupied.shape)
        valid = occupied & ok & (local >= 0)
        if self.drift:
            drifted = valid & (self.rep[jobs[ids]][:, None] * self.cells + local != target[ids, None])
        else:
            drifted = torch.zeros_like(valid)
        kept = valid & ~drifted
        mean = torch.where(kept, cell[..., col.sumf] / n, float("-inf"))
        order = torch.argsort(mean, dim=1, descending=True, stable=True)
        new_count = kept.sum(dim=1)
        sorted_cell = cell.gather(1, order[..., None].expand_as(cell))
        sorted_cell[self.arange_d >= new_count[:, None]] = 0.0
        members[ids] = sorted_cell
        count[ids] = new_count
        pushed = drifted.any(dim=1)
        if bool(pushed.any()):
            self._pending_push = cell, drifted, pushed
        # no re-adds to wait for: settle an emptied cell, or give up, now
        worst = (sorted_cell[..., col.sumf] / sorted_cell[..., col.n].clamp(min=1)).gather(
            1, (new_count - 1).clamp(min=0)[:, None]).squeeze(1)
        mean_x = current[ids, col.sumf] / current[ids, col.n]
        settle = ~pushed & (new_count == 0)
        lost = ~pushed & ~settle & (new_count == d) & ~(mean_x > worst)
        return pushed, settle, lost

    def _push(self, jobs) -> None:
        """Stack the drifted members of the challenges just run (first-ranked on top)."""
        cell, drifted, pushed = self._pending_push
        cell, drifted = cell[pushed], drifted[pushed]
        per_job = drifted.sum(dim=1)
        self._grow_frames(int((self.sp[jobs] + per_job).max()) + 1)
        owner, rank = torch.nonzero(drifted, as_tuple=True)
        before = torch.cumsum(drifted.long(), dim=1)[owner, rank] - 1
        depth = self.sp[jobs][owner] + per_job[owner] - before
        col = self.col
        rows = torch.zeros(owner.shape[0], col.frame, dtype=torch.float64, device=self.device)
        rows[:, : col.member] = cell[owner, rank]
        rows[:, col.first] = -1
        rows[:, col.phase] = START
        rows[:, col.burst] = 1
        self.frames[jobs[owner], depth] = rows
        self.sp.index_add_(0, jobs, per_job)

    def _insert(self, members, count, current, rows) -> None:
        """Insert the top-frame individuals of ``rows`` into their cells by mean fitness."""
        col, d = self.col, self.depth
        ids = torch.nonzero(rows).squeeze(1)
        mean_x = current[:, col.sumf] / current[:, col.n]
        cell = members[ids]
        c_count = count[ids]
        member_means = cell[..., col.sumf] / cell[..., col.n].clamp(min=1)
        occupied = self.arange_d < c_count[:, None]
        position = (occupied & ~(mean_x[ids, None] > member_means)).sum(dim=1)
        s = self.arange_d[None, :]
        shifted = cell.gather(1, torch.where(s < position[:, None], s, s - 1).clamp(min=0)[..., None].expand_as(cell))
        newcomer = (s == position[:, None])[..., None]
        members[ids] = torch.where(newcomer, current[ids, None, : col.member], shifted)
        count[ids] = (c_count + 1).clamp(max=d)

    # ------------------------------------------------------------ commit
    def committable(self) -> torch.Tensor:
        """``(J,)`` bool: jobs whose private run equals their sequential run."""
        if not self.drift:
            return torch.ones(self.num_jobs, dtype=torch.bool, device=self.device)
        used = torch.arange(self.ws_cell.shape[1], device=self.device) < self.ws_used[:, None]
        owner = torch.nonzero(used)[:, 0]
        cells = self.ws_cell[used]
        order = torch.argsort(cells * self.num_jobs + owner)  # by cell, then by arrival
        later = ~first_of_runs(cells[order])
        conflict = torch.zeros(self.num_jobs, dtype=torch.bool, device=self.device)
        conflict[owner[order][later]] = True
        arrival = torch.arange(self.num_jobs, device=self.device)
        first = torch.full((self.c.num_replications,), self.num_jobs, dtype=torch.long, device=self.device)
        first.scatter_reduce_(0, self.rep, torch.where(conflict, arrival, self.num_jobs), reduce="amin")
        return arrival < first[self.rep]

    def commit(self, committed: torch.Tensor) -> None:
        """Write the committed jobs' workspace cells into the shared container."""
        c, store, d, col = self.c, self.c.store, self.depth, self.col
        used = (torch.arange(self.ws_cell.shape[1], device=self.device) < self.ws_used[:, None]) & committed[:, None]
        jobs, slots = torch.nonzero(used, as_tuple=True)
        if jobs.numel():
            cells = self.ws_cell[jobs, slots]
            count = self.ws_count[jobs, slots]
            rows = self.workspace[jobs, slots].reshape(-1, col.member)
            index = (cells[:, None] * d + self.arange_d).reshape(-1)
            occupied = (self.arange_d < count[:, None]).reshape(-1)
            n = rows[:, col.n]
            safe_n = n.clamp(min=1)
            store.genotypes[index] = rows[:, col.geno].to(c.dtype)
            store.uids[index] = torch.where(occupied, rows[:, col.uid], -1.0).long()
            store.samples[index] = n.long()
            store.sum_fitness[index] = rows[:, col.sumf]
            store.sum_descriptors[index] = rows[:, col.sumbd]
            store.fitness[index] = torch.where(occupied, rows[:, col.sumf] / safe_n, float("nan")).to(c.dtype)
            store.descriptors[index] = torch.where(occupied[:, None], rows[:, col.sumbd] / safe_n[:, None],
                                                   0.0).to(c.dtype)
            store.counts[cells] = count
        store.rejected.index_add_(0, self.rep, torch.where(committed, self.rejected, 0))


def _slice(evaluation: Evaluation, start: int, stop: int, keep: torch.Tensor | None = None) -> Evaluation:
    """Rows ``start:stop`` of an evaluation, optionally only those flagged in ``keep``."""
    parts: tuple[torch.Tensor, ...] = (evaluation.fitness[start:stop], evaluation.descriptors[start:stop],
                                       evaluation.valid[start:stop])
    if keep is not None:
        parts = tuple(p[keep] for p in parts)
    return Evaluation(*parts)
