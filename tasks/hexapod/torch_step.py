"""The hexapod's time step in batched torch: DART's time stepping, re-implemented.

The robot is the 24-DoF floating-base tree of ``model.py``. Each step, for a whole batch of
controllers at once (no Python loop over controllers), ``HexapodStep`` does what DART's
``World::step`` does with the reference set-up:

1. servo commands ``clip((q* - q) / (pi dt), -vmax, vmax)`` from the controller's targets;
2. mass matrix M (24 x 24) and velocity-product + gravity forces of the tree (checked
   against DART's ``getMassMatrix``/``getCoriolisAndGravityForces`` in the tests), and the
   unconstrained velocity ``v' = v + dt M^-1 (g - C v)``;
3. constraints: one row per joint as DART's JointConstraint builds it (a servo row,
   velocity = command with impulse within +-effort dt; or, when ``v'`` is beyond the
   velocity limit, a one-sided velocity-limit row that replaces the servo for the step),
   and the foot spheres against the floor plane z = 0 (a contact while a sphere penetrates,
   at its deepest point; inelastic, DART's penetration correction
   ``min(0.01 depth / dt, 1e-3)``, friction as a box on the world x and y axes);
4. ``r += v dt``, ``R <- exp(w dt) R``, ``q += qd dt`` (DART's FreeJoint uses world-frame
   base velocities).

The boxed LCP of step 3 is solved by an active set on the joint rows (joints first held at
their target velocity; those whose impulse leaves its bounds are released with the bound
impulse and re-held if their velocity then passes the target) around a projected
Gauss-Seidel solve of the contacts on the Delassus operator of the robot with the held
joints, finished under DART's friction rule by an exact solve (``pivoting.py``) in the
default contact model (``contact.py``). ``TorchHexapodSimulator`` (``torch_sim.py``) drives
the step: the sweeps, the passes and the exact solve, over the control schedule.

Every tensor inside the step is batch-last, ``(legs, 3, 3, B)``: each op streams contiguous
batch rows, and inductor's C++ loops vectorise over the batch (``torch_compiled.py``).
Small matrix products and the 3 x 3 / 6 x 6 inverses are elementwise code: no BLAS or
LAPACK call per tiny matrix.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import torch

from tasks.hexapod.controller import servo_velocity
from tasks.hexapod.joint_rows import joint_rows, project_released, update_active_set
from tasks.hexapod.model import NUM_LEGS

if TYPE_CHECKING:  # the simulator drives the step; the step reads its settings
    from tasks.hexapod.torch_sim import TorchHexapodSimulator

GRAVITY = 9.81
NDOF = 24
FRICTION_RULES = ("coulomb", "dart")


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


def pad_batch(padded: int, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Batch-first ``tensors`` padded to ``padded`` rows by repeating their last row (the
    compiled kernels' batch sizes; unchanged when already that long)."""
    return tuple(x if x.shape[0] == padded else torch.cat([x, x[-1:].expand(padded - x.shape[0], *x.shape[1:])])
                 for x in tensors)


def batch_last(x: torch.Tensor) -> torch.Tensor:
    """``(B, ...)`` -> contiguous ``(..., B)``."""
    return x.permute(*range(1, x.dim()), 0).contiguous()


def batch_first(x: torch.Tensor) -> torch.Tensor:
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
        mass[:, :6, :6] = batch_first(self.m_bb)
        for leg in range(NUM_LEGS):
            cols = slice(6 + 3 * leg, 9 + 3 * leg)
            coupling = batch_first(self.m_bq[leg])
            mass[:, :6, cols] = coupling
            mass[:, cols, :6] = coupling.transpose(1, 2)
            mass[:, cols, cols] = batch_first(self.m_qq[leg])
        return mass

    def forces(self) -> torch.Tensor:
        """``g - C v`` assembled, ``(B, 24)``."""
        return torch.cat([self.g_b, self.g_q.reshape(18, -1)], 0).t()

    def contact_jacobian(self) -> torch.Tensor:
        """``(B, 6, 3, 24)``."""
        batch = self.m_bb.shape[-1]
        jac = self.m_bb.new_zeros(batch, NUM_LEGS, 3, NDOF)
        jac[..., :6] = batch_first(self.jc_base)
        for leg in range(NUM_LEGS):
            jac[:, leg, :, 6 + 3 * leg:9 + 3 * leg] = batch_first(self.jc_leg[leg])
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
