"""Principal pivoting (tasks.hexapod.pivoting) against a brute-force oracle, and in
the step: the exact solve after the sweeps, DART's steps, bad settings."""

import itertools

import numpy as np
import pytest
import torch

from tasks.hexapod.controller import joint_target_table
from tasks.hexapod.pivoting import CFM, solve_box_lcp
from tasks.hexapod.torch_sim import TorchHexapodSimulator


def box_lcps(batch: int, rows: int, rank: int, seed: int):
    """Random contact-like problems, batch-last: W = J J^T of rank ``rank`` (rows, rows, B),
    free velocities, goals, bounds (normal rows 3k+2: [0, inf), others +-b) and no fixed rows."""
    gen = torch.Generator().manual_seed(seed)
    jac = torch.randn(batch, rows, rank, generator=gen, dtype=torch.float64)
    delassus = (jac @ jac.transpose(1, 2)).permute(1, 2, 0).contiguous()
    free_vel = torch.randn(rows, batch, generator=gen, dtype=torch.float64)
    goal = 0.1 * torch.rand(rows, batch, generator=gen, dtype=torch.float64)
    bound = 0.5 * torch.rand(rows, batch, generator=gen, dtype=torch.float64)
    normal = (torch.arange(rows) % 3 == 2)[:, None]
    lo = torch.where(normal, torch.zeros_like(bound), -bound)
    hi = torch.where(normal, torch.full_like(bound, float("inf")), bound)
    return delassus, free_vel, goal, lo, hi


def brute_force(matrix: np.ndarray, offset: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The box LCP's solution by trying every assignment of rows to lo / between / hi, one problem."""
    n = len(offset)
    for sides in itertools.product((-1, 0, 1), repeat=n):
        sides = np.array(sides)
        if np.any((sides == 1) & np.isinf(hi)):
            continue
        x = np.where(sides < 0, lo, hi).astype(float)
        x[sides == 0] = 0.0
        free = sides == 0
        if free.any():
            rhs = -offset[free] - matrix[np.ix_(free, ~free)] @ x[~free]
            x[free] = np.linalg.solve(matrix[np.ix_(free, free)], rhs)
        w = offset + matrix @ x
        if (np.all(x[free] >= lo[free] - 1e-9) and np.all(x[free] <= hi[free] + 1e-9)
                and np.all(w[sides < 0] >= -1e-9) and np.all(w[sides > 0] <= 1e-9)):
            return x
    raise AssertionError("no solution: the matrix is not positive definite")


def test_pivoting_finds_the_unique_solution_of_rank_deficient_problems():
    delassus, free_vel, goal, lo, hi = box_lcps(batch=24, rows=6, rank=3, seed=0)
    fixed = torch.zeros_like(lo, dtype=torch.bool)
    fixed[0, :4] = True                                    # a friction row held at zero
    lo, hi = torch.where(fixed, 0.0, lo), torch.where(fixed, 0.0, hi)
    start = torch.zeros_like(free_vel)
    got, solves = solve_box_lcp(delassus.transpose(0, 1), free_vel, goal, lo, hi, fixed, start, max_pivots=50)
    assert (solves > 0).all() and (solves > 1).any()
    for b in range(24):
        matrix = delassus[..., b].numpy()
        matrix = matrix + np.diag(np.diag(matrix)) * CFM
        keep = ~fixed[:, b].numpy()
        expected = np.zeros(6)
        expected[keep] = brute_force(matrix[np.ix_(keep, keep)], (free_vel[:, b] - goal[:, b]).numpy()[keep],
                                     lo[keep, b].numpy(), hi[keep, b].numpy())
        np.testing.assert_allclose(got[:, b].numpy(), expected, rtol=0, atol=1e-8, err_msg=f"problem {b}")
    assert float(got[0, :4].abs().max()) == 0.0
    assert float((got[2::3] > 1e-6).float().mean()) > 0.2 and float((got[0::3].abs() - hi[0::3]).abs().min()) < 1e-9


def test_unsolved_problems_keep_their_start_and_float32_comes_back_float32():
    delassus, free_vel, goal, lo, hi = box_lcps(batch=40, rows=9, rank=4, seed=1)
    fixed = torch.zeros_like(lo, dtype=torch.bool)
    zero = torch.zeros_like(free_vel)
    full, solves = solve_box_lcp(delassus.transpose(0, 1), free_vel, goal, lo, hi, fixed, zero, max_pivots=60)
    assert (solves > 0).all()
    # One solve: right from the solution (the first 20), not from zero for most of the rest.
    start = torch.cat([full[:, :20], zero[:, 20:]], 1)
    one, solves_one = solve_box_lcp(delassus.transpose(0, 1), free_vel, goal, lo, hi, fixed, start, max_pivots=1)
    solved_one = solves_one > 0
    assert torch.equal(solves_one[:20], torch.ones(20, dtype=torch.long))
    assert solved_one[:20].all() and not solved_one[20:].all()
    assert torch.equal(one[:, ~solved_one], start[:, ~solved_one])
    torch.testing.assert_close(one[:, solved_one], full[:, solved_one], atol=1e-10, rtol=0)
    f32, _ = solve_box_lcp(delassus.transpose(0, 1).float(), free_vel.float(), goal.float(), lo.float(),
                           hi.float(), fixed, zero.float(), max_pivots=60)
    assert f32.dtype == torch.float32
    nothing, solves = solve_box_lcp(delassus.transpose(0, 1), free_vel, goal, lo, hi, fixed, zero, max_pivots=0)
    assert nothing is zero and not solves.any()


def test_pivots_need_dart_rule_and_a_count():
    with pytest.raises(ValueError, match="pivots"):
        TorchHexapodSimulator(contact="coulomb", pivots=5)
    with pytest.raises(ValueError, match="pivots"):
        TorchHexapodSimulator(friction_rule="dart", pivots=-1)
    assert TorchHexapodSimulator(contact="coulomb", friction_rule="dart", pivots=5).config()["pivots"] == 5


class RecordedSweeps(TorchHexapodSimulator):
    """Keeps each contact problem and the impulses the solve returns for it."""

    def __init__(self, **options):
        super().__init__(**options)
        self.solves = []

    def _sweeps(self, kernels, problem, normals=None, frictionless=False):
        out = super()._sweeps(kernels, problem, normals, frictionless)
        self.solves.append((problem, normals, out))
        return out


def test_the_step_solves_its_contact_problems_exactly():
    params = torch.rand(8, 36, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    sim = RecordedSweeps(friction_rule="dart", friction=1.0, iterations=4, relaxation=1.3, pivots=30)
    sim.simulate(joint_target_table(params), steps=40)
    checked = total = 0
    for problem, normals, impulse in sim.solves[-20:]:
        on = problem.inv_diag > 0
        matrix = problem.delassus_t.permute(2, 1, 0)
        matrix = matrix + torch.diag_embed(torch.diagonal(matrix, dim1=1, dim2=2) * CFM)
        w = (problem.free_vel - problem.goal).t() + (matrix @ impulse.t()[..., None])[..., 0]
        bound = (normals * sim.friction).repeat_interleave(2, 0)
        friction_rows = torch.arange(18) % 3 != 2
        x, w, on = impulse.t(), w, on.t()
        fric, normal = x[:, friction_rows], x[:, ~friction_rows]
        assert float(normal.min()) >= 0.0 and bool((fric.abs() <= bound.t() + 1e-12).all())
        # Complementarity on the rows of feet on the floor (most problems: the rest fall back).
        ok = ((normal * w[:, ~friction_rows]).abs() < 1e-8) | ~on[:, ~friction_rows]
        checked, total = checked + int(ok.all(1).sum()), total + ok.shape[0]
    assert total >= 60 and checked >= 0.9 * total
    # Every solve is counted: the problems with a foot on the floor, at most those.
    counts = sim.pivoting_counts
    assert counts["problems"] == sum(int((problem.inv_diag > 0).any(0).sum()) for problem, _, _ in sim.solves)
    assert 0 < counts["first_solve"] < counts["problems"] and counts["not_solved"] < 0.05 * counts["problems"]


def test_non_finite_targets_end_and_leave_the_other_controllers_alone():
    from tasks.hexapod.contact import CONTACT_MODELS
    from tasks.hexapod.native_sim import NativeHexapodSimulator

    params = torch.rand(4, 36, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    table = joint_target_table(params).clone()
    table[0, 5, 3], table[1, :, :] = float("inf"), float("nan")
    for backend in (TorchHexapodSimulator, NativeHexapodSimulator):
        sim = backend(**CONTACT_MODELS["dart-pivoting"])
        pose, _ = sim.simulate(table, steps=60)
        assert torch.isnan(pose[1, :3]).all()
        alone, _ = sim.simulate(table[2:], steps=60)
        torch.testing.assert_close(pose[2:], alone, atol=1e-12, rtol=0)


def test_the_native_step_uses_the_same_pivoting_constants():
    """step.c repeats CFM and TOLERANCE (C cannot import them): they must agree."""
    import re
    from pathlib import Path

    import tasks.hexapod.pivoting as pivoting
    source = (Path(pivoting.__file__).parent / "native" / "step.c").read_text()
    for name in ("CFM", "TOLERANCE"):
        found = re.search(rf"^#define {name} (\S+)", source, re.MULTILINE)
        assert found is not None, name
        assert float(found.group(1)) == getattr(pivoting, name), name
