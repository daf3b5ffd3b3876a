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
"""

from __future__ import annotations

import torch

from dgtorch import native
from dgtorch.checks import finite, finite_rows
from dgtorch.containers.grouping import first_of_runs, rank_in_runs
from dgtorch.grids import CartesianGrid
from dgtorch.noise import key_of
from dgtorch.protocols import evaluations_per_replication
from dgtorch.task import Evaluation

START, LOOP, CHALLENGE, AFTER = range(4)  # protocol phases of a frame


class AdaptiveSampling:
    """The insertion protocol of adaptive sampling; ``container`` is an ``AdaptiveGrid``
    (its ``drift`` flag selects the drifting-elites variant).

    ``first_burst``/``max_burst``: how many plain re-evaluations of one offspring are
    computed in one go; ``speculate_challenges``: sample a full cell's members along with a
    burst into it; ``lookahead``: with drift on a CPU (the native kernel), how many of the
    next offspring have their likely samples drawn along with each batch;
    ``optimistic_passes``: with drift on a CPU, how many guessing passes over the whole
    batch gather the samples it needs before the exact run (see
    ``native.adaptive_drift_run``). All trade discarded evaluations for fewer, larger
    steps; the result is the same either way.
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
        self._backup_cells = None  # cells an optimistic pass may edit (None: the kernel's default)
        self.max_burst, self.first_burst = int(max_burst), int(first_burst)
        self.speculate_challenges = bool(speculate_challenges)
        self.lookahead = int(lookahead)
        self.last_rounds = 0  # rounds (or fetches) the last call needed (diagnostics)
        self.last_passes = []  # the last call's optimistic passes (diagnostics)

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
        first = _evaluate(evaluator, genotypes, key_of(seed, uids, 0))
        evals = evaluations_per_replication(replication, 1, container.num_replications)
        mean_bd = first.descriptors.to(torch.float64)
        local = container.grid.index(mean_bd)
        offspring = {
            "geno": genotypes.to(container.dtype), "uid": uids, "n": torch.ones(n, dtype=torch.long, device=device),
            "sumf": first.fitness.to(torch.float64), "sumbd": mean_bd, "dead": ~first.valid,
            "first": torch.where(local >= 0, replication * container.num_cells + local, -1),
        }
        if type(container.grid) is CartesianGrid and native.usable(container._fitness):
            run = self._run_native_drift if container.drift else self._run_native
            evals += run(container, offspring, replication, evaluator, seed)
            return evals
        pending = torch.arange(n, device=device)
        # drift: per replication, how many of the earliest pending offspring to run (about
        # twice what the last round could commit: committing stops at the first conflict)
        window = torch.full((container.num_replications,), n, dtype=torch.long, device=device)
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
                cells = offspring["first"][pending]
                key = torch.where(cells >= 0, cells, container.scratch_cell + pending)
                earliest = torch.full((int(key.max()) + 1,), n, dtype=torch.long, device=device)
                earliest.scatter_reduce_(0, key, pending, reduce="amin")
                active = pending[earliest[key] == pending]
            batch = _Round(container, evaluator, seed, self, {k: v[active] for k, v in offspring.items()},
                           replication[active])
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
        self.last_rounds = rounds
        return evals

    def _run_native(self, container, offspring, replication, evaluator, seed) -> torch.Tensor:
        """The protocol without drift on a Cartesian grid through the native kernel: lanes
        of one cell's offspring in arrival order, samples drawn in batches as the lanes ask
        for them (the same keyed samples as the rounds above, so the same container and
        counts, bit for bit). Returns the evaluations ``(R,)`` after the first ones."""
        n, depth = replication.shape[0], container.depth
        cells = offspring["first"]
        start, end, order = _lanes(cells + 1)  # by cell (no cell: one lane of rejects), then arrival
        lanes = (start, end, start.clone(), order)
        g, d, dtype = container.genotype_dim, container.descriptor_dim, container.dtype
        state = {
            "geno": offspring["geno"].contiguous(), "uid": offspring["uid"].contiguous(),
            "n": offspring["n"].clone(), "sumf": offspring["sumf"].clone(),
            "sumbd": offspring["sumbd"].clone().contiguous(), "dead": offspring["dead"].clone(),
            "cell": cells.contiguous(), "rep": replication.contiguous(),
            "burst": torch.full((n,), self.first_burst, dtype=torch.long),
            "phase": torch.zeros(n, dtype=torch.long),
            "evals": torch.zeros(container.num_replications, dtype=torch.long),
            "rejected": torch.zeros(container.num_replications, dtype=torch.long),
        }
        table = native.reused_table(d, capacity=8 * n)
        cap = n * (self.max_burst + depth)
        requests = tuple(torch.empty(cap, dtype=torch.long) for _ in range(3))
        work = native.cell_workspace(container)
        rounds = 0
        while True:
            rounds += 1
            wanted = native.adaptive_advance(lanes, state, container, table, requests, work, self.max_burst,
                                             self.speculate_challenges)
            if wanted == 0:
                break
            uid, sample, source = (r[:wanted] for r in requests)
            own = source >= 0
            genotypes = torch.empty(wanted, g, dtype=dtype)
            genotypes[own] = state["geno"][source[own]]
            genotypes[~own] = container._genotypes[-source[~own] - 1]
            _sample_into(table, evaluator, seed, uid, sample, genotypes)
        container.num_rejected += state["rejected"]
        self.last_rounds = rounds
        return state["evals"]

    def _run_native_drift(self, container, offspring, replication, evaluator, seed) -> torch.Tensor:
        """The protocol with drift on a Cartesian grid through the native kernel: the
        sequential program, one replication after another, fetching keyed samples in
        batches (with those it will likely ask for next). Same container and counts as the
        rounds above, bit for bit. Returns the evaluations ``(R,)`` after the first ones."""
        n = replication.shape[0]
        start, end, order = _lanes(replication)  # by replication, then arrival
        lanes = (start, end, order, replication[order][start].contiguous())
        state = {
            "geno": offspring["geno"].contiguous(), "uid": offspring["uid"].contiguous(),
            "n": offspring["n"].contiguous(), "sumf": offspring["sumf"].contiguous(),
            "sumbd": offspring["sumbd"].contiguous(), "dead": offspring["dead"].contiguous(),
            "evals": torch.zeros(container.num_replications, dtype=torch.long),
            "rejected": torch.zeros(container.num_replications, dtype=torch.long),
        }
        table = native.reused_table(container.descriptor_dim, capacity=8 * n)
        fetches = [0]

        def fetch(uid, sample, genotypes):
            fetches[0] += 1
            _sample_into(table, evaluator, seed, uid, sample, genotypes)

        per_individual = self.max_burst + 2 * container.depth
        self.last_passes = native.adaptive_drift_run(
            container, lanes, state, table, fetch, max_burst=self.max_burst, first_burst=self.first_burst,
            lookahead=self.lookahead, member_extra=1, speculate=self.speculate_challenges,
            request_capacity=(self.lookahead + 1) * per_individual, optimistic_passes=self.optimistic_passes,
            backup_cells=self._backup_cells)
        container.num_rejected += state["rejected"]
        self.last_rounds = fetches[0]
        return state["evals"]


def _lanes(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rows grouped by non-negative ``keys (n,)``, arrival order kept inside a group:
    ``order (n,)`` and each group's ``start``/``end`` positions in it."""
    n = keys.shape[0]
    order = torch.argsort(keys * n + torch.arange(n, device=keys.device))
    start = torch.nonzero(first_of_runs(keys[order])).squeeze(1)
    end = torch.cat([start[1:], torch.tensor([n], device=keys.device)])
    return start, end, order


def _sample_into(table, evaluator, seed, uid, sample, genotypes) -> None:
    """Evaluate the keyed samples ``(uid, sample)`` of ``genotypes`` into ``table`` (which
    stores non-finite samples as invalid, as ``_evaluate`` marks them)."""
    samples = evaluator(genotypes, keys=key_of(seed, uid, sample))
    table.add(uid, sample, samples.fitness, samples.descriptors, samples.valid)


def _evaluate(evaluator, genotypes, keys) -> Evaluation:
    """Keyed evaluation; non-finite values make a sample invalid."""
    evaluation = evaluator(genotypes, keys=keys)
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

    Jobs ``(J,)``; frames ``(J, S, P)``: a stack of individuals being added (the offspring,
    then drifted members re-added on top), one packed row each; workspace
    ``(J, W, D, Q)``: copies of the cells a job has touched, ``ws_cell (J, W)`` their flat
    ids, ``ws_count (J, W)`` their member counts. A micro-step moves every job through as
    many protocol phases as it can without a second evaluation.
    """

    def __init__(self, container, evaluator, seed, protocol, offspring, replication):
        self.c, self.evaluator, self.seed = container, evaluator, seed
        self.max_burst, self.first_burst = protocol.max_burst, protocol.first_burst
        self.speculate = protocol.speculate_challenges
        self.drift, self.depth, self.cells = container.drift, container.depth, container.num_cells
        self.rep = replication
        device, j = container.device, replication.shape[0]
        self.device, self.J = device, j
        self.L = L = _Layout(container.genotype_dim, container.descriptor_dim)
        self.evals = torch.zeros(j, dtype=torch.long, device=device)
        self.rejected = torch.zeros(j, dtype=torch.long, device=device)
        rows = torch.zeros(j, 1, L.frame, dtype=torch.float64, device=device)
        rows[:, 0, L.geno] = offspring["geno"].to(torch.float64)
        rows[:, 0, L.uid] = offspring["uid"].to(torch.float64)
        rows[:, 0, L.n] = offspring["n"].to(torch.float64)
        rows[:, 0, L.sumf] = offspring["sumf"]
        rows[:, 0, L.sumbd] = offspring["sumbd"]
        rows[:, 0, L.dead] = offspring["dead"].to(torch.float64)
        rows[:, 0, L.first] = offspring["first"].to(torch.float64)
        rows[:, 0, L.phase] = START
        rows[:, 0, L.burst] = 1
        self.F = rows
        self.sp = torch.zeros(j, dtype=torch.long, device=device)
        self.hist_cell = torch.full((j, 1, 4), -2, dtype=torch.long, device=device)
        self.hist_count = torch.zeros(j, 1, 4, dtype=torch.long, device=device)
        self.ws_cell = torch.full((j, 1), -1, dtype=torch.long, device=device)
        self.ws_used = torch.zeros(j, dtype=torch.long, device=device)
        self.ws_count = torch.zeros(j, 1, dtype=torch.long, device=device)
        self.Wk = torch.zeros(j, 1, self.depth, L.member, dtype=torch.float64, device=device)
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
        self._grow("F", 1, size, 0)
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
            self._grow("Wk", 1, self.ws_cell.shape[1], 0.0)
            self._load(uj, new_slot, uc)
            self.ws_used.index_add_(0, uj, torch.ones_like(uj))
            slot[miss] = new_slot[inverse]
        return slot

    def _load(self, jobs, slots, cells) -> None:
        """Copy flat ``cells`` of the shared container into workspace ``(jobs, slots)``."""
        c, d, L = self.c, self.depth, self.L
        index = (cells[:, None] * d + self.arange_d).reshape(-1)
        rows = torch.cat([c._genotypes[index].to(torch.float64), c._uids[index, None].to(torch.float64),
                          c._samples[index, None].to(torch.float64), c._sum_fitness[index, None],
                          c._sum_descriptors[index]], dim=1)
        self.ws_cell[jobs, slots] = cells
        self.ws_count[jobs, slots] = c._counts[cells]
        self.Wk[jobs, slots] = rows.view(-1, d, L.member)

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
        L, d, k = self.L, self.depth, jobs.shape[0]
        frame = self.sp[jobs]
        X = self.F[jobs, frame]  # (k, P)
        phase = X[:, L.phase].long()
        n_x = X[:, L.n].long()
        mean_x = X[:, L.sumf] / X[:, L.n]
        local = self._local(X[:, L.sumbd], X[:, L.n])
        valid_x = (X[:, L.dead] == 0) & (local >= 0)
        target = self._target(jobs, local, X[:, L.first].long())
        done = torch.zeros(k, dtype=torch.bool, device=self.device)  # frame finishes this step
        rejected = torch.zeros(k, dtype=torch.bool, device=self.device)
        insert = torch.zeros(k, dtype=torch.bool, device=self.device)

        # START: validity, then straight into the loop
        start = phase == START
        if bool(start.any()):
            rejected |= start & ~valid_x
            s = torch.nonzero(start).squeeze(1)
            self.hist_cell[jobs[s], frame[s]] = -2
            self.hist_count[jobs[s], frame[s]] = 0
            self.hist_cell[jobs[s], frame[s], 0] = target[s]
            self.hist_count[jobs[s], frame[s], 0] = 1
            X[s, L.total] = 0
            X[s, L.burst] = self.first_burst
            phase = torch.where(start, LOOP, phase)
        done |= rejected

        slot = self._slots(jobs, torch.where(done, -1, target))
        M = self.Wk[jobs, slot]  # (k, D, Q)
        count = self.ws_count[jobs, slot]
        n_m = M[:, :, L.n]
        members = M[:, :, L.sumf] / n_m.clamp(min=1)
        worst = members.gather(1, (count - 1).clamp(min=0)[:, None]).squeeze(1)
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
        samples = torch.where(count == 0, 1, (n_m[:, 0].long() - n_x).clamp(min=1)).minimum(X[:, L.burst].long())
        # A burst into a full cell may end with a challenge: its members' next samples are
        # drawn with the burst (keyed, so unused ones cost time only) to run it at once.
        needs_members = challenge | (wants & full & self.speculate)
        b_ids = torch.nonzero(wants).squeeze(1)
        m_ids = torch.nonzero(needs_members).squeeze(1)
        b_rows, m_rows = self._evaluate(X, M, count, samples, b_ids, m_ids)
        next_phase = phase.clone()

        if b_ids.numel():
            moved, reject_b, settle_b, challenge_b = self._burst(
                jobs, frame, X, b_ids, target, count, worst, samples, b_rows)
            rejected[b_ids] |= reject_b
            insert[b_ids] |= settle_b
            done[b_ids] |= reject_b | settle_b
            if self.speculate:  # the members were sampled with the burst: challenge now
                next_phase[b_ids] = LOOP
                challenge[b_ids] |= challenge_b
            else:
                next_phase[b_ids] = torch.where(challenge_b, CHALLENGE, LOOP)
            # a plain burst that brought x level with the best member: insert it now
            level = ~(moved | reject_b | settle_b | challenge_b) & (X[b_ids, L.n].long() >= n_m[b_ids, 0].long())
            final[b_ids] |= level
            if bool(moved.any()):
                self._check_moved(jobs, frame, X, b_ids[moved], rejected, done, next_phase)
        c_ids = torch.nonzero(challenge).squeeze(1)
        if c_ids.numel():
            owner = torch.repeat_interleave(m_ids, count[m_ids])  # the member rows' jobs
            rows = _slice(m_rows, 0, owner.shape[0], challenge[owner])
            pushed, settle_c, lost_c = self._challenge(jobs, X, M, count, c_ids, target, rows)
            insert[c_ids] |= settle_c
            done[c_ids] |= settle_c | lost_c
            next_phase[c_ids] = torch.where(pushed, AFTER, LOOP)
        if bool(final.any()):
            accept = final.clone()
            if self.drift:  # more than half of the visits in the target cell
                f = torch.nonzero(final).squeeze(1)
                visits = (self.hist_count[jobs[f], frame[f]] * (self.hist_cell[jobs[f], frame[f]] == target[f, None])).sum(1)
                accept[f] = visits > torch.div(X[f, L.total].long(), 2, rounding_mode="floor")
            insert |= accept
            done |= final

        # inserts: by mean fitness (an empty cell: position 0); a full cell drops its last
        if bool(insert.any()):
            self._insert(M, count, X, insert)
        X[:, L.phase] = next_phase.to(torch.float64)
        self.F[jobs, frame] = X
        self.Wk[jobs, slot] = M
        self.ws_count[jobs, slot] = count
        if bool(rejected.any()):
            self.rejected.index_add_(0, jobs, rejected.long())
        if bool(done.any()):
            self.sp.index_add_(0, jobs, -done.long())
        if c_ids.numel() and bool(pushed.any()):
            self._push(jobs[c_ids][pushed])

    def _check_moved(self, jobs, frame, X, ids, rejected, done, next_phase) -> None:
        """After a burst took x to another cell: the checks of that cell, at once."""
        L = self.L
        x = X[ids]
        local = self._local(x[:, L.sumbd], x[:, L.n])
        valid = (x[:, L.dead] == 0) & (local >= 0)
        target = self._target(jobs[ids], local, x[:, L.first].long())
        slot = self._slots(jobs[ids], torch.where(valid, target, -1))
        count = self.ws_count[jobs[ids], slot]
        cell = self.Wk[jobs[ids], slot]
        members = cell[..., L.sumf] / cell[..., L.n].clamp(min=1)
        worst = members.gather(1, (count - 1).clamp(min=0)[:, None]).squeeze(1)
        settle = valid & (count == 0)
        beaten = valid & ~settle & (count == self.depth) & ~(x[:, L.sumf] / x[:, L.n] > worst)
        rejected[ids] |= ~valid
        done[ids] |= ~valid | settle
        next_phase[ids] = torch.where(beaten, CHALLENGE, LOOP)
        if bool(settle.any()):  # an empty cell: x is its first member
            s = torch.nonzero(settle).squeeze(1)
            new = torch.zeros_like(cell[s])
            new[:, 0] = x[s, : L.member]
            self.Wk[jobs[ids][s], slot[s]] = new
            self.ws_count[jobs[ids][s], slot[s]] = 1

    # ------------------------------------------------------------ phases
    def _evaluate(self, X, M, count, samples, b_ids, c_ids):
        """Samples of the bursting individuals and of the members of ``c_ids``' cells."""
        L = self.L
        genotypes, keys = [], []
        if b_ids.numel():
            k = samples[b_ids]
            owner = torch.repeat_interleave(b_ids, k)
            offset = torch.arange(owner.numel(), device=self.device) - torch.repeat_interleave(torch.cumsum(k, 0) - k, k)
            genotypes.append(X[owner, L.geno])
            keys.append(key_of(self.seed, X[owner, L.uid].long(), X[owner, L.n].long() + offset))
        if c_ids.numel():
            occupied = self.arange_d < count[c_ids][:, None]
            rows = M[c_ids][occupied]  # (members, Q), row-major over challenged jobs
            genotypes.append(rows[:, L.geno])
            keys.append(key_of(self.seed, rows[:, L.uid].long(), rows[:, L.n].long()))
        if not genotypes:
            return None, None
        evaluation = _evaluate(self.evaluator, torch.cat(genotypes).to(self.c.dtype), torch.cat(keys))
        split = genotypes[0].shape[0] if b_ids.numel() else 0
        total = evaluation.fitness.shape[0]
        return (_slice(evaluation, 0, split) if b_ids.numel() else None,
                _slice(evaluation, split, total) if c_ids.numel() else None)

    def _burst(self, jobs, frame, X, ids, target, count, worst, samples, rows):
        """Apply each burst up to its first eventful sample, then decide what comes next.

        Returns, per burst: x moved to another cell, rejected, settles an empty cell,
        challenges its cell."""
        L = self.L
        x = X[ids]
        e, kmax = ids.shape[0], int(samples[ids].max())
        position = torch.arange(kmax, device=self.device)
        inside = position < samples[ids][:, None]
        dd = self.c.descriptor_dim
        values = torch.zeros(e, kmax, 1 + dd, dtype=torch.float64, device=self.device)
        ok = torch.ones(e, kmax, dtype=torch.bool, device=self.device)
        values[inside] = torch.cat([rows.fitness[:, None], rows.descriptors], dim=1).to(torch.float64)
        ok[inside] = rows.valid
        start = torch.cat([x[:, L.sumf, None], x[:, L.sumbd]], dim=1)[:, None]
        sums = torch.cumsum(torch.cat([start, values], dim=1), dim=1)[:, 1:]  # in order, from x's sums
        n = x[:, L.n, None] + position + 1
        mean_f = sums[..., 0] / n
        dead = (x[:, L.dead, None] > 0) | (~ok).cumsum(dim=1).bool()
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
        x[:, L.n] += taken
        x[:, L.sumf] = sums[..., 0].gather(1, pick).squeeze(1)
        x[:, L.sumbd] = sums[..., 1:].gather(1, pick[..., None].expand(-1, 1, dd)).squeeze(1)
        x[:, L.dead] = dead.gather(1, pick).squeeze(1).to(torch.float64)
        x[:, L.total] += taken
        x[:, L.burst] = torch.where(has_event, float(self.first_burst), (2 * x[:, L.burst]).clamp(max=self.max_burst))
        X[ids] = x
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

    def _challenge(self, jobs, X, M, count, ids, target, rows):
        """Re-evaluate every member of the cell, drop the invalid, move the drifted, re-sort.

        Returns, per challenge: drifted members were pushed (x waits for them), the cell
        emptied (x settles it), x lost (still no better than the worst of a full cell)."""
        L, d = self.L, self.depth
        cell = M[ids]  # (e, D, Q)
        c_count = count[ids]
        occupied = self.arange_d < c_count[:, None]
        ok = torch.ones(occupied.shape, dtype=torch.bool, device=self.device)
        ok[occupied] = rows.valid
        cell[..., L.sumf][occupied] += rows.fitness.to(torch.float64)
        cell[..., L.sumbd][occupied] += rows.descriptors.to(torch.float64)
        cell[..., L.n] += occupied.to(torch.float64)
        self.evals.index_add_(0, jobs[ids], c_count)
        n = cell[..., L.n].clamp(min=1)
        local = self.c.grid.index((cell[..., L.sumbd] / n[..., None]).reshape(-1, self.c.descriptor_dim))
        local = local.view(occupied.shape)
        valid = occupied & ok & (local >= 0)
        if self.drift:
            drifted = valid & (self.rep[jobs[ids]][:, None] * self.cells + local != target[ids, None])
        else:
            drifted = torch.zeros_like(valid)
        kept = valid & ~drifted
        mean = torch.where(kept, cell[..., L.sumf] / n, float("-inf"))
        order = torch.argsort(mean, dim=1, descending=True, stable=True)
        new_count = kept.sum(dim=1)
        sorted_cell = cell.gather(1, order[..., None].expand_as(cell))
        sorted_cell[self.arange_d >= new_count[:, None]] = 0.0
        M[ids] = sorted_cell
        count[ids] = new_count
        pushed = drifted.any(dim=1)
        if bool(pushed.any()):
            self._pending_push = cell, drifted, pushed
        # no re-adds to wait for: settle an emptied cell, or give up, now
        worst = (sorted_cell[..., L.sumf] / sorted_cell[..., L.n].clamp(min=1)).gather(
            1, (new_count - 1).clamp(min=0)[:, None]).squeeze(1)
        mean_x = X[ids, L.sumf] / X[ids, L.n]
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
        L = self.L
        rows = torch.zeros(owner.shape[0], L.frame, dtype=torch.float64, device=self.device)
        rows[:, : L.member] = cell[owner, rank]
        rows[:, L.first] = -1
        rows[:, L.phase] = START
        rows[:, L.burst] = 1
        self.F[jobs[owner], depth] = rows
        self.sp.index_add_(0, jobs, per_job)

    def _insert(self, M, count, X, rows) -> None:
        """Insert the top-frame individuals of ``rows`` into their cells by mean fitness."""
        L, d = self.L, self.depth
        ids = torch.nonzero(rows).squeeze(1)
        mean_x = X[:, L.sumf] / X[:, L.n]
        cell = M[ids]
        c_count = count[ids]
        members = cell[..., L.sumf] / cell[..., L.n].clamp(min=1)
        occupied = self.arange_d < c_count[:, None]
        position = (occupied & ~(mean_x[ids, None] > members)).sum(dim=1)
        s = self.arange_d[None, :]
        shifted = cell.gather(1, torch.where(s < position[:, None], s, s - 1).clamp(min=0)[..., None].expand_as(cell))
        newcomer = (s == position[:, None])[..., None]
        M[ids] = torch.where(newcomer, X[ids, None, : L.member], shifted)
        count[ids] = (c_count + 1).clamp(max=d)

    # ------------------------------------------------------------ commit
    def committable(self) -> torch.Tensor:
        """``(J,)`` bool: jobs whose private run equals their sequential run."""
        if not self.drift:
            return torch.ones(self.J, dtype=torch.bool, device=self.device)
        used = torch.arange(self.ws_cell.shape[1], device=self.device) < self.ws_used[:, None]
        owner = torch.nonzero(used)[:, 0]
        cells = self.ws_cell[used]
        order = torch.argsort(cells * self.J + owner)  # by cell, then by arrival
        later = ~first_of_runs(cells[order])
        conflict = torch.zeros(self.J, dtype=torch.bool, device=self.device)
        conflict[owner[order][later]] = True
        arrival = torch.arange(self.J, device=self.device)
        first = torch.full((self.c.num_replications,), self.J, dtype=torch.long, device=self.device)
        first.scatter_reduce_(0, self.rep, torch.where(conflict, arrival, self.J), reduce="amin")
        return arrival < first[self.rep]

    def commit(self, committed: torch.Tensor) -> None:
        """Write the committed jobs' workspace cells into the shared container."""
        c, d, L = self.c, self.depth, self.L
        used = (torch.arange(self.ws_cell.shape[1], device=self.device) < self.ws_used[:, None]) & committed[:, None]
        jobs, slots = torch.nonzero(used, as_tuple=True)
        if jobs.numel():
            cells = self.ws_cell[jobs, slots]
            count = self.ws_count[jobs, slots]
            rows = self.Wk[jobs, slots].reshape(-1, L.member)
            index = (cells[:, None] * d + self.arange_d).reshape(-1)
            occupied = (self.arange_d < count[:, None]).reshape(-1)
            n = rows[:, L.n]
            safe_n = n.clamp(min=1)
            c._genotypes[index] = rows[:, L.geno].to(c.dtype)
            c._uids[index] = torch.where(occupied, rows[:, L.uid], -1.0).long()
            c._samples[index] = n.long()
            c._sum_fitness[index] = rows[:, L.sumf]
            c._sum_descriptors[index] = rows[:, L.sumbd]
            c._fitness[index] = torch.where(occupied, rows[:, L.sumf] / safe_n, float("nan")).to(c.dtype)
            c._descriptors[index] = torch.where(occupied[:, None], rows[:, L.sumbd] / safe_n[:, None], 0.0).to(c.dtype)
            c._counts[cells] = count
        c.num_rejected.index_add_(0, self.rep, torch.where(committed, self.rejected, 0))


def _slice(evaluation: Evaluation, start: int, stop: int, keep: torch.Tensor | None = None) -> Evaluation:
    """Rows ``start:stop`` of an evaluation, optionally only those flagged in ``keep``."""
    parts = (evaluation.fitness[start:stop], evaluation.descriptors[start:stop], evaluation.valid[start:stop])
    if keep is not None:
        parts = tuple(p[keep] for p in parts)
    return Evaluation(*parts)
