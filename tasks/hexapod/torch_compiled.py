"""``TorchHexapodSimulator(compile=True)``: the same time step, batch-last, through torch.compile.

The eager step (``torch_sim.py``) is written batch-first, ``(B, legs, 3, 3)``: fine for eager
PyTorch, where each op is one kernel over the batch, but inductor's C++ code for it
vectorises along the innermost dimension, of size 3 (masked 3-lane vectors, mostly scalar
code). Here every tensor is batch-last, ``(legs, 3, 3, B)``, so that each of inductor's loops
runs over the batch with contiguous, 16-wide (AVX-512) or 8-wide (AVX2) vectors; small
matrix products and 3 x 3 / 6 x 6 inverses are written as elementwise code (no BLAS or
LAPACK call per tiny matrix); a Gauss-Seidel sweep is written row by row on ``(B,)``
vectors so that it fuses into one loop.

The step is split into small functions compiled once each and called many times (``front``:
dynamics, unconstrained step, constraint rows and the first active-set pass's set-up;
``sweep``: one Gauss-Seidel sweep; ``setup``/``finish``: an active-set pass; ``integrate``),
with the batch dimension symbolic: one compilation serves every batch size (batches are
padded to a multiple of 16, at least 32, so that the batch never equals one of the model's
sizes nor meets dynamo's 0/1 specialisation). Inductor's on-disk caches (under
``TORCHINDUCTOR_CACHE_DIR``, default ``/tmp/torchinductor_$USER``) serve later processes.

The numerics are the eager step's up to the order of floating-point operations (final poses
agree to ~1e-4 m in float32 over 3 s, see tests/test_hexapod_sim.py).
"""

from __future__ import annotations

import torch

from tasks.hexapod.controller import servo_velocity
from tasks.hexapod.joint_rows import joint_rows, project_released, update_active_set
from tasks.hexapod.model import NUM_LEGS

GRAVITY = 9.81


# ---- batch-last algebra: (..., n, m, B) matrices, (..., n, B) vectors --------------------------

def _mv(a, x):
    """``(..., n, m, B) x (..., m, B) -> (..., n, B)``."""
    return (a * x.unsqueeze(-3)).sum(-2)


def _mm(a, b):
    """``(..., n, k, B) x (..., k, m, B) -> (..., n, m, B)``."""
    return (a.unsqueeze(-2) * b.unsqueeze(-4)).sum(-3)


def _tr(a):
    return a.transpose(-2, -3)


def _cross(a, b):
    return torch.linalg.cross(a, b, dim=-2)


def _skew(v):
    """``(..., 3, B)`` -> ``(..., 3, 3, B)``."""
    x, y, z = v.unbind(-2)
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -z, y], -2), torch.stack([z, o, -x], -2),
                        torch.stack([-y, x, o], -2)], -3)


def _inv3(a):
    """``(..., 3, 3, B)`` inverses by cofactors."""
    a00, a01, a02 = a[..., 0, 0, :], a[..., 0, 1, :], a[..., 0, 2, :]
    a10, a11, a12 = a[..., 1, 0, :], a[..., 1, 1, :], a[..., 1, 2, :]
    a20, a21, a22 = a[..., 2, 0, :], a[..., 2, 1, :], a[..., 2, 2, :]
    c00, c01, c02 = a11 * a22 - a12 * a21, a12 * a20 - a10 * a22, a10 * a21 - a11 * a20
    c10, c11, c12 = a02 * a21 - a01 * a22, a00 * a22 - a02 * a20, a01 * a20 - a00 * a21
    c20, c21, c22 = a01 * a12 - a02 * a11, a02 * a10 - a00 * a12, a00 * a11 - a01 * a10
    inv_det = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    return torch.stack([torch.stack([c00, c10, c20], -2), torch.stack([c01, c11, c21], -2),
                        torch.stack([c02, c12, c22], -2)], -3) * inv_det[..., None, None, :]


def _inv6(a):
    """``(..., 6, 6, B)`` symmetric positive definite inverses by 3 x 3 blocks."""
    p, b, d = a[..., :3, :3, :], a[..., :3, 3:, :], a[..., 3:, 3:, :]
    d_inv = _inv3(d)
    bd = _mm(b, d_inv)                                   # B D^-1
    s_inv = _inv3(p - _mm(bd, _tr(b)))                   # (A - B D^-1 B^T)^-1
    x = -_mm(s_inv, bd)
    lower = d_inv - _mm(_tr(bd), x)
    return torch.cat([torch.cat([s_inv, x], -2), torch.cat([_tr(x), lower], -2)], -3)


def _rodrigues(w):
    """``(3, B)`` rotation vectors -> ``(3, 3, B)`` rotation matrices."""
    theta = torch.linalg.vector_norm(w, dim=0)[None, None]
    k = _skew(w)
    small = theta < 1e-8
    t = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1.0 - theta ** 2 / 6, torch.sin(t) / t)
    b = torch.where(small, 0.5 - theta ** 2 / 24, (1.0 - torch.cos(t)) / t ** 2)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)[..., None]
    return eye + a * k + b * _mm(k, k)


class BatchLastStep:
    """The kernels of one step, batch-last; ``sim`` is the ``TorchHexapodSimulator`` whose
    model and options they use. ``ctx`` (the pass context) holds the dynamics blocks
    ``m_bb (6, 6, B)``, ``m_bq (6 legs, 6, 3, B)``, ``m_qq (6, 3, 3, B)``, ``jc_base (6, 3, 6,
    B)``, ``jc_leg (6, 3, 3, B)``, the momenta ``p_b (6, B)``, ``p_q (6, 3, B)``, the joint rows'
    ``target, lo, hi (6, 3, B)`` and the contacts' ``active, target_n (6, B)``."""

    def __init__(self, sim):
        self.sim = sim

    def consts(self, dtype, dev):
        c = self.sim._consts(dtype, dev)
        return c

    # ---- dynamics -------------------------------------------------------------------------

    def dynamics(self, rot, pos, q, v):
        """rot (3, 3, B), pos (3, B), q (18, B), v (24, B) -> m_bb, m_bq, m_qq, g_b (6, B),
        g_q (6, 3, B), jc_base, jc_leg, foot heights (6, B)."""
        sim = self.sim
        c = self.consts(q.dtype, q.device)
        m = sim.model
        batch, dtype, dev = q.shape[-1], q.dtype, q.device
        eye = torch.eye(3, dtype=dtype, device=dev)
        ql = q.reshape(NUM_LEGS, 3, batch)
        qd = v[6:].reshape(NUM_LEGS, 3, batch)
        w0, v0 = v[:3], v[3:6]
        yaw = ql[:, 0] + c["hip_yaw"][:, None]
        cy, sy = torch.cos(yaw), torch.sin(yaw)
        zeros, ones = torch.zeros_like(cy), torch.ones_like(cy)

        def leg_rot(cp, sp):  # Rz(yaw) Ry(p), (6, 3, 3, B)
            return torch.stack([torch.stack([cy * cp, -sy, cy * sp], -2),
                                torch.stack([sy * cp, cy, sy * sp], -2),
                                torch.stack([-sp, zeros, cp], -2)], -3)

        p2, p3 = ql[:, 1], ql[:, 1] - ql[:, 2]
        rl = torch.stack([leg_rot(ones, zeros), leg_rot(torch.cos(p2), torch.sin(p2)),
                          leg_rot(torch.cos(p3), torch.sin(p3))], 1)       # (6, 3 links, 3, 3, B)
        rl = _mm(rot[None, None], rl)                                        # world
        hip = torch.cat([c["hip_xy"][..., None].expand(NUM_LEGS, 2, batch), zeros[:, None]], 1)
        o1 = pos[None] + _mv(rot[None], hip)                                  # (6, 3, B)
        o2 = o1 + m.hip_length * rl[:, 0, :, 0]
        o3 = o2 + m.femur_length * rl[:, 1, :, 0]
        origins = torch.stack([o1, o2, o3], 1)                               # (6, 3 joints, 3, B)
        zaxis = rot[None, :, 2].expand(NUM_LEGS, 3, batch)
        axes = torch.stack([zaxis, rl[:, 0, :, 1], -rl[:, 0, :, 1]], 1)      # (6, 3 joints, 3, B)
        coms = origins + _mv(rl, c["coms"][..., None])                        # (6, 3 links, 3, B)
        fx, _, fz = m.foot_offset
        feet = o3 + fx * rl[:, 2, :, 0] + fz * rl[:, 2, :, 2]                 # (6, 3, B)
        bottom = torch.cat([feet[:, :2], feet[:, 2:] - m.foot_radius], 1)
        inert = _mm(_mm(rl, c["inertias"][..., None]), _tr(rl))              # (6, 3, 3, 3, B)
        masses = c["masses"]
        wj = axes * qd[:, :, None]
        w_prev, alpha_prev = w0[None].expand(NUM_LEGS, 3, batch), torch.zeros_like(o1)
        vo = v0[None] + _cross(w_prev, o1 - pos[None])
        ao = _cross(w_prev, vo - v0[None])
        link_w, link_alpha, link_a = [], [], []
        for n in range(3):
            w_n = w_prev + wj[:, n]
            alpha_n = alpha_prev + _cross(w_prev, wj[:, n])
            d = coms[:, n] - origins[:, n]
            v_c = vo + _cross(w_n, d)
            a_c = ao + _cross(alpha_n, d) + _cross(w_n, v_c - vo)
            link_w.append(w_n); link_alpha.append(alpha_n); link_a.append(a_c)
            if n < 2:
                d = origins[:, n + 1] - origins[:, n]
                vo_next = vo + _cross(w_n, d)
                ao = ao + _cross(alpha_n, d) + _cross(w_n, vo_next - vo)
                vo = vo_next
            w_prev, alpha_prev = w_n, alpha_n
        link_w, link_alpha, link_a = (torch.stack(x, 1) for x in (link_w, link_alpha, link_a))
        lower = torch.tensor([[1.0, 0, 0], [1, 1, 0], [1, 1, 1]], dtype=dtype, device=dev)[:, :, None, None]
        lever = coms[:, :, None] - origins[:, None]                          # (6, i, j, 3, B)
        ax = axes[:, None].expand_as(lever)
        wv = ax * lower
        vv = _cross(ax, lever) * lower
        iw = _mv(inert[:, :, None], wv)                                      # I_i a_j (6, i, j, 3, B)
        mi = masses[:, :, None, None, None]
        m_qq = (_mm(wv, _tr(iw)) + mi * _mm(vv, _tr(vv))).sum(1)             # (6, 3, 3, B)
        dc = coms - pos[None, None]                                          # (6, i, 3, B)
        mom_lin = (mi * vv).sum(1)                                           # (6, j, 3, B)
        mom_ang = (iw + mi * _cross(dc[:, :, None].expand_as(vv), vv)).sum(1)
        m_bq = _tr(torch.cat([mom_ang, mom_lin], -2))                        # (6 legs, 6, 3, B)
        mass_l = masses[..., None, None]                                     # (6, 3, 1, 1)
        d2 = (dc * dc).sum(-2)[:, :, None, None]                             # (6, 3, 1, 1, B)
        outer = dc[:, :, :, None] * dc[:, :, None]                           # (6, 3, 3, 3, B)
        rot_in = (inert + mass_l[..., None] * (d2 * eye[..., None] - outer)).sum((0, 1))   # (3, 3, B)
        first = (mass_l * dc).sum((0, 1))                                    # (3, B)
        force_w = -(_mv(inert, link_alpha) + _cross(link_w, _mv(inert, link_w)))
        gvec = torch.tensor([0.0, 0.0, -GRAVITY], dtype=dtype, device=dev)[:, None]
        force_v = mass_l * (gvec - link_a)
        g_q = ((wv * force_w[:, :, None]).sum(-2) + (vv * force_v[:, :, None]).sum(-2)).sum(1)   # (6, 3, B)
        ang = (force_w + _cross(dc, force_v)).sum((0, 1))
        lin = force_v.sum((0, 1))
        i_t = _mm(_mm(rot, c["trunk_inertia"][..., None]), _tr(rot))
        mt = m.trunk.mass
        s_first = _skew(first)
        lin_block = ((c["leg_mass"] + mt) * eye)[..., None].expand(3, 3, batch)
        m_bb = torch.cat([torch.cat([rot_in + i_t, s_first], -2), torch.cat([-s_first, lin_block], -2)], -3)
        g_b = torch.cat([ang - _cross(w0, _mv(i_t, w0)), lin + mt * gvec], 0)
        db = bottom - pos[None]
        jc_base = torch.cat([-_skew(db), eye[None, :, :, None].expand(NUM_LEGS, 3, 3, batch)], -2)  # (6, 3, 6, B)
        jc_leg = _tr(_cross(axes, bottom[:, None] - origins))               # (6, 3, 3, B)
        return m_bb, m_bq, m_qq, g_b, g_q, jc_base, jc_leg, feet[:, 2]

    @staticmethod
    def factor(m_bb, m_bq, m_qq, free):
        """Schur complement on the base (see ``TorchHexapodSimulator._factor``)."""
        fm = free.to(m_bb.dtype)
        m_bq = m_bq * fm[:, None]
        ff = fm[:, :, None] * fm[:, None]
        eye = torch.eye(3, dtype=m_bb.dtype, device=m_bb.device)[None, :, :, None]
        a = _inv3(m_qq * ff + eye * (1 - fm)[:, :, None])
        s_inv = _inv6(m_bb - _mm(_mm(m_bq, a), _tr(m_bq)).sum(0))
        return a * ff, m_bq, s_inv

    @staticmethod
    def solve_factored(factors, y_b, y_q):
        a, m_bq, s_inv = factors
        x_b = _mv(s_inv, y_b - _mv(_mm(m_bq, a), y_q).sum(0))
        x_q = _mv(a, y_q - _mv(_tr(m_bq), x_b[None]))
        return x_b, x_q

    # ---- the step's kernels ---------------------------------------------------------------

    def front(self, rot, pos, q, v, lam, targets):
        sim = self.sim
        m, dt = sim.model, sim.dt
        vmax, effort = m.velocity_limit, m.effort_limit
        batch = q.shape[-1]
        cmd = servo_velocity(targets, q, dt, vmax)
        m_bb, m_bq, m_qq, g_b, g_q, jc_base, jc_leg, height = self.dynamics(rot, pos, q, v)
        all_free = torch.ones(NUM_LEGS, 3, batch, dtype=torch.bool, device=q.device)
        acc_b, acc_q = self.solve_factored(self.factor(m_bb, m_bq, m_qq, all_free), g_b, g_q)
        v_free = v + dt * torch.cat([acc_b, acc_q.reshape(18, batch)], 0)
        qd_free = v_free[6:]
        target, lo, hi = joint_rows(qd_free, cmd, vmax, effort * dt, sim.velocity_limit_rows)
        depth = m.foot_radius - height
        target_n = torch.clamp(sim.erp * depth / dt, max=sim.max_erv)
        shape = (NUM_LEGS, 3, batch)
        target, lo, hi = target.reshape(shape), lo.reshape(shape), hi.reshape(shape)
        vb, vq = v_free[:6], v_free[6:].reshape(shape)
        p_b = _mv(m_bb, vb) + _mv(m_bq, vq).sum(0)
        p_q = _mv(_tr(m_bq), vb[None]) + _mv(m_qq, vq)
        ctx = (m_bb, m_bq, m_qq, jc_base, jc_leg, p_b, p_q, target, lo, hi, depth > 0, target_n)
        held = torch.ones(shape, dtype=torch.bool, device=q.device)
        fixed = torch.zeros(shape, dtype=q.dtype, device=q.device)
        lin, gs = self.setup(ctx, held, fixed, lam, first=True)
        return ctx, held, fixed, lin, gs

    def setup(self, ctx, held, fixed, lam, first=False):
        m_bb, m_bq, m_qq, g, h, p_b, p_q, target, lo, hi, active, target_n = ctx
        batch, dtype, dev = p_b.shape[-1], p_b.dtype, p_b.device
        free = ~held
        q_held = target * held.to(dtype)
        y_b = p_b - _mv(m_bq, q_held).sum(0)
        y_q = p_q + fixed - _mv(m_qq, q_held)
        if first:
            s_inv = _inv6(m_bb)
            x_b, x_q = _mv(s_inv, y_b), torch.zeros_like(y_q)
            kmat = g
            k18 = kmat.reshape(18, 6, batch)
            w = _mm(_mm(k18, s_inv), _tr(k18))
            lin = (x_b, x_q + q_held, kmat, s_inv)
        else:
            factors = self.factor(m_bb, m_bq, m_qq, free)
            a, m_bq_f, s_inv = factors
            x_b, x_q = self.solve_factored(factors, y_b, y_q)
            h_f = h * free.to(dtype)[:, None]
            ha = _mm(h_f, a)
            kmat = g - _mm(ha, _tr(m_bq_f))                                  # (6, 3, 6, B)
            k18 = kmat.reshape(18, 6, batch)
            local = _mm(ha, _tr(h_f))                                        # (6, 3, 3, B)
            eye = torch.eye(NUM_LEGS, dtype=dtype, device=dev)
            w = _mm(_mm(k18, s_inv), _tr(k18)) + (
                local[:, :, None] * eye[:, None, :, None, None]).reshape(18, 18, batch)
            lin = (x_b, x_q + q_held, kmat, s_inv, a, m_bq_f, h_f)
        u = (_mv(g, x_b[None]) + _mv(h, lin[1])).reshape(18, batch)
        # Gauss-Seidel problem v = u + W lam: W as (column, row, B).
        wt = w.transpose(0, 1).contiguous()
        on = active.repeat_interleave(3, 0).to(dtype)
        lam = lam * on
        vel = u + (wt * lam[:, None]).sum(0)
        inv_diag = on / (torch.diagonal(w, dim1=0, dim2=1).t() * (1 + 1e-5))
        z = torch.zeros_like(target_n)
        goal = torch.stack([z, z, target_n], 1).reshape(18, batch)
        return lin, (wt, vel, lam, goal, inv_diag)

    def finish(self, ctx, held, fixed, lin, lam, last, first=False):
        m_bb, m_bq, m_qq, g, h, p_b, p_q, target, lo, hi, active, target_n = ctx
        batch = p_b.shape[-1]
        free = ~held
        x_b, vel_q, kmat, s_inv = lin[:4]
        lam_f = lam.reshape(NUM_LEGS, 3, batch)
        d_b = _mv(s_inv, _mv(_tr(kmat), lam_f).sum(0))
        if first:
            d_q = torch.zeros_like(vel_q)
        else:
            a, m_bq_f, h_f = lin[4:]
            d_q = _mv(a, _mv(_tr(h_f), lam_f) - _mv(_tr(m_bq_f), d_b[None]))
        v_b, v_q = x_b + d_b, vel_q + d_q
        if last:
            v_q = project_released(v_q, free, fixed, target, hi, lo)
            return v_b, v_q, held, fixed, torch.zeros(batch, dtype=torch.bool, device=p_b.device)
        lam_joint = _mv(_tr(m_bq), v_b[None]) + _mv(m_qq, v_q) - p_q - _mv(_tr(h), lam_f)
        held, fixed, changed = update_active_set(held, free, fixed, lam_joint, v_q, target, hi, lo)
        return v_b, v_q, held, fixed, changed.any(0).any(0)

    def sweep(self, wt, v, lam, goal, inv_diag):
        """One projected Gauss-Seidel sweep (``TorchHexapodSimulator._gs_sweep``) without
        in-place updates: the velocities ``v`` stay one (18, B) tensor, the impulses a list
        of (B,) rows."""
        mu = self.sim.friction
        lam = list(lam.unbind(0))
        for foot in range(NUM_LEGS):
            n = 3 * foot + 2
            new = torch.clamp(lam[n] - (v[n] - goal[n]) * inv_diag[n], min=0.0)
            v = v + wt[n] * (new - lam[n])
            lam[n] = new
            bound = mu * new
            for r in (n - 2, n - 1):
                new = torch.minimum(torch.maximum(lam[r] - v[r] * inv_diag[r], -bound), bound)
                v = v + wt[r] * (new - lam[r])
                lam[r] = new
        return v, torch.stack(lam)

    @staticmethod
    def gather(ctx, held, fixed, lam, rows):
        """The controllers ``rows`` (batch-last) of a pass's context and state."""
        return tuple(x[..., rows] for x in ctx), held[..., rows], fixed[..., rows], lam[:, rows]

    def integrate(self, rot, pos, q, v_b, v_q):
        dt = self.sim.dt
        v = torch.cat([v_b, v_q.reshape(18, v_b.shape[-1])], 0)
        pos = pos + v[3:6] * dt
        rot = _mm(_rodrigues(v[:3] * dt), rot)
        q = q + dt * v[6:]
        return rot, pos, q, v


class CompiledKernels:
    """The kernels ``TorchHexapodSimulator._step`` calls, compiled; batch-last layout."""

    batch_last = True

    def __init__(self, sim):
        step = BatchLastStep(sim)

        def make(fn, always_mark=False):
            compiled = torch.compile(fn, fullgraph=True, dynamic=False)
            traced = set()

            def call(*args):
                # Mark the batch dimensions dynamic for the first call of each variant (the
                # one that is traced); later calls hit its guards whatever their batch.
                # (``gather`` has two batch sizes, which dynamo would tie together if a
                # call were traced where they happen to be equal: always marked.)
                key = tuple(a for a in args if isinstance(a, (bool, int, float)))
                if always_mark or key not in traced:
                    _mark_batch(args)
                    traced.add(key)
                return compiled(*args)
            return call
        self.front, self.finish = make(step.front), make(step.finish)
        self.setup, self.integrate = make(step.setup), make(step.integrate)
        self.sweep, self.gather = make(step.sweep), make(step.gather, always_mark=True)

    @staticmethod
    def padded(batch: int) -> int:
        return max(32, -(-batch // 16) * 16)

    def pad_rows(self, rows: torch.Tensor) -> torch.Tensor:
        n = rows.numel()
        extra = self.padded(n) - n
        return torch.cat([rows, rows[-1:].expand(extra)]) if extra else rows


def _mark_batch(args) -> None:
    """Marks every batch dimension dynamic: those of size >= 32 (padded batches are >= 32,
    the model's own sizes at most 24)."""
    for x in args:
        if isinstance(x, torch.Tensor):
            for dim, size in enumerate(x.shape):
                if size >= 32:
                    torch._dynamo.mark_dynamic(x, dim)
        elif isinstance(x, (tuple, list)):
            _mark_batch(x)
