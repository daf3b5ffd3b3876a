"""Principal pivoting: the contact problem of a step solved exactly, after the sweeps.

Under DART's friction rule every row of the contact problem has fixed bounds (normal
impulse >= 0, friction within +-mu times the frictionless normal impulse), so the problem
is a box-constrained LCP: find ``x`` in ``[lo, hi]`` with ``w = u + A x - goal`` >= 0 where
``x = lo``, <= 0 where ``x = hi``, 0 in between. ``A`` is DART's regularised Delassus
operator ``W + 1e-5 diag(W)`` (its constraint force mixing): positive definite, so the
solution is unique, and it is what DART's Dantzig solver finds with the same bounds. W has
rank 6 plus the released joints (four feet on one rigid base), which is why Gauss-Seidel
sweeps converge slowly along its near-null directions (docs/hexapod_validation.md, "Faster
convergence").

The method (principal pivoting, after Judice and Pires): guess which rows sit at a bound
from the sweeps' impulses, solve the other rows exactly, and move the row furthest from
its condition (its bound, or the sign of its velocity) to its other side; when that does
not bring the number of broken rows below its best so far, move the last broken row
instead (Murty's rule, which terminates for a positive definite ``A``). After ten
over-relaxed sweeps the guess is right for ~90 % of the problems (one solve); a problem
not solved within ``max_pivots`` solves keeps the sweeps' impulses (~0.2 % of them at 40,
docs/hexapod_validation.md). One pivot at a time needed fewer solves than moving every broken row at
once (the block rule), which overshoots along W's near-null directions.

The batch is solved together; after each solve only the problems not yet solved go on.
A frictionless solve passes its normal rows only (6, B).
Everything is batch-last like the step, except the linear solves, which are batch-first
``torch.linalg.solve`` calls in float64 (the regularised operator has a condition number
~1e6: float32 would not resolve it).
"""

from __future__ import annotations

import torch

CFM = 1e-5          # DART's constraint force mixing: A = W + CFM diag(W)
TOLERANCE = 1e-10   # sign and bound conditions, in m/s and N s


def solve_box_lcp(delassus_t: torch.Tensor, free_vel: torch.Tensor, goal: torch.Tensor, lo: torch.Tensor,
                  hi: torch.Tensor, fixed: torch.Tensor, start: torch.Tensor,
                  max_pivots: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve the box LCP of the Delassus operator ``W`` (``delassus_t``: W transposed,
    (column, row, B), as ``ContactProblem`` keeps it), regularised by ``CFM``, with free
    velocities ``free_vel``, velocity targets ``goal``, bounds ``lo`` <= ``hi`` and rows
    ``fixed`` at zero (feet off the floor, friction rows of a frictionless solve), all
    (n, B), starting from the impulses ``start`` (n, B). Returns the impulses (n, B), in
    the dtype of ``start`` (``start``'s own value where not solved), and the number of
    linear solves each problem took (B,), 0 where not solved. A solution is clamped onto its
    bounds (it may pass them by ``TOLERANCE``)."""
    rows, batch = start.shape
    if max_pivots < 1 or batch == 0:
        return start, torch.zeros(batch, dtype=torch.long, device=start.device)
    f64 = torch.float64
    # (B, n, n), a copy (the diagonal is changed in place).
    matrix = delassus_t.permute(2, 1, 0).to(f64, copy=True, memory_format=torch.contiguous_format)
    diagonal = matrix.diagonal(dim1=1, dim2=2)
    diagonal.add_(diagonal * CFM)
    offset, lo, hi, fixed = ((free_vel - goal).t().to(f64), lo.t().to(f64), hi.t().to(f64), fixed.t())
    x0 = start.t().to(f64)
    # -1: at lo, +1: at hi, 0: between (solved for). Fixed rows stay at lo = 0.
    side = torch.where(fixed | (x0 <= lo), -1, torch.where(x0 >= hi, 1, 0))
    solution, solves = x0.clone(), torch.zeros(batch, dtype=torch.long, device=start.device)
    best = torch.full((batch,), rows + 1, dtype=torch.long, device=start.device)
    eye = torch.eye(rows, dtype=f64, device=start.device)
    index = torch.arange(rows, device=start.device)
    todo = None                                            # the problems not solved yet (None: all)
    for attempt in range(1, max_pivots + 1):
        pick = (lambda t: t) if todo is None else (lambda t: t[todo])
        a, c, l, h, fx, s, top = (pick(t) for t in (matrix, offset, lo, hi, fixed, side, best))  # noqa: E741
        between = s == 0
        at_bound = torch.where(fx, torch.zeros_like(l), torch.where(s < 0, l, h))
        system = torch.where(between[:, :, None], a, eye)
        solved_rows = torch.linalg.solve_ex(system, torch.where(between, -c, at_bound))[0]
        x = torch.where(between, solved_rows, at_bound)
        w = c + (a @ x[..., None])[..., 0]
        # How far each row is from its condition, in N s (a sign condition: the impulse change
        # that row alone would need, |w| / A_ii).
        out_low, out_high = between & (x < l - TOLERANCE), between & (x > h + TOLERANCE)
        wrong_sign = ~fx & (((s < 0) & (w < -TOLERANCE)) | ((s > 0) & (w > TOLERANCE)))
        distance = torch.where(out_low, l - x, torch.where(out_high, x - h, torch.where(
            wrong_sign, w.abs() / a.diagonal(dim1=1, dim2=2), torch.zeros_like(x))))
        broken = out_low | out_high | wrong_sign
        count, finite = broken.sum(1), torch.isfinite(x).all(1)
        done = (count == 0) & finite
        ids = torch.arange(batch, device=start.device) if todo is None else todo
        solution[ids[done]] = torch.minimum(torch.maximum(x[done], l[done]), h[done])   # within TOLERANCE
        solves[ids[done]] = attempt
        # The row furthest from its condition changes side while the count of broken rows
        # falls below its best; otherwise the last broken row (Murty's rule: terminates).
        improved = count < top
        best[ids] = torch.minimum(count, top)
        furthest = distance.argmax(1, keepdim=True)
        last = torch.where(broken, index, -1).amax(1, keepdim=True)
        move = index == torch.where(improved[:, None], furthest, last)
        side[ids] = torch.where(move & out_low, -1,
                                torch.where(move & out_high, 1, torch.where(move & wrong_sign, 0, s)))
        todo = ids[~done & finite]
        if todo.numel() == 0:
            break
    out = torch.where(solves[:, None] > 0, solution, x0).t().to(start.dtype)
    return out.contiguous(), solves
