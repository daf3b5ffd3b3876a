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
  every pending offspring, then commits, per replication, the longest arrival-order prefix
  whose touched cells are pairwise disjoint. Those ran exactly as they would have one by
  one; the rest run again next round (their samples, being keyed, come out the same).

Inside a round offspring advance in lock-step "micro-steps", one protocol action each.
Runs of plain re-evaluations are taken in bursts (1, 2, 4, ... samples at once) cut at the
first sample that changes the course of the protocol; samples past the cut are discarded,
not counted, and drawn again identically when needed. Evaluation counts are exact: every
sample the sequential protocol takes is counted once.
"""

from __future__ import annotations

import torch

from dgtorch.noise import key_of
from dgtorch.protocols import evaluations_per_replication
from dgtorch.task import Evaluation

START, LOOP, CHECK, CHALLENGE, AFTER = range(5)
_FIELDS = ("geno", "uid", "n", "sumf", "sumbd", "dead", "first", "phase", "burst", "total")


class AdaptiveSampling:
    """The insertion protocol of adaptive sampling; ``container`` is an ``AdaptiveGrid``
    (its ``drift`` flag selects the drifting-elites variant).

    ``max_burst``: the most plain re-evaluations of one offspring computed in one go.
    """

    name = "adaptive-sampling"

    def __init__(self, max_burst: int = 64):
        if max_burst < 1:
            raise ValueError(f"max_burst must be >= 1, got {max_burst}")
        self.max_burst = int(max_burst)
        self.last_rounds = 0  # rounds the last call needed (diagnostics)

    def config(self) -> dict:
        return {"name": self.name, "max_burst": self.max_burst}

    def __call__(self, container, genotypes, replication, evaluator, generator=None) -> torch.Tensor:
        if getattr(container, "kind", None) != "adaptive":
            raise TypeError("AdaptiveSampling inserts into an AdaptiveGrid")
        device = container.device
        n = genotypes.shape[0]
        if replication is None:
            replication = torch.zeros(n, dtype=torch.long, device=device)
        seed = int(torch.randint(-(2 ** 62), 2 ** 62, (1,), generator=generator, device=device).item())
        uids = container.allocate_uids(n)
        first = _evaluate(evaluator, genotypes, key_of(seed, uids, 0), container)
        evals = evaluations_per_replication(replication, 1, container.num_replications)
        mean_bd = first.descriptors.to(torch.float64)
        local = container.grid.index(mean_bd)
        offspring = {
            "geno": genotypes.to(container.dtype), "uid": uids, "n": torch.ones(n, dtype=torch.long, device=device),
            "sumf": first.fitness.to(torch.float64), "sumbd": mean_bd, "dead": ~first.valid,
            "first": torch.where(local >= 0, replication * container.num_cells + local, -1),
        }
        pending = torch.arange(n, device=device)
        rounds = 0
        while pending.numel():
            rounds += 1
            if container.drift:
                active = pending
            else:  # the earliest pending offspring of each cell (all with no valid cell)
                cells = offspring["first"][pending]
                key = torch.where(cells >= 0, cells, container.scratch_cell + pending)
                earliest = torch.full((int(key.max()) + 1,), n, dtype=torch.long, device=device)
                earliest.scatter_reduce_(0, key, pending, reduce="amin")
                active = pending[earliest[key] == pending]
            batch = _Round(container, evaluator, seed, self.max_burst,
                           {k: v[active] for k, v in offspring.items()}, replication[active])
            batch.run()
            committed = batch.committable()
            batch.commit(committed)
            evals += evaluations_per_replication(replication[active][committed], batch.evals[committed],
                                                 container.num_replications)
            done = torch.zeros(n, dtype=torch.bool, device=device)
            done[active[committed]] = True
            pending = pending[~done[pending]]
        self.last_rounds = rounds
        return evals


def _evaluate(evaluator, genotypes, keys, container) -> Evaluation:
    evaluation = evaluator(genotypes, keys=keys)
    valid = evaluation.valid & torch.isfinite(evaluation.fitness) & torch.isfinite(evaluation.descriptors).all(1)
    return Evaluation(evaluation.fitness, evaluation.descriptors, valid)


class _Round:
    """A set of offspring ("jobs") run together, each on a private workspace of cells.

    Jobs ``(J,)``; frames ``(J, S)``: a stack of individuals being added (the offspring,
    then drifted members re-added on top); workspace ``(J, W, D)``: copies of the cells a
    job has touched, ``ws_cell (J, W)`` their flat ids.
    """

    def __init__(self, container, evaluator, seed, max_burst, offspring, replication):
        self.c, self.evaluator, self.seed, self.max_burst = container, evaluator, seed, max_burst
        self.drift, self.depth, self.cells = container.drift, container.depth, container.num_cells
        self.rep = replication
        device, j = container.device, replication.shape[0]
        self.device, self.J = device, j
        self.evals = torch.zeros(j, dtype=torch.long, device=device)
        self.rejected = torch.zeros(j, dtype=torch.long, device=device)
        # frames (J, S, ...)
        self.f = {k: v[:, None].clone() for k, v in offspring.items()}
        self.f["phase"] = torch.full((j, 1), START, dtype=torch.long, device=device)
        self.f["burst"] = torch.ones(j, 1, dtype=torch.long, device=device)
        self.f["total"] = torch.zeros(j, 1, dtype=torch.long, device=device)
        self.hist_cell = torch.full((j, 1, 4), -2, dtype=torch.long, device=device)
        self.hist_count = torch.zeros(j, 1, 4, dtype=torch.long, device=device)
        self.sp = torch.zeros(j, dtype=torch.long, device=device)
        # workspace (J, W, D, ...)
        d, g, dd = self.depth, container.genotype_dim, container.descriptor_dim
        self.ws_cell = torch.full((j, 1), -1, dtype=torch.long, device=device)
        self.ws_used = torch.zeros(j, dtype=torch.long, device=device)
        self.ws_count = torch.zeros(j, 1, dtype=torch.long, device=device)
        self.w = {
            "geno": torch.zeros(j, 1, d, g, dtype=container.dtype, device=device),
            "uid": torch.full((j, 1, d), -1, dtype=torch.long, device=device),
            "n": torch.zeros(j, 1, d, dtype=torch.long, device=device),
            "sumf": torch.zeros(j, 1, d, dtype=torch.float64, device=device),
            "sumbd": torch.zeros(j, 1, d, dd, dtype=torch.float64, device=device),
        }

    # ------------------------------------------------------------ storage
    def _grow_frames(self, size: int) -> None:
        s = self.f["phase"].shape[1]
        if size <= s:
            return
        extra = max(size, 2 * s) - s
        for k, v in self.f.items():
            pad = torch.zeros((self.J, extra, *v.shape[2:]), dtype=v.dtype, device=self.device)
            self.f[k] = torch.cat([v, pad], dim=1)
        self.hist_cell = torch.cat([self.hist_cell, torch.full(
            (self.J, extra, self.hist_cell.shape[2]), -2, dtype=torch.long, device=self.device)], dim=1)
        self.hist_count = torch.cat([self.hist_count, torch.zeros(
            (self.J, extra, self.hist_count.shape[2]), dtype=torch.long, device=self.device)], dim=1)

    def _grow_history(self) -> None:
        h = self.hist_cell.shape[2]
        self.hist_cell = torch.cat([self.hist_cell, torch.full_like(self.hist_cell, -2)], dim=2)
        self.hist_count = torch.cat([self.hist_count, torch.zeros_like(self.hist_count)], dim=2)
        assert self.hist_cell.shape[2] == 2 * h

    def _grow_workspace(self, size: int) -> None:
        w = self.ws_cell.shape[1]
        if size <= w:
            return
        extra = max(size, 2 * w) - w
        self.ws_cell = torch.cat([self.ws_cell, torch.full((self.J, extra), -1, dtype=torch.long,
                                                           device=self.device)], dim=1)
        self.ws_count = torch.cat([self.ws_count, torch.zeros((self.J, extra), dtype=torch.long,
                                                             device=self.device)], dim=1)
        for k, v in self.w.items():
            fill = -1 if k == "uid" else 0
            pad = torch.full((self.J, extra, *v.shape[2:]), fill, dtype=v.dtype, device=self.device)
            self.w[k] = torch.cat([v, pad], dim=1)

    def _slots(self, jobs: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """Workspace slot of flat ``cells (k,)`` for ``jobs (k,)``, loading missing ones.

        A cell of -1 (an individual whose mean left the grid, about to be rejected) gets
        slot 0 unloaded: nothing reads it."""
        match = (self.ws_cell[jobs] == cells[:, None]) & (cells[:, None] >= 0)
        found = match.any(dim=1) | (cells < 0)
        slot = match.long().argmax(dim=1)
        if not bool(found.all()):
            miss = torch.nonzero(~found).squeeze(1)
            # several frames of one job may ask for the same missing cell: load it once
            mj, mc = jobs[miss], cells[miss]
            key = mj * (self.c.scratch_cell + 1) + mc
            unique, inverse = torch.unique(key, return_inverse=True)
            uj = torch.div(unique, self.c.scratch_cell + 1, rounding_mode="floor")
            uc = unique - uj * (self.c.scratch_cell + 1)
            order = torch.argsort(uj, stable=True)
            uj_sorted = uj[order]
            from dgtorch.containers.grouping import rank_in_runs

            rank = torch.empty_like(order)
            rank[order] = rank_in_runs(uj_sorted)
            new_slot = self.ws_used[uj] + rank
            self._grow_workspace(int(new_slot.max()) + 1)
            self._load(uj, new_slot, uc)
            self.ws_used.index_add_(0, uj, torch.ones_like(uj))
            slot[miss] = new_slot[inverse]
        return slot

    def _load(self, jobs, slots, cells) -> None:
        """Copy flat ``cells`` of the shared container into workspace ``(jobs, slots)``."""
        c, d = self.c, self.depth
        index = (cells[:, None] * d + torch.arange(d, device=self.device)).reshape(-1)
        self.ws_cell[jobs, slots] = cells
        self.ws_count[jobs, slots] = c._counts[cells]
        self.w["geno"][jobs, slots] = c._genotypes[index].view(-1, d, c.genotype_dim)
        self.w["uid"][jobs, slots] = c._uids[index].view(-1, d)
        self.w["n"][jobs, slots] = c._samples[index].view(-1, d)
        self.w["sumf"][jobs, slots] = c._sum_fitness[index].view(-1, d)
        self.w["sumbd"][jobs, slots] = c._sum_descriptors[index].view(-1, d, c.descriptor_dim)

    # ------------------------------------------------------------- frames
    def _top(self, jobs):
        frame = self.sp[jobs]
        return frame, {k: v[jobs, frame] for k, v in self.f.items()}

    def _set(self, jobs, frame, **values) -> None:
        for k, v in values.items():
            self.f[k][jobs, frame] = v

    def _target(self, jobs, x) -> torch.Tensor:
        """Flat cell each top-frame individual is aiming at (-1: none)."""
        if not self.drift:
            return x["first"]
        local = self.c.grid.index(x["sumbd"] / x["n"][:, None])
        return torch.where(local >= 0, self.rep[jobs] * self.cells + local, -1)

    def _valid(self, x) -> torch.Tensor:
        return ~x["dead"] & (self.c.grid.index(x["sumbd"] / x["n"][:, None]) >= 0)

    def _cell_view(self, jobs, slot):
        count = self.ws_count[jobs, slot]
        n = self.w["n"][jobs, slot]
        mean = self.w["sumf"][jobs, slot] / n.clamp(min=1)
        worst = mean.gather(1, (count - 1).clamp(min=0)[:, None]).squeeze(1)
        return count, n[:, 0], worst

    # --------------------------------------------------------------- run
    def run(self) -> None:
        while True:
            running = torch.nonzero(self.sp >= 0).squeeze(1)
            if running.numel() == 0:
                return
            self._micro_step(running)

    def _micro_step(self, jobs) -> None:
        frame, x = self._top(jobs)
        phase = x["phase"]
        groups = {p: torch.nonzero(phase == p).squeeze(1) for p in range(5)}
        if groups[START].numel():
            self._start(jobs[groups[START]], frame[groups[START]], _pick(x, groups[START]))
        # the rest need the target cell in the workspace
        rest = torch.nonzero(phase != START).squeeze(1)
        if rest.numel() == 0:
            return
        rj, rf, rx = jobs[rest], frame[rest], _pick(x, rest)
        target = self._target(rj, rx)
        slot = self._slots(rj, target)
        rphase = phase[rest]
        count, n_best, worst = self._cell_view(rj, slot)
        mean = rx["sumf"] / rx["n"]
        loop = rphase == LOOP
        wants_eval = loop & ((count == 0) | (rx["n"] < n_best))
        final = loop & ~wants_eval
        challenge = rphase == CHALLENGE
        # one evaluator call for the bursts and the challenges of this micro-step
        burst_ids = torch.nonzero(wants_eval).squeeze(1)
        challenge_ids = torch.nonzero(challenge).squeeze(1)
        samples = torch.where(count == 0, 1, (n_best - rx["n"]).clamp(min=1).minimum(rx["burst"]))
        b_rows, c_rows = self._evaluate(rj, rx, slot, count, samples, burst_ids, challenge_ids)
        if burst_ids.numel():
            self._burst(rj[burst_ids], rf[burst_ids], _pick(rx, burst_ids), target[burst_ids],
                        count[burst_ids], worst[burst_ids], samples[burst_ids], b_rows)
        if challenge_ids.numel():
            self._challenge(rj[challenge_ids], rf[challenge_ids], slot[challenge_ids], target[challenge_ids],
                            count[challenge_ids], c_rows)
        for ids, handler in ((torch.nonzero(rphase == CHECK).squeeze(1), self._check),
                             (torch.nonzero(rphase == AFTER).squeeze(1), self._after)):
            if ids.numel():
                handler(rj[ids], rf[ids], _pick(rx, ids), slot[ids], count[ids], worst[ids], mean[ids])
        final_ids = torch.nonzero(final).squeeze(1)
        if final_ids.numel():
            self._final(rj[final_ids], rf[final_ids], _pick(rx, final_ids), slot[final_ids], target[final_ids],
                        count[final_ids], mean[final_ids])

    # ------------------------------------------------------------ phases
    def _start(self, jobs, frame, x) -> None:
        valid = self._valid(x)
        bad = ~valid
        if bool(bad.any()):
            self.rejected.index_add_(0, jobs[bad], torch.ones_like(jobs[bad]))
        target = self._target(jobs, x)
        self.hist_cell[jobs, frame] = -2
        self.hist_count[jobs, frame] = 0
        self.hist_cell[jobs, frame, 0] = target
        self.hist_count[jobs, frame, 0] = 1
        self._set(jobs, frame, phase=torch.full_like(frame, LOOP), total=torch.zeros_like(frame),
                  burst=torch.ones_like(frame))
        self._pop(jobs[bad])

    def _evaluate(self, jobs, x, slot, count, samples, burst_ids, challenge_ids):
        """Samples of the bursting individuals and of the challenged cells' members."""
        d = self.depth
        parts_g, parts_k = [], []
        if burst_ids.numel():
            k = samples[burst_ids]
            owner = torch.repeat_interleave(burst_ids, k)
            offset = torch.arange(owner.numel(), device=self.device) - torch.repeat_interleave(
                torch.cumsum(k, 0) - k, k)
            parts_g.append(x["geno"][owner])
            parts_k.append(key_of(self.seed, x["uid"][owner], x["n"][owner] + offset))
        if challenge_ids.numel():
            cj, cs = jobs[challenge_ids], slot[challenge_ids]
            occupied = torch.arange(d, device=self.device) < count[challenge_ids][:, None]
            rows = torch.nonzero(occupied)
            mj, ms = cj[rows[:, 0]], cs[rows[:, 0]]
            parts_g.append(self.w["geno"][mj, ms, rows[:, 1]])
            parts_k.append(key_of(self.seed, self.w["uid"][mj, ms, rows[:, 1]], self.w["n"][mj, ms, rows[:, 1]]))
        if not parts_g:
            return None, None
        evaluation = _evaluate(self.evaluator, torch.cat(parts_g), torch.cat(parts_k), self.c)
        split = parts_g[0].shape[0] if burst_ids.numel() else 0
        b_rows = _slice(evaluation, 0, split) if burst_ids.numel() else None
        c_rows = _slice(evaluation, split, evaluation.fitness.shape[0]) if challenge_ids.numel() else None
        return b_rows, c_rows

    def _burst(self, jobs, frame, x, target, count, worst, samples, rows) -> None:
        """Apply a burst up to its first eventful sample."""
        e, kmax = jobs.shape[0], int(samples.max())
        position = torch.arange(kmax, device=self.device)
        inside = position < samples[:, None]
        f = torch.zeros(e, kmax, dtype=torch.float64, device=self.device)
        bd = torch.zeros(e, kmax, x["sumbd"].shape[1], dtype=torch.float64, device=self.device)
        ok = torch.ones(e, kmax, dtype=torch.bool, device=self.device)
        f[inside] = rows.fitness.to(torch.float64)
        bd[inside] = rows.descriptors.to(torch.float64)
        ok[inside] = rows.valid
        # running sums, accumulated in order from the individual's own sums
        sumf = torch.cumsum(torch.cat([x["sumf"][:, None], f], dim=1), dim=1)[:, 1:]
        sumbd = torch.cumsum(torch.cat([x["sumbd"][:, None], bd], dim=1), dim=1)[:, 1:]
        n = x["n"][:, None] + position + 1
        mean_f = sumf / n
        mean_bd = sumbd / n[..., None]
        dead = x["dead"][:, None] | (~ok).cumsum(dim=1).bool()
        local = self.c.grid.index(mean_bd.reshape(-1, mean_bd.shape[2])).view(e, kmax)
        valid = ~dead & (local >= 0)
        if self.drift:
            cell = torch.where(local >= 0, self.rep[jobs][:, None] * self.cells + local, -1)
        else:
            cell = target[:, None].expand(e, kmax)
        full = (count == self.depth)[:, None]
        event = (~valid | (cell != target[:, None]) | (count == 0)[:, None]
                 | (full & ~(mean_f > worst[:, None]))) & inside
        has_event = event.any(dim=1)
        last = torch.where(has_event, event.long().argmax(dim=1), samples - 1)
        taken = last + 1
        pick = last[:, None]
        self._set(jobs, frame, n=x["n"] + taken, sumf=sumf.gather(1, pick).squeeze(1),
                  sumbd=sumbd.gather(1, pick[..., None].expand(-1, 1, sumbd.shape[2])).squeeze(1),
                  dead=dead.gather(1, pick).squeeze(1), total=x["total"] + taken,
                  phase=torch.where(has_event, CHECK, LOOP),
                  burst=torch.where(has_event, 1, (2 * x["burst"]).clamp(max=self.max_burst)))
        self.evals.index_add_(0, jobs, taken)
        if self.drift:  # visits: every sample before the cut stayed in the target
            final_cell = cell.gather(1, pick).squeeze(1)
            same = final_cell == target
            self._visit(jobs, frame, target, last + same.long())
            moved = torch.nonzero(~same).squeeze(1)
            if moved.numel():
                self._visit(jobs[moved], frame[moved], final_cell[moved], torch.ones_like(moved))

    def _visit(self, jobs, frame, cells, counts) -> None:
        """Add ``counts`` visits of ``cells`` to the frames' visit histograms."""
        table = self.hist_cell[jobs, frame]
        match = table == cells[:, None]
        found = match.any(dim=1)
        slot = torch.where(found, match.long().argmax(dim=1), (table == -2).long().argmax(dim=1))
        full = ~found & ~(table == -2).any(dim=1)
        if bool(full.any()):
            self._grow_history()
            return self._visit(jobs, frame, cells, counts)
        self.hist_cell[jobs, frame, slot] = cells
        self.hist_count[jobs, frame, slot] += counts

    def _check(self, jobs, frame, x, slot, count, worst, mean) -> None:
        """After a burst's eventful sample: reject, settle an empty cell, or challenge."""
        invalid = ~self._valid(x)
        if bool(invalid.any()):
            self.rejected.index_add_(0, jobs[invalid], torch.ones_like(jobs[invalid]))
        empty = ~invalid & (count == 0)
        challenge = ~invalid & ~empty & (count == self.depth) & ~(mean > worst)
        self._insert(jobs[empty], slot[empty], _pick(x, torch.nonzero(empty).squeeze(1)),
                     torch.zeros_like(jobs[empty]))
        self._set(jobs, frame, phase=torch.where(challenge, CHALLENGE, LOOP))
        self._pop(jobs[invalid | empty])

    def _challenge(self, jobs, frame, slot, target, count, rows) -> None:
        """Re-evaluate every member of the cell, drop the invalid, move the drifted, re-sort."""
        d, k = self.depth, jobs.shape[0]
        occupied = torch.arange(d, device=self.device) < count[:, None]
        n = self.w["n"][jobs, slot].clone()
        sumf = self.w["sumf"][jobs, slot].clone()
        sumbd = self.w["sumbd"][jobs, slot].clone()
        ok = torch.ones(k, d, dtype=torch.bool, device=self.device)
        sumf[occupied] += rows.fitness.to(torch.float64)
        sumbd[occupied] += rows.descriptors.to(torch.float64)
        ok[occupied] = rows.valid
        n = n + occupied.long()
        self.evals.index_add_(0, jobs, count)
        local = self.c.grid.index((sumbd / n.clamp(min=1)[..., None]).reshape(-1, sumbd.shape[2])).view(k, d)
        valid = occupied & ok & (local >= 0)
        if self.drift:
            drifted = valid & (self.rep[jobs][:, None] * self.cells + local != target[:, None])
        else:
            drifted = torch.zeros_like(valid)
        kept = valid & ~drifted
        mean = torch.where(kept, sumf / n.clamp(min=1), float("-inf"))
        order = torch.argsort(mean, dim=1, descending=True, stable=True)
        new_count = kept.sum(dim=1)
        keep = torch.arange(d, device=self.device) < new_count[:, None]
        geno = self.w["geno"][jobs, slot]
        uid = self.w["uid"][jobs, slot]
        g = geno.gather(1, order[..., None].expand_as(geno))
        self.w["geno"][jobs, slot] = torch.where(keep[..., None], g, 0.0)
        self.w["uid"][jobs, slot] = torch.where(keep, uid.gather(1, order), -1)
        self.w["n"][jobs, slot] = torch.where(keep, n.gather(1, order), 0)
        self.w["sumf"][jobs, slot] = torch.where(keep, sumf.gather(1, order), 0.0)
        self.w["sumbd"][jobs, slot] = torch.where(keep[..., None], sumbd.gather(
            1, order[..., None].expand_as(sumbd)), 0.0)
        self.ws_count[jobs, slot] = new_count
        self._set(jobs, frame, phase=torch.full_like(frame, AFTER))
        if bool(drifted.any()):  # re-add drifted members, first-ranked first (top of stack)
            per_job = drifted.sum(dim=1)
            self._grow_frames(int((self.sp[jobs] + per_job).max()) + 1)
            rows_d = torch.nonzero(drifted)  # row-major: rank order within each job
            owner, rank = rows_d[:, 0], rows_d[:, 1]
            before = torch.cumsum(drifted.long(), dim=1)[owner, rank] - 1
            depth_in_stack = self.sp[jobs][owner] + per_job[owner] - before  # first drifted on top
            dj = jobs[owner]
            self._set(dj, depth_in_stack, geno=geno[owner, rank], uid=uid[owner, rank], n=n[owner, rank],
                      sumf=sumf[owner, rank], sumbd=sumbd[owner, rank],
                      dead=torch.zeros_like(owner, dtype=torch.bool), first=torch.full_like(owner, -1),
                      phase=torch.full_like(owner, START), burst=torch.ones_like(owner),
                      total=torch.zeros_like(owner))
            self.sp.index_add_(0, jobs, per_job)

    def _after(self, jobs, frame, x, slot, count, worst, mean) -> None:
        """After a challenge (and any re-adds): settle an emptied cell, give up, or go on."""
        empty = count == 0
        lost = ~empty & (count == self.depth) & ~(mean > worst)
        self._insert(jobs[empty], slot[empty], _pick(x, torch.nonzero(empty).squeeze(1)),
                     torch.zeros_like(jobs[empty]))
        self._set(jobs, frame, phase=torch.full_like(frame, LOOP))
        self._pop(jobs[empty | lost])

    def _final(self, jobs, frame, x, slot, target, count, mean) -> None:
        """As many samples as the best member: insert by mean fitness, drop the worst."""
        accept = torch.ones_like(jobs, dtype=torch.bool)
        if self.drift:  # more than half of the visits in the target cell
            visits = (self.hist_count[jobs, frame] * (self.hist_cell[jobs, frame] == target[:, None])).sum(1)
            accept = visits > torch.div(x["total"], 2, rounding_mode="floor")
        members = self.w["sumf"][jobs, slot] / self.w["n"][jobs, slot].clamp(min=1)
        occupied = torch.arange(self.depth, device=self.device) < count[:, None]
        position = (occupied & ~(mean[:, None] > members)).sum(dim=1)
        ids = torch.nonzero(accept).squeeze(1)
        self._insert(jobs[ids], slot[ids], _pick(x, ids), position[ids])
        self._pop(jobs)

    # ----------------------------------------------------------- helpers
    def _insert(self, jobs, slot, x, position) -> None:
        """Insert individuals into workspace cells at ``position``; a full cell drops its last."""
        if jobs.numel() == 0:
            return
        d = self.depth
        s = torch.arange(d, device=self.device)[None, :]
        src = torch.where(s < position[:, None], s, s - 1)  # -1 marks the newcomer's slot
        newcomer = s == position[:, None]
        for key, value in (("geno", x["geno"]), ("uid", x["uid"]), ("n", x["n"]), ("sumf", x["sumf"]),
                           ("sumbd", x["sumbd"])):
            cell = self.w[key][jobs, slot]
            index = src.clamp(min=0)
            if cell.ndim == 3:
                shifted = cell.gather(1, index[..., None].expand_as(cell))
                cell = torch.where(newcomer[..., None], value[:, None, :].expand_as(cell), shifted)
            else:
                cell = torch.where(newcomer, value[:, None].expand_as(cell), cell.gather(1, index))
            self.w[key][jobs, slot] = cell
        self.ws_count[jobs, slot] = (self.ws_count[jobs, slot] + 1).clamp(max=d)

    def _pop(self, jobs) -> None:
        if jobs.numel():
            self.sp.index_add_(0, jobs, torch.full_like(jobs, -1))

    # ------------------------------------------------------------ commit
    def committable(self) -> torch.Tensor:
        """``(J,)`` bool: jobs whose private run equals their sequential run."""
        if not self.drift:
            return torch.ones(self.J, dtype=torch.bool, device=self.device)
        used = torch.arange(self.ws_cell.shape[1], device=self.device) < self.ws_used[:, None]
        owner = torch.nonzero(used)[:, 0]
        cells = self.ws_cell[used]
        order = torch.argsort(cells * self.J + owner)  # by cell, then by arrival
        from dgtorch.containers.grouping import first_of_runs

        later = ~first_of_runs(cells[order])
        conflict = torch.zeros(self.J, dtype=torch.bool, device=self.device)
        conflict[owner[order][later]] = True
        arrival = torch.arange(self.J, device=self.device)
        first = torch.full((self.c.num_replications,), self.J, dtype=torch.long, device=self.device)
        first.scatter_reduce_(0, self.rep, torch.where(conflict, arrival, self.J), reduce="amin")
        return arrival < first[self.rep]

    def commit(self, committed: torch.Tensor) -> None:
        """Write the committed jobs' workspace cells into the shared container."""
        c, d = self.c, self.depth
        used = (torch.arange(self.ws_cell.shape[1], device=self.device) < self.ws_used[:, None]) & committed[:, None]
        jobs, slots = torch.nonzero(used, as_tuple=True)
        if jobs.numel():
            cells = self.ws_cell[jobs, slots]
            count = self.ws_count[jobs, slots]
            index = (cells[:, None] * d + torch.arange(d, device=self.device)).reshape(-1)
            occupied = (torch.arange(d, device=self.device) < count[:, None]).reshape(-1)
            n = self.w["n"][jobs, slots].reshape(-1)
            sumf = self.w["sumf"][jobs, slots].reshape(-1)
            sumbd = self.w["sumbd"][jobs, slots].reshape(-1, c.descriptor_dim)
            safe_n = n.clamp(min=1).to(torch.float64)
            c._genotypes[index] = self.w["geno"][jobs, slots].reshape(-1, c.genotype_dim)
            c._uids[index] = self.w["uid"][jobs, slots].reshape(-1)
            c._samples[index] = n
            c._sum_fitness[index] = sumf
            c._sum_descriptors[index] = sumbd
            c._fitness[index] = torch.where(occupied, sumf / safe_n, float("nan")).to(c.dtype)
            c._descriptors[index] = torch.where(occupied[:, None], sumbd / safe_n[:, None], 0.0).to(c.dtype)
            c._counts[cells] = count
        rejected = torch.where(committed, self.rejected, 0)
        c.num_rejected.index_add_(0, self.rep, rejected)


def _pick(fields: dict, ids: torch.Tensor) -> dict:
    return {k: v[ids] for k, v in fields.items()}


def _slice(evaluation: Evaluation, start: int, stop: int) -> Evaluation:
    return Evaluation(evaluation.fitness[start:stop], evaluation.descriptors[start:stop],
                      evaluation.valid[start:stop])
