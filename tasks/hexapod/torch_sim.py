"""Batched torch simulation of the hexapod: DART's time stepping, re-implemented.

The robot is the 24-DoF floating-base tree of ``model.py``. Each step, for a whole batch of
controllers at once (no Python loop over controllers), it does what DART's ``World::step``
does with the reference set-up:

1. servo commands ``clip((q* - q) / (pi dt), -vmax, vmax)`` from the controller's targets;
2. mass matrix M (24 x 24) and velocity-product + gravity forces of the tree (checked
   against DART's ``getMassMatrix``/``getCoriolisAndGravityForces`` in the tests), and the
   unconstrained velocity ``v' = v + dt M^-1 (g - C v)``;
3. constraints: one row per joint as DART's JointConstraint builds it (a servo row,
   velocity = command with impulse within +-effort dt; or, when ``v'`` is beyond the
   velocity limit, a one-sided velocity-limit row that replaces the servo for the step),
   and the foot spheres against the floor plane z = 0 (a contact while a sphere penetrates,
   at its deepest point; inelastic, DART's penetration correction
   ``min(0.01 depth / dt, 1e-3)``, Coulomb friction as a box on the world x and y axes);
4. ``r += v dt``, ``R <- exp(w dt) R``, ``q += qd dt`` (DART's FreeJoint uses world-frame
   base velocities).

The boxed LCP of step 3 is solved by an active set on the joint rows (joints first held at
their target velocity; those whose impulse leaves its bounds are released with the bound
impulse and re-held if their velocity then passes the target) around a projected
Gauss-Seidel solve of the contacts on the Delassus operator of the robot with the held
joints (under DART's friction rule optionally finished by an exact solve, ``pivoting.py``).
It does not reproduce DART's Dantzig pivoting (nor Bullet's cached multi-point
contacts), so individual trajectories drift apart; the friction coefficient is therefore
an effective one (default 0.6, calibrated against DART on random controllers other than
the cross-check's, see docs/hexapod.md) rather than DART's 1.0.

One formulation, two ways to run it: the step's functions (``HexapodStep``) run as they are
(eager) or, with ``compile=True``, through torch.compile (``torch_compiled.py`` only marks
the batch dynamic and pads it). Every tensor inside the step is batch-last, ``(legs, 3, 3,
B)``: inductor's C++ loops then run over the batch with full 16-wide vectors (batch-first,
they vectorised the innermost size-3 axes into masked 3-lane vectors: ~2x instead of ~4x),
and eager PyTorch is also faster that way (each op streams contiguous batch rows; measured
1.1-1.8x the earlier batch-first eager code). Small matrix products and the 3 x 3 / 6 x 6
inverses are elementwise code: no BLAS or LAPACK call per tiny matrix. The public state
(``initial_state``, ``simulate``) stays batch-first.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from tasks.hexapod.contact import DEFAULT_CONTACT, contact_settings
from tasks.hexapod.controller import check_params, control_schedule, joint_target_table, servo_velocity
from tasks.hexapod.joint_rows import joint_rows, project_released, update_active_set
from tasks.hexapod.model import NUM_LEGS, HexapodModel, inertia_matrix
from tasks.hexapod.pivoting import solve_box_lcp
from tasks.hexapod.pool import SimulatorPool

GRAVITY = 9.81
NDOF = 24
FRICTION_RULES = ("coulomb", "dart")
COMPILED_CHUNK = 1024


# ---- batch-last algebra: (..., n, m, B) matrices, (..., n, B) vectors ------------------------

def _mv(mat, vec):
    """``(..., n, m, B) x (..., m, B) -> (..., n, B)``."""
    return (mat * vec.unsqueeze(-3)).sum(-2)


def _mm(left, right):
    """``(..., n, k, B) x (..., k, m, B) -> (..., n, m, B)``."""
    return (left.unsqueeze(-2) * right.unsqueeze(-4)).sum(-3)


def _tr(mat):
    """``(..., n, m, B) -> (..., m, n, B)``."""
    return mat.transpose(-2, -3)


def _cross(a, b):
    """Cross products of ``(..., 3, B)`` vectors."""
    return torch.linalg.cross(a, b, dim=-2)


def _skew(vec):
    """``(..., 3, B)`` -> ``(..., 3, 3, B)`` cross-product matrices."""
    x, y, z = vec.unbind(-2)
    zero = torch.zeros_like(x)
    return torch.stack([torch.stack([zero, -z, y], -2), torch.stack([z, zero, -x], -2),
                        torch.stack([-y, x, zero], -2)], -3)


def _inv3(mat):
    """``(..., 3, 3, B)`` inverses by cofactors."""
    a00, a01, a02 = mat[..., 0, 0, :], mat[..., 0, 1, :], mat[..., 0, 2, :]
    a10, a11, a12 = mat[..., 1, 0, :], mat[..., 1, 1, :], mat[..., 1, 2, :]
    a20, a21, a22 = mat[..., 2, 0, :], mat[..., 2, 1, :], mat[..., 2, 2, :]
    c00, c01, c02 = a11 * a22 - a12 * a21, a12 * a20 - a10 * a22, a10 * a21 - a11 * a20
    c10, c11, c12 = a02 * a21 - a01 * a22, a00 * a22 - a02 * a20, a01 * a20 - a00 * a21
    c20, c21, c22 = a01 * a12 - a02 * a11, a02 * a10 - a00 * a12, a00 * a11 - a01 * a10
    inv_det = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    return torch.stack([torch.stack([c00, c10, c20], -2), torch.stack([c01, c11, c21], -2),
                        torch.stack([c02, c12, c22], -2)], -3) * inv_det[..., None, None, :]


def _inv6(mat):
    """``(..., 6, 6, B)`` symmetric positive definite inverses by 3 x 3 blocks."""
    upper, coupling, lower = mat[..., :3, :3, :], mat[..., :3, 3:, :], mat[..., 3:, 3:, :]
    lower_inv = _inv3(lower)
    bd = _mm(coupling, lower_inv)                             # B D^-1
    schur_inv = _inv3(upper - _mm(bd, _tr(coupling)))         # (A - B D^-1 B^T)^-1
    off = -_mm(schur_inv, bd)
    corner = lower_inv - _mm(_tr(bd), off)
    return torch.cat([torch.cat([schur_inv, off], -2), torch.cat([_tr(off), corner], -2)], -3)


def _rodrigues(rotvec):
    """``(3, B)`` rotation vectors -> ``(3, 3, B)`` rotation matrices."""
    theta = torch.linalg.vector_norm(rotvec, dim=0)[None, None]
    skew = _skew(rotvec)
    small = theta < 1e-8
    safe = torch.where(small, torch.ones_like(theta), theta)
    sin_term = torch.where(small, 1.0 - theta ** 2 / 6, torch.sin(safe) / safe)
    cos_term = torch.where(small, 0.5 - theta ** 2 / 24, (1.0 - torch.cos(safe)) / safe ** 2)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)[..., None]
    return eye + sin_term * skew + cos_term * _mm(skew, skew)


def _pad_batch(padded: int, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Batch-first ``tensors`` padded to ``padded`` rows by repeating their last row (the
    compiled kernels' batch sizes; unchanged when already that long)."""
    return tuple(x if x.shape[0] == padded else torch.cat([x, x[-1:].expand(padded - x.shape[0], *x.shape[1:])])
                 for x in tensors)


def _batch_last(x: torch.Tensor) -> torch.Tensor:
    """``(B, ...)`` -> contiguous ``(..., B)``."""
    return x.permute(*range(1, x.dim()), 0).contiguous()


def _batch_first(x: torch.Tensor) -> torch.Tensor:
    """``(..., B)`` -> ``(B, ...)`` (a view)."""
    return x.permute(x.dim() - 1, *range(x.dim() - 1))


# ---- what the step's functions pass each other ------------------------------------------------

class Dynamics(NamedTuple):
    """The tree's dynamics at one state, by blocks (base = 6 DoF, each leg = 3 joints),
    batch-last: ``m_bb`` (6, 6, B), ``m_bq`` (6 legs, 6, 3, B), ``m_qq`` (6, 3, 3, B) of the
    mass matrix; ``g_b`` (6, B), ``g_q`` (6, 3, B) of ``g - C v``; foot contact Jacobians
    ``jc_base`` (6, 3, 6, B) and ``jc_leg`` (6, 3, 3, B) (rows world x, y, z); foot centre
    heights ``height`` (6, B)."""

    m_bb: torch.Tensor
    m_bq: torch.Tensor
    m_qq: torch.Tensor
    g_b: torch.Tensor
    g_q: torch.Tensor
    jc_base: torch.Tensor
    jc_leg: torch.Tensor
    height: torch.Tensor

    def mass_matrix(self) -> torch.Tensor:
        """Assembled ``(B, 24, 24)`` (DART's order: base angular, base linear, joints)."""
        batch = self.m_bb.shape[-1]
        mass = self.m_bb.new_zeros(batch, NDOF, NDOF)
        mass[:, :6, :6] = _batch_first(self.m_bb)
        for leg in range(NUM_LEGS):
            cols = slice(6 + 3 * leg, 9 + 3 * leg)
            coupling = _batch_first(self.m_bq[leg])
            mass[:, :6, cols] = coupling
            mass[:, cols, :6] = coupling.transpose(1, 2)
            mass[:, cols, cols] = _batch_first(self.m_qq[leg])
        return mass

    def forces(self) -> torch.Tensor:
        """``g - C v`` assembled, ``(B, 24)``."""
        return torch.cat([self.g_b, self.g_q.reshape(18, -1)], 0).t()

    def contact_jacobian(self) -> torch.Tensor:
        """``(B, 6, 3, 24)``."""
        batch = self.m_bb.shape[-1]
        jac = self.m_bb.new_zeros(batch, NUM_LEGS, 3, NDOF)
        jac[..., :6] = _batch_first(self.jc_base)
        for leg in range(NUM_LEGS):
            jac[:, leg, :, 6 + 3 * leg:9 + 3 * leg] = _batch_first(self.jc_leg[leg])
        return jac


class PassContext(NamedTuple):
    """What every active-set pass of a step starts from, batch-last: the mass-matrix blocks
    and contact Jacobians of ``Dynamics``, the momenta ``p_b`` (6, B), ``p_q`` (6, 3, B) of
    the unconstrained velocity, the joint rows' ``target``, ``lo``, ``hi`` (6, 3, B) and the
    contacts' ``active`` (feet penetrating) and normal velocity targets ``target_n`` (6, B)."""

    m_bb: torch.Tensor
    m_bq: torch.Tensor
    m_qq: torch.Tensor
    jc_base: torch.Tensor
    jc_leg: torch.Tensor
    p_b: torch.Tensor
    p_q: torch.Tensor
    target: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    active: torch.Tensor
    target_n: torch.Tensor


class PassAlgebra(NamedTuple):
    """An active-set pass's velocities without contact impulses (``base_vel`` (6, B),
    ``joint_vel`` (6, 3, B)) and the maps from contact impulses to velocity changes:
    ``contact_map`` (6, 3, 6, B) and ``base_inv`` (6, 6, B); with released joints also
    ``leg_inv`` (6, 3, 3, B), ``free_m_bq`` (6, 6, 3, B) and ``free_jc_leg`` (6, 3, 3, B)
    (None in the first pass, where every joint is held)."""

    base_vel: torch.Tensor
    joint_vel: torch.Tensor
    contact_map: torch.Tensor
    base_inv: torch.Tensor
    leg_inv: torch.Tensor | None = None
    free_m_bq: torch.Tensor | None = None
    free_jc_leg: torch.Tensor | None = None


class ContactProblem(NamedTuple):
    """``vel = free_vel + W impulse`` over the 18 contact rows (foot, x/y/normal), for
    ``sweep``: ``delassus_t`` (column, row, B) = W transposed, so that a column is contiguous;
    ``free_vel`` (the velocities without contact impulses), ``vel``, ``impulse``, normal
    ``goal`` and ``inv_diag`` (0 for feet off the floor), each (18, B)."""

    delassus_t: torch.Tensor
    free_vel: torch.Tensor
    vel: torch.Tensor
    impulse: torch.Tensor
    goal: torch.Tensor
    inv_diag: torch.Tensor


class HexapodStep:
    """The time step's functions, batch-last, for the model and options of ``sim`` (a
    ``TorchHexapodSimulator``). ``TorchHexapodSimulator._step`` calls ``front``, ``sweep`` x
    iterations and ``pass_finish`` for the first active-set pass, ``gather``,
    ``pass_setup``, ``sweep`` and ``pass_finish`` for each later pass (``warm_start`` before
    the second solve of DART's friction rule), then ``integrate``:
    these methods as they are (eager), or the same methods compiled (``torch_compiled``).
    State: ``rot`` (3, 3, B), ``pos`` (3, B), ``q`` (18, B), ``v`` (24, B); contact impulses
    ``impulse`` (18, B)."""

    def __init__(self, sim: "TorchHexapodSimulator"):
        self.sim = sim

    # The seam with the compiled path (``torch_compiled.CompiledStep``): eager, no padding.
    @staticmethod
    def padded(batch: int) -> int:
        return batch

    @staticmethod
    def pad_rows(rows: torch.Tensor) -> torch.Tensor:
        return rows

    # ---- dynamics ---------------------------------------------------------------------------

    def leg_frames(self, rot, pos, q):
        """World-frame kinematics of the legs: link rotations (6 legs, 3 links, 3, 3, B), joint
        origins (6, 3 joints, 3, B), joint axes (6, 3 joints, 3, B), link CoMs (6, 3 links, 3,
        B), foot centres and foot bottoms (6, 3, B), link inertias about their CoMs (6, 3 links,
        3, 3, B)."""
        consts, model = self.sim._consts(q.dtype, q.device), self.sim.model
        batch = q.shape[-1]
        leg_q = q.reshape(NUM_LEGS, 3, batch)
        yaw = leg_q[:, 0] + consts["hip_yaw"][:, None]
        cos_yaw, sin_yaw = torch.cos(yaw), torch.sin(yaw)
        zeros, ones = torch.zeros_like(cos_yaw), torch.ones_like(cos_yaw)

        def yaw_pitch(cos_p, sin_p):  # Rz(yaw) Ry(p), (6, 3, 3, B)
            return torch.stack([torch.stack([cos_yaw * cos_p, -sin_yaw, cos_yaw * sin_p], -2),
                                torch.stack([sin_yaw * cos_p, cos_yaw, sin_yaw * sin_p], -2),
                                torch.stack([-sin_p, zeros, cos_p], -2)], -3)

        femur_pitch, tibia_pitch = leg_q[:, 1], leg_q[:, 1] - leg_q[:, 2]
        link_rot = torch.stack([yaw_pitch(ones, zeros),
                                yaw_pitch(torch.cos(femur_pitch), torch.sin(femur_pitch)),
                                yaw_pitch(torch.cos(tibia_pitch), torch.sin(tibia_pitch))], 1)
        link_rot = _mm(rot[None, None], link_rot)                              # base -> world
        hip = torch.cat([consts["hip_xy"][..., None].expand(NUM_LEGS, 2, batch), zeros[:, None]], 1)
        yaw_origin = pos[None] + _mv(rot[None], hip)                            # (6, 3, B)
        pitch_origin = yaw_origin + model.hip_length * link_rot[:, 0, :, 0]
        knee_origin = pitch_origin + model.femur_length * link_rot[:, 1, :, 0]
        origins = torch.stack([yaw_origin, pitch_origin, knee_origin], 1)
        zaxis = rot[None, :, 2].expand(NUM_LEGS, 3, batch)
        axes = torch.stack([zaxis, link_rot[:, 0, :, 1], -link_rot[:, 0, :, 1]], 1)
        coms = origins + _mv(link_rot, consts["coms"][..., None])
        fx, _, fz = model.foot_offset
        feet = knee_origin + fx * link_rot[:, 2, :, 0] + fz * link_rot[:, 2, :, 2]
        bottom = torch.cat([feet[:, :2], feet[:, 2:] - model.foot_radius], 1)
        inertias = _mm(_mm(link_rot, consts["inertias"][..., None]), _tr(link_rot))
        return link_rot, origins, axes, coms, feet, bottom, inertias

    def dynamics(self, rot, pos, q, v) -> Dynamics:
        """``Dynamics`` of the tree at base pose ``rot``, ``pos``, joints ``q`` and velocities
        ``v`` (world-frame base velocities, as DART's FreeJoint), all batch-last."""
        consts, model = self.sim._consts(q.dtype, q.device), self.sim.model
        batch, dtype, dev = q.shape[-1], q.dtype, q.device
        eye = torch.eye(3, dtype=dtype, device=dev)
        _, origins, axes, coms, feet, bottom, inertias = self.leg_frames(rot, pos, q)
        w_base, v_base = v[:3], v[3:6]
        # Velocities and velocity-product accelerations down each leg.
        joint_w = axes * v[6:].reshape(NUM_LEGS, 3, batch)[:, :, None]         # (6, 3 joints, 3, B)
        w_prev, alpha_prev = w_base[None].expand(NUM_LEGS, 3, batch), torch.zeros_like(origins[:, 0])
        v_origin = v_base[None] + _cross(w_prev, origins[:, 0] - pos[None])
        a_origin = _cross(w_prev, v_origin - v_base[None])
        link_w, link_alpha, link_acc = [], [], []
        for link in range(3):
            w_link = w_prev + joint_w[:, link]
            alpha_link = alpha_prev + _cross(w_prev, joint_w[:, link])
            lever = coms[:, link] - origins[:, link]
            v_com = v_origin + _cross(w_link, lever)
            link_acc.append(a_origin + _cross(alpha_link, lever) + _cross(w_link, v_com - v_origin))
            link_w.append(w_link)
            link_alpha.append(alpha_link)
            if link < 2:   # next joint origin, a point of this link
                lever = origins[:, link + 1] - origins[:, link]
                v_next = v_origin + _cross(w_link, lever)
                a_origin = a_origin + _cross(alpha_link, lever) + _cross(w_link, v_next - v_origin)
                v_origin = v_next
            w_prev, alpha_prev = w_link, alpha_link
        link_w, link_alpha, link_acc = (torch.stack(x, 1) for x in (link_w, link_alpha, link_acc))
        # Mass-matrix blocks from the link motions each joint causes (no 24-column Jacobians):
        # joint j moves link i >= j with angular velocity a_j and CoM velocity a_j x (p_i - o_j).
        lower = torch.tensor([[1.0, 0, 0], [1, 1, 0], [1, 1, 1]], dtype=dtype, device=dev)[:, :, None, None]
        lever = coms[:, :, None] - origins[:, None]                          # (6, i, j, 3, B)
        axis = axes[:, None].expand_as(lever)
        ang_motion = axis * lower                                            # per (i, j)
        lin_motion = _cross(axis, lever) * lower
        ang_momentum = _mv(inertias[:, :, None], ang_motion)                 # I_i a_j (6, i, j, 3, B)
        link_mass = consts["masses"][:, :, None, None, None]
        m_qq = (_mm(ang_motion, _tr(ang_momentum)) + link_mass * _mm(lin_motion, _tr(lin_motion))).sum(1)
        com_offset = coms - pos[None, None]                                  # (6, i, 3, B)
        mom_lin = (link_mass * lin_motion).sum(1)                            # (6, j, 3, B)
        mom_ang = (ang_momentum + link_mass * _cross(com_offset[:, :, None].expand_as(lin_motion),
                                                     lin_motion)).sum(1)
        m_bq = _tr(torch.cat([mom_ang, mom_lin], -2))                        # (6 legs, 6, 3, B)
        # Composite inertia of the legs about the base origin, plus the trunk (CoM at the origin).
        mass_l = consts["masses"][..., None, None]                           # (6, 3, 1, 1)
        dist2 = (com_offset * com_offset).sum(-2)[:, :, None, None]
        outer = com_offset[:, :, :, None] * com_offset[:, :, None]
        rot_in = (inertias + mass_l[..., None] * (dist2 * eye[..., None] - outer)).sum((0, 1))
        first_moment = _skew((mass_l * com_offset).sum((0, 1)))              # sum m_i d_i, as a matrix
        trunk_inertia = _mm(_mm(rot, consts["trunk_inertia"][..., None]), _tr(rot))
        lin_block = ((consts["leg_mass"] + model.trunk.mass) * eye)[..., None].expand(3, 3, batch)
        m_bb = torch.cat([torch.cat([rot_in + trunk_inertia, first_moment], -2),
                          torch.cat([-first_moment, lin_block], -2)], -3)
        # g - C v: per link, torque -(I alpha + w x I w) and force m (g - a).
        torque = -(_mv(inertias, link_alpha) + _cross(link_w, _mv(inertias, link_w)))
        gravity = torch.tensor([0.0, 0.0, -GRAVITY], dtype=dtype, device=dev)[:, None]
        force = mass_l * (gravity - link_acc)
        g_q = ((ang_motion * torque[:, :, None]).sum(-2) + (lin_motion * force[:, :, None]).sum(-2)).sum(1)
        trunk_gyro = _cross(w_base, _mv(trunk_inertia, w_base))
        g_b = torch.cat([(torque + _cross(com_offset, force)).sum((0, 1)) - trunk_gyro,
                         force.sum((0, 1)) + model.trunk.mass * gravity], 0)
        # Contact Jacobians at the sphere bottoms (attached to the tibia): base and leg parts.
        jc_base = torch.cat([-_skew(bottom - pos[None]),
                             eye[None, :, :, None].expand(NUM_LEGS, 3, 3, batch)], -2)
        jc_leg = _tr(_cross(axes, bottom[:, None] - origins))
        return Dynamics(m_bb, m_bq, m_qq, g_b, g_q, jc_base, jc_leg, feet[:, 2])

    @staticmethod
    def factor(m_bb, m_bq, m_qq, free):
        """Schur complement on the base of the mass matrix restricted to the base and the
        ``free`` joints (6, 3, B) (others held): per-leg 3 x 3 inverses and the 6 x 6 inverse,
        instead of a 24 x 24 system. Returns (leg inverses (6, 3, 3, B), masked ``m_bq``,
        base inverse (6, 6, B))."""
        free_mask = free.to(m_bb.dtype)
        m_bq = m_bq * free_mask[:, None]
        pair_mask = free_mask[:, :, None] * free_mask[:, None]
        eye = torch.eye(3, dtype=m_bb.dtype, device=m_bb.device)[None, :, :, None]
        leg_inv = _inv3(m_qq * pair_mask + eye * (1 - free_mask)[:, :, None])   # held joints: identity
        base_inv = _inv6(m_bb - _mm(_mm(m_bq, leg_inv), _tr(m_bq)).sum(0))
        return leg_inv * pair_mask, m_bq, base_inv

    @staticmethod
    def solve_factored(factors, y_b, y_q):
        """``M_ff x = y`` with ``factor``'s output: ``x_b`` (6, B), ``x_q`` (6, 3, B)."""
        leg_inv, m_bq, base_inv = factors
        x_b = _mv(base_inv, y_b - _mv(_mm(m_bq, leg_inv), y_q).sum(0))
        x_q = _mv(leg_inv, y_q - _mv(_tr(m_bq), x_b[None]))
        return x_b, x_q

    # ---- the step's kernels -----------------------------------------------------------------

    def front(self, rot, pos, q, v, impulse, targets):
        """Dynamics, unconstrained step, constraint rows and the first active-set pass's set-up,
        from the state, the previous step's contact impulses (warm start) and the joint
        targets (18, B). Returns the ``PassContext``, the first pass's ``held`` joints (all,
        (6, 3, B) bool), the ``fixed`` impulses of released joints (none yet, (6, 3, B)) and
        its ``pass_setup`` output."""
        sim, model = self.sim, self.sim.model
        dt, vmax = sim.dt, model.velocity_limit
        batch = q.shape[-1]
        shape = (NUM_LEGS, 3, batch)
        command = servo_velocity(targets, q, dt, vmax)
        dyn = self.dynamics(rot, pos, q, v)
        # Unconstrained step v' = v + dt M^-1 (g - C v).
        all_free = torch.ones(shape, dtype=torch.bool, device=q.device)
        factors = self.factor(dyn.m_bb, dyn.m_bq, dyn.m_qq, all_free)
        acc_b, acc_q = self.solve_factored(factors, dyn.g_b, dyn.g_q)
        v_free = v + dt * torch.cat([acc_b, acc_q.reshape(18, batch)], 0)
        target, lo, hi = joint_rows(v_free[6:], command, vmax, model.effort_limit * dt,
                                    sim.velocity_limit_rows)
        depth = model.foot_radius - dyn.height
        target_n = torch.clamp(sim.erp * depth / dt, max=sim.max_erv)
        # Momentum of the unconstrained velocity, by blocks.
        vel_b, vel_q = v_free[:6], v_free[6:].reshape(shape)
        p_b = _mv(dyn.m_bb, vel_b) + _mv(dyn.m_bq, vel_q).sum(0)
        p_q = _mv(_tr(dyn.m_bq), vel_b[None]) + _mv(dyn.m_qq, vel_q)
        ctx = PassContext(dyn.m_bb, dyn.m_bq, dyn.m_qq, dyn.jc_base, dyn.jc_leg, p_b, p_q,
                          target.reshape(shape), lo.reshape(shape), hi.reshape(shape), depth > 0, target_n)
        held = torch.ones(shape, dtype=torch.bool, device=q.device)
        fixed = torch.zeros(shape, dtype=q.dtype, device=q.device)
        algebra, problem = self.pass_setup(ctx, held, fixed, impulse, first=True)
        return ctx, held, fixed, algebra, problem

    def pass_setup(self, ctx: PassContext, held, fixed, impulse, first: bool = False):
        """Set-up of one active-set pass: joints in ``held`` (6, 3, B) at their target velocity,
        released ones pushed by their ``fixed`` impulse (6, 3, B). Returns its ``PassAlgebra``
        and the ``ContactProblem`` warm-started from ``impulse`` (18, B). ``first``: every
        joint held, the robot moves as one rigid body (6 x 6 composite inertia)."""
        batch, dtype = ctx.p_b.shape[-1], ctx.p_b.dtype
        q_held = ctx.target * held.to(dtype)
        # Right-hand side with held joints moved over: y = p + fixed - M_{f,h} target_h.
        y_b = ctx.p_b - _mv(ctx.m_bq, q_held).sum(0)
        y_q = ctx.p_q + fixed - _mv(ctx.m_qq, q_held)
        if first:
            base_inv = _inv6(ctx.m_bb)
            x_b, x_q = _mv(base_inv, y_b), torch.zeros_like(y_q)
            contact_map = ctx.jc_base
            rows = contact_map.reshape(18, 6, batch)
            delassus = _mm(_mm(rows, base_inv), _tr(rows))
            algebra = PassAlgebra(x_b, x_q + q_held, contact_map, base_inv)
        else:
            free = ~held
            factors = self.factor(ctx.m_bb, ctx.m_bq, ctx.m_qq, free)
            leg_inv, free_m_bq, base_inv = factors
            x_b, x_q = self.solve_factored(factors, y_b, y_q)
            # Delassus operator of the contacts with the held joints: W = K S^-1 K^T + local.
            free_jc_leg = ctx.jc_leg * free.to(dtype)[:, None]
            jc_leg_inv = _mm(free_jc_leg, leg_inv)
            contact_map = ctx.jc_base - _mm(jc_leg_inv, _tr(free_m_bq))     # (6, 3, 6, B)
            rows = contact_map.reshape(18, 6, batch)
            local = _mm(jc_leg_inv, _tr(free_jc_leg))                         # (6, 3, 3, B), per foot
            eye = torch.eye(NUM_LEGS, dtype=dtype, device=ctx.p_b.device)
            delassus = _mm(_mm(rows, base_inv), _tr(rows)) + (
                local[:, :, None] * eye[:, None, :, None, None]).reshape(18, 18, batch)
            algebra = PassAlgebra(x_b, x_q + q_held, contact_map, base_inv, leg_inv, free_m_bq, free_jc_leg)
        free_vel = (_mv(ctx.jc_base, x_b[None]) + _mv(ctx.jc_leg, algebra.joint_vel)).reshape(18, batch)
        return algebra, self.contact_problem(delassus, free_vel, ctx, impulse)

    def contact_problem(self, delassus, free_vel, ctx: PassContext, impulse) -> ContactProblem:
        """``vel = free_vel + W impulse`` for ``sweep``, from the Delassus operator ``W``
        (18, 18, B) and the contact velocities without impulses (18, B); feet off the floor
        get no impulse (warm start dropped, inverse diagonal 0). The inverse diagonal carries
        the relaxation factor: ``sweep`` is then successive over-relaxation."""
        batch = free_vel.shape[-1]
        delassus_t = delassus.transpose(0, 1).contiguous()
        on = ctx.active.repeat_interleave(3, 0).to(free_vel.dtype)
        inv_diag = (on * self.sim.relaxation) / (torch.diagonal(delassus, dim1=0, dim2=1).t() * (1 + 1e-5))
        zero = torch.zeros_like(ctx.target_n)
        goal = torch.stack([zero, zero, ctx.target_n], 1).reshape(18, batch)
        problem = ContactProblem(delassus_t, free_vel, free_vel, impulse, goal, inv_diag)
        return self.warm_start(ctx, problem, impulse)

    @staticmethod
    def warm_start(ctx: PassContext, problem: ContactProblem, impulse) -> ContactProblem:
        """``problem`` started from the contact impulses ``impulse`` (18, B); feet off the
        floor start from none."""
        impulse = impulse * ctx.active.repeat_interleave(3, 0).to(impulse.dtype)
        vel = problem.free_vel + (problem.delassus_t * impulse[:, None]).sum(0)
        return problem._replace(vel=vel, impulse=impulse)

    def pass_finish(self, ctx: PassContext, held, fixed, algebra: PassAlgebra, impulse, last: bool,
                    first: bool = False):
        """End of an active-set pass, from the contact impulses ``impulse`` (18, B). Returns the
        base (6, B) and joint (6, 3, B) velocities, the next ``held``/``fixed`` and which
        controllers changed their active set (B,). ``last``: no next pass, released joints
        are projected on their rows instead."""
        batch = ctx.p_b.shape[-1]
        free = ~held
        leg_impulse = impulse.reshape(NUM_LEGS, 3, batch)
        # Velocity change from the contact impulses.
        d_b = _mv(algebra.base_inv, _mv(_tr(algebra.contact_map), leg_impulse).sum(0))
        if first:
            d_q = torch.zeros_like(algebra.joint_vel)
        else:
            d_q = _mv(algebra.leg_inv, _mv(_tr(algebra.free_jc_leg), leg_impulse)
                      - _mv(_tr(algebra.free_m_bq), d_b[None]))
        v_b, v_q = algebra.base_vel + d_b, algebra.joint_vel + d_q
        if last:
            v_q = project_released(v_q, free, fixed, ctx.target, ctx.hi, ctx.lo)
            return v_b, v_q, held, fixed, torch.zeros(batch, dtype=torch.bool, device=v_b.device)
        # Impulses the held joints needed: their rows of M v+ - p - J^T impulse.
        joint_impulse = (_mv(_tr(ctx.m_bq), v_b[None]) + _mv(ctx.m_qq, v_q) - ctx.p_q
                         - _mv(_tr(ctx.jc_leg), leg_impulse))
        held, fixed, changed = update_active_set(held, free, fixed, joint_impulse, v_q,
                                                 ctx.target, ctx.hi, ctx.lo)
        return v_b, v_q, held, fixed, changed.any(0).any(0)

    def sweep(self, delassus_t, vel, impulse, goal, inv_diag, bounds=None, normal_only: bool = False):
        """One projected Gauss-Seidel sweep over the 18 contact rows (a ``ContactProblem``'s
        tensors): normal impulse >= 0 with velocity >= goal (complementary), friction within
        +-mu normal per axis, or within ``+-bounds[foot]`` (a list of six (B,) rows) when
        given. ``normal_only``: the normal rows only (friction impulses left as they are).
        Returns the new ``vel`` and ``impulse`` (18, B). Written without in-place updates
        (impulses as a list of (B,) rows) so that it compiles into one loop."""
        mu = self.sim.friction
        rows = list(impulse.unbind(0))
        for foot in range(NUM_LEGS):
            normal = 3 * foot + 2
            new = torch.clamp(rows[normal] - (vel[normal] - goal[normal]) * inv_diag[normal], min=0.0)
            vel = torch.addcmul(vel, delassus_t[normal], new - rows[normal])
            rows[normal] = new
            if normal_only:
                continue
            bound = mu * new if bounds is None else bounds[foot]
            for row in (normal - 2, normal - 1):
                new = torch.minimum(torch.maximum(rows[row] - vel[row] * inv_diag[row], -bound), bound)
                vel = torch.addcmul(vel, delassus_t[row], new - rows[row])
                rows[row] = new
        return vel, torch.stack(rows)

    @staticmethod
    def gather(ctx: PassContext, held, fixed, impulse, rows):
        """The controllers ``rows`` (batch-last) of a pass's context and state."""
        return PassContext(*(x[..., rows] for x in ctx)), held[..., rows], fixed[..., rows], impulse[:, rows]

    def integrate(self, rot, pos, q, v_b, v_q):
        """``r += v dt``, ``R <- exp(w dt) R``, ``q += qd dt``; returns (rot, pos, q, v (24, B))."""
        dt = self.sim.dt
        v = torch.cat([v_b, v_q.reshape(18, v_b.shape[-1])], 0)
        pos = pos + v[3:6] * dt
        rot = _mm(_rodrigues(v[:3] * dt), rot)
        q = q + dt * v[6:]
        return rot, pos, q, v


class TorchHexapodSimulator:
    """``run(params)``: ``(B, 36)`` controller parameters in [0, 1] -> ``(B, 7)`` final base
    pose ``(x, y, z, yaw, roll, pitch, 0)`` in the initial base frame (the columns of
    ``DartSimulator.run``), on the device of ``params`` and in its floating dtype.

    ``contact``: the contact model, a name of ``contact.CONTACT_MODELS`` (default
    ``dart-pivoting``, the closest to DART); ``friction``, ``friction_rule``, ``iterations``,
    ``relaxation`` and ``pivots``, when given, override its settings.
    ``compute_dtype``: dtype used inside (default: the input's; float32 and float64 final
    poses agree to ~3e-5 m). ``iterations``: Gauss-Seidel sweeps over the contacts per
    active-set pass; ``passes``: active-set passes over the joint rows; ``chunk``: largest
    batch simulated at once; ``compile``: run the step's functions through torch.compile.
    ``friction_rule``: ``"coulomb"`` bounds each foot's friction by ``friction`` times its
    normal impulse in the solution; ``"dart"`` by ``friction`` times its normal impulse in
    the same step solved without friction (joints included), as DART's Dantzig solver does
    (it sets the bounds of the friction rows when it reaches them, after every other row:
    docs/hexapod.md, "One step against DART"). It solves each step twice; the frictionless
    solve sweeps the normal rows only after its first sweep (which drops the warm start's
    friction), and its normal impulses are the warm start of the step proper.
    ``relaxation``: successive over-relaxation
    factor of the sweeps, in (0, 2) (1: plain Gauss-Seidel; docs/hexapod.md, "Faster
    convergence"). ``pivots``: under DART's rule, after the sweeps, solve each contact problem
    exactly by principal pivoting (``pivoting.py``; at most ``pivots`` linear solves,
    0: off, the sweeps' impulses as they are); ``pivoting_counts`` adds up, over this
    simulator's steps, the contact problems pivoted, those solved at the first solve and
    those not solved (which keep the sweeps' impulses).
    """

    def __init__(self, model: HexapodModel | None = None, dt: float = 0.02, duration: float = 3.0,
                 start_height: float = 0.15, contact: str = DEFAULT_CONTACT, friction: float | None = None,
                 iterations: int | None = None, passes: int = 4, erp: float = 0.01, max_erv: float = 1e-3,
                 chunk: int | None = None, compute_dtype: torch.dtype | None = None,
                 velocity_limit_rows: bool = True, compile: bool = False, friction_rule: str | None = None,
                 relaxation: float | None = None, pivots: int | None = None):
        settings = contact_settings(contact, friction=friction, friction_rule=friction_rule, iterations=iterations,
                                    relaxation=relaxation, pivots=pivots)
        friction, friction_rule, iterations = settings["friction"], settings["friction_rule"], settings["iterations"]
        relaxation, pivots = settings["relaxation"], settings["pivots"]
        self.contact = contact
        if friction_rule not in FRICTION_RULES:
            raise ValueError(f"friction_rule must be one of {FRICTION_RULES}, got {friction_rule!r}")
        if not 0.0 < float(relaxation) < 2.0:
            raise ValueError(f"relaxation must be in (0, 2) (Gauss-Seidel converges there), got {relaxation}")
        if int(pivots) < 0 or (int(pivots) > 0 and friction_rule != "dart"):
            raise ValueError(f"pivots must be >= 0, and > 0 only with friction_rule='dart' (the rule under "
                             f"which the contact problem is a box LCP), got {pivots} with {friction_rule!r}")
        self.friction_rule, self.relaxation, self.pivots = friction_rule, float(relaxation), int(pivots)
        self.pivoting_counts = {"problems": 0, "first_solve": 0, "not_solved": 0}
        self.model = model or HexapodModel()
        self.dt, self.duration, self.start_height = float(dt), float(duration), float(start_height)
        self.friction, self.iterations, self.passes = float(friction), int(iterations), int(passes)
        # Compiled kernels are fastest on chunks that stay in cache (per-controller cost at
        # 4096 is 3x that at 1024 on this CPU); eager ones on large chunks.
        chunk = chunk if chunk is not None else (COMPILED_CHUNK if compile else 4096)
        self.erp, self.max_erv, self.chunk = float(erp), float(max_erv), int(chunk)
        self.compute_dtype = compute_dtype
        self.velocity_limit_rows = bool(velocity_limit_rows)
        self.schedule = control_schedule(self.dt, self.duration)
        model = self.model
        links = [model.leg_links(leg) for leg in range(NUM_LEGS)]
        self._masses = torch.tensor([[link.mass for link in leg] for leg in links], dtype=torch.float64)
        self._coms = torch.tensor([[link.com for link in leg] for leg in links], dtype=torch.float64)
        self._inertias = torch.tensor(np.array([[inertia_matrix(link) for link in leg] for leg in links]),
                                      dtype=torch.float64)
        self._trunk_inertia = torch.tensor(inertia_matrix(model.trunk), dtype=torch.float64)
        self._hip_xy = torch.tensor(model.hip_xy, dtype=torch.float64)
        self._hip_yaw = torch.tensor(model.hip_yaw, dtype=torch.float64)
        self._cache = {}
        self.compile = bool(compile)
        self._kernel_set = None

    def config(self) -> dict:
        return {"contact": self.contact, "friction": self.friction, "iterations": self.iterations,
                "passes": self.passes, "erp": self.erp, "max_erv": self.max_erv,
                "velocity_limit_rows": self.velocity_limit_rows,
                "compute_dtype": str(self.compute_dtype).replace("torch.", "") if self.compute_dtype else None,
                "compile": self.compile, "friction_rule": self.friction_rule, "relaxation": self.relaxation,
                "pivots": self.pivots}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_kernel_set"] = None          # compiled functions do not pickle; rebuilt on use
        return state

    @property
    def _kernels(self):
        """The step's functions: ``HexapodStep`` itself, or the same functions compiled."""
        if self._kernel_set is None:
            step = HexapodStep(self)
            if self.compile:
                from tasks.hexapod.torch_compiled import CompiledStep
                step = CompiledStep(step)
            self._kernel_set = step
        return self._kernel_set

    def _consts(self, dtype, dev):
        """The model's arrays in ``dtype`` on ``dev`` (cached): per leg and link ``masses``
        (6, 3), ``coms`` (6, 3, 3), ``inertias`` (6, 3, 3, 3); ``trunk_inertia`` (3, 3),
        ``hip_xy`` (6, 2), ``hip_yaw`` (6,), and the legs' total ``leg_mass`` (a float)."""
        key = (dtype, dev)
        if key not in self._cache:
            self._cache[key] = {name: getattr(self, "_" + name).to(dev, dtype) for name in
                                ("masses", "coms", "inertias", "trunk_inertia", "hip_xy", "hip_yaw")}
            self._cache[key]["leg_mass"] = float(self._cache[key]["masses"].sum())
        return self._cache[key]

    def dynamics(self, rot, pos, q, v) -> Dynamics:
        """``Dynamics`` (batch-last blocks) at the batch-first state of ``simulate``: base pose
        (rot (B, 3, 3), pos (B, 3)), joints q (B, 18) and velocities v (B, 24), world frame."""
        return HexapodStep(self).dynamics(*(_batch_last(x) for x in (rot, pos, q, v)))

    # ---- simulation -----------------------------------------------------------------------

    def run(self, params: torch.Tensor) -> torch.Tensor:
        """``(B, 36)`` -> ``(B, 7)`` final poses. Runs under ``torch.inference_mode`` whatever
        the caller's mode: the simulation is not differentiable, skipping autograd's
        bookkeeping saves ~10 % eager, and compiled kernels then see one grad mode only
        (a mode change would recompile them)."""
        check_params(params)
        out_dtype = params.dtype if params.is_floating_point() else torch.float32
        if params.shape[0] == 0:
            return torch.zeros(0, 7, dtype=out_dtype, device=params.device)
        with torch.inference_mode():
            parts = [self._run_chunk(p, out_dtype) for p in params.split(self.chunk)]
        return torch.cat(parts, 0)  # made outside inference mode: a normal tensor, callers may update it

    def _run_chunk(self, params: torch.Tensor, out_dtype) -> torch.Tensor:
        table = joint_target_table(params).to(self.compute_dtype or out_dtype)
        return self.simulate(table)[0].to(out_dtype)

    def initial_state(self, batch: int, dtype, device) -> tuple:
        """(R (B, 3, 3), r (B, 3), q (B, 18), v (B, 24)): at rest, base at ``start_height``."""
        rot = torch.eye(3, dtype=dtype, device=device).expand(batch, 3, 3).clone()
        pos = torch.zeros(batch, 3, dtype=dtype, device=device)
        pos[:, 2] = self.start_height
        return (rot, pos, torch.zeros(batch, 18, dtype=dtype, device=device),
                torch.zeros(batch, NDOF, dtype=dtype, device=device))

    def simulate(self, table: torch.Tensor, state: tuple | None = None, start: int = 0,
                 steps: int | None = None) -> tuple[torch.Tensor, tuple]:
        """``(B, 100, 18)`` joint target table -> ``(B, 7)`` final pose and the final state
        (as ``initial_state``, batch-first); ``state``/``start``/``steps`` run part of the
        schedule from a given state."""
        batch, dtype, dev = table.shape[0], table.dtype, table.device
        state = state if state is not None else self.initial_state(batch, dtype, dev)
        kernels = self._kernels
        padded = kernels.padded(batch)
        table, *state = _pad_batch(padded, table, *state)
        self._consts(dtype, dev)   # filled outside the compiled functions
        targets = table.permute(1, 2, 0).contiguous()                       # (samples, 18, B)
        rot, pos, q, v = (_batch_last(x) for x in state)                    # (3, 3, B), (3, B), (18, B), (24, B)
        impulse = torch.zeros(18, padded, dtype=dtype, device=dev)
        end = len(self.schedule) if steps is None else start + steps
        for k in range(start, end):
            rot, pos, q, v, impulse = self._step(kernels, rot, pos, q, v, impulse, targets[self.schedule[k]])
        rot, pos, q, v = (_batch_first(x)[:batch].contiguous() for x in (rot, pos, q, v))
        yaw = torch.atan2(-rot[:, 0, 1], rot[:, 0, 0])
        roll = torch.atan2(-rot[:, 1, 2], rot[:, 2, 2])
        pitch = torch.asin(torch.clamp(rot[:, 0, 2], -1.0, 1.0))
        pose = torch.stack([pos[:, 0], pos[:, 1], pos[:, 2], yaw, roll, pitch, torch.zeros_like(yaw)], 1)
        return pose, (rot, pos, q, v)

    def step(self, state: tuple, targets: torch.Tensor,
             impulse: torch.Tensor | None = None) -> tuple[tuple, torch.Tensor]:
        """One time step of every controller from ``state`` (as ``initial_state``,
        batch-first) towards joint ``targets (B, 18)``, warm-started from the previous step's
        contact impulses ``impulse (B, 6, 3)`` (per foot, world x, y, z in N s; None: zero,
        as at the start of ``simulate``). Returns the next state and this step's contact
        impulses ``(B, 6, 3)``: the step-level view that ``studies.hexapod_dart.step_check`` compares
        with DART's."""
        batch, dtype, dev = targets.shape[0], targets.dtype, targets.device
        if targets.shape != (batch, 18) or len(state) != 4 or any(x.shape[0] != batch for x in state):
            raise ValueError(f"targets must be (B, 18) and state four tensors of batch B, got "
                             f"{tuple(targets.shape)} and {[tuple(x.shape) for x in state]}")
        impulse = torch.zeros(batch, 6, 3, dtype=dtype, device=dev) if impulse is None else impulse
        kernels = self._kernels
        padded = kernels.padded(batch)
        targets, impulse, *state = _pad_batch(padded, targets, impulse, *state)
        self._consts(dtype, dev)   # filled outside the compiled functions
        rot, pos, q, v = (_batch_last(x.to(dtype)) for x in state)
        *after, impulse = self._step(kernels, rot, pos, q, v, impulse.reshape(padded, 18).t().contiguous(),
                                     targets.t().contiguous())
        next_state = tuple(_batch_first(x)[:batch].contiguous() for x in after)
        return next_state, impulse.t()[:batch].reshape(batch, 6, 3).contiguous()

    def _step(self, kernels, rot, pos, q, v, impulse, targets):
        """One DART step for the batch (batch-last state, contact impulses (18, B) of the
        previous step as warm start, joint targets (18, B)) with ``kernels`` (``HexapodStep``
        or its compiled form). Under ``friction_rule="dart"`` the step is first solved
        without friction (joints and normal impulses, as DART's Dantzig solver does before it
        reaches the friction rows), and each foot's friction is then bounded by ``friction``
        times that normal impulse; the step proper starts from those normal impulses (DART's
        solver reaches the friction rows with them) and the previous step's friction."""
        ctx, held, fixed, algebra, problem = kernels.front(rot, pos, q, v, impulse, targets)
        normals = None
        if self.friction_rule == "dart":
            zero = torch.zeros(NUM_LEGS, impulse.shape[1], dtype=impulse.dtype, device=impulse.device)
            normals = self._passes(kernels, ctx, held, fixed, algebra, problem, zero, frictionless=True)[2][2::3]
            warm = torch.stack([impulse[0::3], impulse[1::3], normals], 1).reshape(impulse.shape)
            problem = kernels.warm_start(ctx, problem, warm)
        v_b, v_q, impulse = self._passes(kernels, ctx, held, fixed, algebra, problem, normals)
        return (*kernels.integrate(rot, pos, q, v_b, v_q), impulse)

    def _passes(self, kernels, ctx, held, fixed, algebra, problem, normals, frictionless: bool = False):
        """The active-set passes from the first pass's set-up (``front``): base (6, B) and
        joint (6, 3, B) velocities and contact impulses (18, B). Friction is bounded by
        ``friction`` times each foot's normal impulse in the solution (``normals`` None) or
        in ``normals`` (6, B); ``frictionless``: ``normals`` are zeros. The first pass (all
        joints held) runs on the whole batch; the later ones only on the controllers whose
        active set changed in the pass before: a controller's set-up (and so its trajectory)
        does not depend on the others."""
        impulse = self._sweeps(kernels, problem, normals, frictionless)
        v_b, v_q, held, fixed, changed = kernels.pass_finish(ctx, held, fixed, algebra, impulse,
                                                             self.passes == 1, True)
        rows = torch.nonzero(changed)[:, 0] if self.passes > 1 else changed[:0]   # in the batch
        local = rows                                                              # in the last pass's subset
        sub_ctx, sub_held, sub_fixed, sub_impulse, sub_normals = ctx, held, fixed, impulse, normals
        for attempt in range(1, self.passes):
            count = rows.numel()
            if count == 0:
                break
            last = attempt == self.passes - 1
            picked = kernels.pad_rows(local)
            sub_ctx, sub_held, sub_fixed, sub_impulse = kernels.gather(sub_ctx, sub_held, sub_fixed, sub_impulse,
                                                                       picked)
            sub_normals = None if normals is None else sub_normals[:, picked]
            algebra, problem = kernels.pass_setup(sub_ctx, sub_held, sub_fixed, sub_impulse)
            sub_impulse = self._sweeps(kernels, problem, sub_normals, frictionless)
            sub_vb, sub_vq, sub_held, sub_fixed, again = kernels.pass_finish(
                sub_ctx, sub_held, sub_fixed, algebra, sub_impulse, last, False)
            v_b = v_b.index_copy(-1, rows, sub_vb[..., :count])
            v_q = v_q.index_copy(-1, rows, sub_vq[..., :count])
            impulse = impulse.index_copy(1, rows, sub_impulse[:, :count])
            if not last:
                local = torch.nonzero(again[:count])[:, 0]
                rows = rows[local]
        return v_b, v_q, impulse

    def _sweeps(self, kernels, problem: ContactProblem, normals=None, frictionless: bool = False) -> torch.Tensor:
        """``iterations`` Gauss-Seidel sweeps, friction within ``friction`` times the normal
        impulses ``normals`` (6, B) if given; the final contact impulses (18, B).
        ``frictionless`` (``normals`` zeros): after the first sweep has set every friction
        impulse to zero, the sweeps of the normal rows alone give the same impulses."""
        vel, impulse = problem.vel, problem.impulse
        bounds = None if normals is None else [self.friction * normals[foot] for foot in range(NUM_LEGS)]
        for sweep in range(self.iterations):
            vel, impulse = kernels.sweep(problem.delassus_t, vel, impulse, problem.goal, problem.inv_diag, bounds,
                                         frictionless and sweep > 0)
        if self.pivots and normals is not None:
            impulse = self._pivot(problem, impulse, normals, frictionless)
        return impulse

    def _pivot(self, problem: ContactProblem, impulse, normals, frictionless: bool) -> torch.Tensor:
        """The contact problem solved exactly from the sweeps' ``impulse`` (18, B), friction
        within ``friction`` times ``normals`` (6, B) (``pivoting.solve_box_lcp``);
        ``frictionless``: on the normal rows alone, the friction rows at zero."""
        if frictionless:
            rows = slice(2, None, 3)
            off = problem.inv_diag[rows] <= 0
            normal, solves = solve_box_lcp(problem.delassus_t[rows, rows], problem.free_vel[rows], problem.goal[rows],
                                           torch.zeros_like(normals), torch.full_like(normals, float("inf")), off,
                                           impulse[rows], self.pivots)
            self._count_pivoting(solves, off)
            zero = torch.zeros_like(normal)
            return torch.stack([zero, zero, normal], 1).reshape(impulse.shape)
        bound = (self.friction * normals)[:, None].expand(NUM_LEGS, 2, normals.shape[1])
        infinite = torch.full_like(normals, float("inf"))[:, None]
        hi = torch.cat([bound, infinite], 1).reshape(impulse.shape)
        lo = torch.cat([-bound, torch.zeros_like(infinite)], 1).reshape(impulse.shape)
        fixed = (problem.inv_diag <= 0) | (lo >= hi)
        impulse, solves = solve_box_lcp(problem.delassus_t, problem.free_vel, problem.goal, lo, hi, fixed, impulse,
                                        self.pivots)
        self._count_pivoting(solves, fixed)
        return impulse

    def _count_pivoting(self, solves, fixed) -> None:
        """Adds the problems with a row to solve (``fixed`` (n, B) not all set) to
        ``pivoting_counts``."""
        live = ~fixed.all(0)
        added = torch.stack([live.sum(), (live & (solves == 1)).sum(), (live & (solves == 0)).sum()]).tolist()
        for key, count in zip(("problems", "first_solve", "not_solved"), added):   # one device sync
            self.pivoting_counts[key] += count


class NumpyTorchSimulator:
    """``TorchHexapodSimulator(**options)`` behind numpy arrays: what a pool worker holds."""

    def __init__(self, **options):
        self.simulator = TorchHexapodSimulator(**options)

    def run(self, params: np.ndarray) -> np.ndarray:
        return self.simulator.run(torch.from_numpy(params)).numpy()


class TorchPool(SimulatorPool):
    """``TorchHexapodSimulator(**options)`` in ``workers`` single-threaded CPU processes,
    each simulating one contiguous part of every batch (see ``pool.py`` for why this beats
    intra-op threads on a CPU). ``run`` takes and returns numpy arrays in the input's float
    dtype; a controller's pose does not depend on the other controllers of its part. With
    ``compile=True`` every worker compiles (or loads inductor's cache) on its first batch.
    """

    def __init__(self, workers: int | None = None, **options):
        self._config = TorchHexapodSimulator(**options).config()  # bad options fail here, not in a worker
        super().__init__(NumpyTorchSimulator, workers, dtype=None, **options)

    def config(self) -> dict:
        return {**self._config, "workers": self.workers}
