"""The joint rows and their active set, as used by the torch step (``torch_step.HexapodStep``).

Elementwise rules only, so they hold for any layout (the step passes ``(6, 3, B)``
batch-last tensors, eager and compiled alike). Per joint: ``held`` (the row holds the joint
at its ``target`` velocity), ``free`` (= not held), ``fixed`` (the impulse a released row
applies: its bound ``hi`` or ``lo``, 0 for a dropped row, inf before the first release).
"""

from __future__ import annotations

import math

import torch

JOINT_SPEED_GUARD = 50.0  # rad/s: released joints are capped there (DART stays below ~10)


def joint_rows(qd_free, command, velocity_limit, impulse_bound, velocity_limit_rows=True):
    """Each joint's row as DART's JointConstraint builds it, from the unconstrained joint
    velocity ``qd_free``: a servo row (target ``command``, impulse within +-``impulse_bound``)
    or, when ``qd_free`` is past +-``velocity_limit`` (and ``velocity_limit_rows``), a
    one-sided velocity-limit row replacing it. Returns ``(target, lo, hi)``, each in
    ``qd_free``'s shape and dtype."""
    lower = (qd_free < -velocity_limit) & velocity_limit_rows
    upper = (qd_free > velocity_limit) & velocity_limit_rows
    target = torch.where(lower, -velocity_limit, torch.where(upper, velocity_limit, command))
    bound = torch.full_like(qd_free, impulse_bound)  # in the state's dtype (scalars alone make float32)
    lo = torch.where(upper, -math.inf, torch.where(lower, 0.0, -bound))
    hi = torch.where(lower, math.inf, torch.where(upper, 0.0, bound))
    return target, lo, hi


def update_active_set(held, free, fixed, lam_joint, v_q, target, hi, lo):
    """One active-set update: held joints whose impulse ``lam_joint`` leaves ``[lo, hi]``
    are released with the bound impulse; released joints whose velocity then passes the
    target are held again. Returns ``(held, fixed, changed)``, ``changed`` elementwise."""
    over = held & (lam_joint > hi)
    under = held & (lam_joint < lo)
    rehold = free & (((fixed >= hi) & (v_q > target + 1e-9)) | ((fixed <= lo) & (v_q < target - 1e-9)))
    fixed = torch.where(over, hi, torch.where(under, lo, fixed))
    fixed = torch.where(torch.isinf(fixed) | rehold, torch.zeros_like(fixed), fixed)
    held = (held & ~(over | under)) | rehold
    return held, fixed, over | under | rehold


def project_released(v_q, free, fixed, target, hi, lo):
    """Out of passes: project released joints onto their rows' complementarity (a servo
    pushing at its bound cannot overtake its target, a dropped velocity-limit row still
    bounds the velocity) instead of re-solving, and cap joint speeds: a joint released while
    a neighbour is still held can be flung by the neighbour's unbounded impulse."""
    v_q = torch.where(free & (fixed >= hi), torch.minimum(v_q, target), v_q)
    v_q = torch.where(free & (fixed <= lo), torch.maximum(v_q, target), v_q)
    return torch.clamp(v_q, -JOINT_SPEED_GUARD, JOINT_SPEED_GUARD)
