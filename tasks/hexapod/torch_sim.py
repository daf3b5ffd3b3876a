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
joints. It does not reproduce DART's Dantzig pivoting (nor Bullet's cached multi-point
contacts), so individual trajectories drift apart; the friction coefficient is therefore
an effective one (default 0.6, calibrated against DART on random controllers other than
the cross-check's, see docs/hexapod.md) rather than DART's 1.0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tasks.hexapod.controller import check_params, control_schedule, joint_target_table, servo_velocity
from tasks.hexapod.model import NUM_LEGS, HexapodModel, inertia_matrix
from tasks.hexapod.joint_rows import joint_rows, project_released, update_active_set
from tasks.hexapod.pool import SimulatorPool

GRAVITY = 9.81
NDOF = 24
EFFECTIVE_FRICTION = 0.6
COMPILED_CHUNK = 1024


@dataclass
class Dynamics:
    """The tree's dynamics at one state, by blocks (base = 6 DoF, each leg = 3 joints):
    ``m_bb`` (B, 6, 6), ``m_bq`` (B, 6 legs, 6, 3), ``m_qq`` (B, 6, 3, 3) of the mass matrix;
    ``g_b`` (B, 6), ``g_q`` (B, 6, 3) of ``g - C v``; foot contact Jacobians ``jc_base``
    (B, 6, 3, 6) and ``jc_leg`` (B, 6, 3, 3) (rows world x, y, z); foot centre heights
    ``height`` (B, 6)."""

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
        batch = self.m_bb.shape[0]
        mass = torch.zeros(batch, NDOF, NDOF, dtype=self.m_bb.dtype, device=self.m_bb.device)
        mass[:, :6, :6] = self.m_bb
        for leg in range(NUM_LEGS):
            s = slice(6 + 3 * leg, 9 + 3 * leg)
            mass[:, :6, s] = self.m_bq[:, leg]
            mass[:, s, :6] = self.m_bq[:, leg].transpose(1, 2)
            mass[:, s, s] = self.m_qq[:, leg]
        return mass

    def forces(self) -> torch.Tensor:
        """``g - C v`` assembled, ``(B, 24)``."""
        return torch.cat([self.g_b, self.g_q.reshape(-1, 18)], 1)

    def contact_jacobian(self) -> torch.Tensor:
        """``(B, 6, 3, 24)``."""
        batch = self.m_bb.shape[0]
        jc = torch.zeros(batch, NUM_LEGS, 3, NDOF, dtype=self.m_bb.dtype, device=self.m_bb.device)
        jc[..., :6] = self.jc_base
        for leg in range(NUM_LEGS):
            jc[:, leg, :, 6 + 3 * leg:9 + 3 * leg] = self.jc_leg[:, leg]
        return jc


def _mv(a: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``(..., n, m) x (..., m) -> (..., n)`` as multiply-and-sum over the last axis (faster
    than a batched matmul for these tiny blocks on CPU)."""
    return (a * x[..., None, :]).sum(-1)


def _tr(a: torch.Tensor) -> torch.Tensor:
    return a.transpose(-1, -2)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` -> ``(..., 3, 3)`` cross-product matrices."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1),
                        torch.stack([-y, x, o], -1)], -2)


def _rodrigues(w: torch.Tensor) -> torch.Tensor:
    """``(B, 3)`` rotation vectors -> ``(B, 3, 3)`` rotation matrices."""
    theta = torch.linalg.vector_norm(w, dim=-1, keepdim=True)[..., None]
    k = _skew(w)
    small = theta < 1e-8
    t = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1.0 - theta ** 2 / 6, torch.sin(t) / t)
    b = torch.where(small, 0.5 - theta ** 2 / 24, (1.0 - torch.cos(t)) / t ** 2)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + a * k + b * (k @ k)


class TorchHexapodSimulator:
    """``run(params)``: ``(B, 36)`` controller parameters in [0, 1] -> ``(B, 7)`` final base
    pose ``(x, y, z, yaw, roll, pitch, 0)`` in the initial base frame (the columns of
    ``DartSimulator.run``), on the device of ``params`` and in its floating dtype.

    ``compute_dtype``: dtype used inside (default: the input's; float32 and float64 final
    poses agree to ~3e-5 m). ``iterations``:
    Gauss-Seidel sweeps over the contacts per active-set pass; ``passes``: active-set
    passes over the joint rows; ``chunk``: largest batch simulated at once.
    """

    def __init__(self, model: HexapodModel | None = None, dt: float = 0.02, duration: float = 3.0,
                 start_height: float = 0.15, friction: float = EFFECTIVE_FRICTION,
                 iterations: int = 6, passes: int = 4, erp: float = 0.01, max_erv: float = 1e-3,
                 chunk: int | None = None, compute_dtype: torch.dtype | None = None,
                 velocity_limit_rows: bool = True, compile: bool = False):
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
        m = self.model
        links = [m.leg_links(leg) for leg in range(NUM_LEGS)]
        self._masses = torch.tensor([[l.mass for l in ls] for ls in links], dtype=torch.float64)
        self._coms = torch.tensor([[l.com for l in ls] for ls in links], dtype=torch.float64)
        self._inertias = torch.tensor(np.array([[inertia_matrix(l) for l in ls] for ls in links]),
                                      dtype=torch.float64)
        self._trunk_inertia = torch.tensor(inertia_matrix(m.trunk), dtype=torch.float64)
        self._hip_xy = torch.tensor(m.hip_xy, dtype=torch.float64)
        self._hip_yaw = torch.tensor(m.hip_yaw, dtype=torch.float64)
        self._cache = {}
        self.compile = bool(compile)
        self._kernel_set = None

    def config(self) -> dict:
        return {"friction": self.friction, "iterations": self.iterations, "passes": self.passes,
                "erp": self.erp, "max_erv": self.max_erv, "velocity_limit_rows": self.velocity_limit_rows,
                "compute_dtype": str(self.compute_dtype).replace("torch.", "") if self.compute_dtype else None,
                "compile": self.compile}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_kernel_set"] = None          # compiled functions do not pickle; rebuilt on use
        return state

    @property
    def _kernels(self):
        if self._kernel_set is None:
            if self.compile:
                from tasks.hexapod.torch_compiled import CompiledKernels
                self._kernel_set = CompiledKernels(self)
            else:
                self._kernel_set = _EagerKernels(self)
        return self._kernel_set

    def _consts(self, dtype, dev):
        key = (dtype, dev)
        if key not in self._cache:
            self._cache[key] = {name: getattr(self, "_" + name).to(dev, dtype) for name in
                                ("masses", "coms", "inertias", "trunk_inertia", "hip_xy", "hip_yaw")}
            self._cache[key]["leg_mass"] = float(self._cache[key]["masses"].sum())
        return self._cache[key]

    # ---- dynamics ------------------------------------------------------------------------

    def dynamics(self, rot, pos, q, v):
        """``Dynamics`` of the tree at base pose (R (B, 3, 3), r (B, 3)), joints q (B, 18) and
        velocities v (B, 24), in the world frame."""
        c = self._consts(q.dtype, q.device)
        m = self.model
        batch, dtype, dev = q.shape[0], q.dtype, q.device
        cross = torch.linalg.cross
        eye = torch.eye(3, dtype=dtype, device=dev)
        ql = q.reshape(batch, NUM_LEGS, 3)
        qd = v[:, 6:].reshape(batch, NUM_LEGS, 3)
        w0, v0 = v[:, :3], v[:, 3:6]     # DART's FreeJoint: world-frame base velocities
        # Leg frames in the base frame, then in the world.
        yaw = ql[..., 0] + c["hip_yaw"]
        cy, sy = torch.cos(yaw), torch.sin(yaw)
        zeros, ones = torch.zeros_like(cy), torch.ones_like(cy)

        def leg_rot(cp, sp):  # Rz(yaw) Ry(p)
            return torch.stack([torch.stack([cy * cp, -sy, cy * sp], -1),
                                torch.stack([sy * cp, cy, sy * sp], -1),
                                torch.stack([-sp, zeros, cp], -1)], -2)

        p2, p3 = ql[..., 1], ql[..., 1] - ql[..., 2]
        rl = torch.stack([leg_rot(ones, zeros), leg_rot(torch.cos(p2), torch.sin(p2)),
                          leg_rot(torch.cos(p3), torch.sin(p3))], 2)     # (B, 6, 3, 3, 3) base
        rl = rot[:, None, None] @ rl                                      # world
        hip = torch.cat([c["hip_xy"].expand(batch, NUM_LEGS, 2), zeros[..., None]], -1)
        o1 = pos[:, None] + _mv(rot[:, None], hip)
        o2 = o1 + m.hip_length * rl[:, :, 0, :, 0]
        o3 = o2 + m.femur_length * rl[:, :, 1, :, 0]
        origins = torch.stack([o1, o2, o3], 2)                            # (B, 6, 3, 3)
        zaxis = rot[:, None, :, 2].expand(batch, NUM_LEGS, 3)
        axes = torch.stack([zaxis, rl[:, :, 0, :, 1], -rl[:, :, 0, :, 1]], 2)   # (B, 6, 3 joints, 3)
        coms = origins + _mv(rl, c["coms"][None])                         # (B, 6, 3 links, 3)
        fx, _, fz = m.foot_offset
        feet = o3 + fx * rl[:, :, 2, :, 0] + fz * rl[:, :, 2, :, 2]
        bottom = feet.clone()
        bottom[..., 2] -= m.foot_radius
        inert = rl @ c["inertias"][None] @ _tr(rl)                       # world, about CoMs
        masses = c["masses"]
        # Velocities and velocity-product accelerations down each leg.
        wj = axes * qd[..., None]                                          # (B, 6, 3, 3)
        w_prev, alpha_prev = w0[:, None].expand(batch, NUM_LEGS, 3), torch.zeros_like(o1)
        vo = v0[:, None] + cross(w_prev, o1 - pos[:, None])
        ao = cross(w_prev, vo - v0[:, None])
        link_w, link_alpha, link_v, link_a = [], [], [], []
        for n in range(3):
            w_n = w_prev + wj[:, :, n]
            alpha_n = alpha_prev + cross(w_prev, wj[:, :, n])
            d = coms[:, :, n] - origins[:, :, n]
            v_c = vo + cross(w_n, d)
            a_c = ao + cross(alpha_n, d) + cross(w_n, v_c - vo)
            link_w.append(w_n); link_alpha.append(alpha_n); link_v.append(v_c); link_a.append(a_c)
            if n < 2:   # next joint origin, a point of this link
                d = origins[:, :, n + 1] - origins[:, :, n]
                vo_next = vo + cross(w_n, d)
                ao = ao + cross(alpha_n, d) + cross(w_n, vo_next - vo)
                vo = vo_next
            w_prev, alpha_prev = w_n, alpha_n
        link_w, link_alpha, link_a = (torch.stack(x, 2) for x in (link_w, link_alpha, link_a))
        # Mass-matrix blocks from the link motions each joint causes (no 24-column Jacobians):
        # joint j moves link i >= j with angular velocity a_j and CoM velocity a_j x (p_i - o_j).
        lower = torch.tensor([[1.0, 0, 0], [1, 1, 0], [1, 1, 1]], dtype=dtype, device=dev)  # (i, j): j <= i
        lever = coms[:, :, :, None] - origins[:, :, None]                    # (B, 6, i, j, 3)
        ax = axes[:, :, None].expand_as(lever)
        wv = ax * lower[..., None]                                           # angular, per (i, j)
        vv = cross(ax, lever) * lower[..., None]                             # linear, per (i, j)
        iw = _tr(inert @ _tr(wv))                                            # I_i a_j, (B, 6, i, j, 3)
        mi = masses[None, :, :, None, None]
        m_qq = (wv @ _tr(iw) + mi * (vv @ _tr(vv))).sum(2)                   # (B, 6, 3, 3)
        dc = coms - pos[:, None, None]                                       # (B, 6, i, 3)
        mom_lin = (mi * vv).sum(2)                                           # (B, 6, j, 3)
        mom_ang = (iw + mi * cross(dc[:, :, :, None].expand_as(vv), vv)).sum(2)
        m_bq = torch.cat([mom_ang, mom_lin], -1).transpose(-1, -2)           # (B, 6 legs, 6, 3)
        # Composite inertia of the legs about the base origin.
        mass_l = masses[None, ..., None]
        d2 = (dc * dc).sum(-1)[..., None, None]
        rot_in = (inert + mass_l[..., None] * (d2 * eye - dc[..., :, None] * dc[..., None, :])).sum((1, 2))
        first = (mass_l * dc).sum((1, 2))                                    # sum m_i d_i
        leg_mass = c["leg_mass"]
        m_bb = torch.zeros(batch, 6, 6, dtype=dtype, device=dev)
        m_bb[:, :3, :3] = rot_in
        m_bb[:, :3, 3:] = _skew(first)
        m_bb[:, 3:, :3] = -_skew(first)
        m_bb[:, 3:, 3:] = leg_mass * eye
        # g - C v: per link, torque -(I alpha + w x I w) and force m (g - a).
        force_w = -(_mv(inert, link_alpha) + cross(link_w, _mv(inert, link_w)))
        gvec = torch.tensor([0.0, 0.0, -GRAVITY], dtype=dtype, device=dev)
        force_v = masses[None, ..., None] * (gvec - link_a)
        g_q = ((wv * force_w[:, :, :, None]).sum(-1) + (vv * force_v[:, :, :, None]).sum(-1)).sum(2)
        g_b = torch.cat([(force_w + cross(dc, force_v)).sum((1, 2)), force_v.sum((1, 2))], -1)
        # Trunk (CoM at the base origin).
        i_t = rot @ c["trunk_inertia"][None] @ _tr(rot)
        mt = m.trunk.mass
        m_bb[:, :3, :3] += i_t
        m_bb[:, 3:6, 3:6] += mt * eye
        g_b[:, :3] -= cross(w0, _mv(i_t, w0))
        g_b[:, 3:6] += mt * gvec
        # Contact Jacobians at the sphere bottoms (attached to the tibia): base and leg parts.
        db = bottom - pos[:, None]
        jc_base = torch.cat([-_skew(db), eye.expand(batch, NUM_LEGS, 3, 3)], -1)  # (B,6,3,6)
        jc_leg = cross(axes, bottom[:, :, None] - origins).transpose(-1, -2)   # (B,6,3,3)
        return Dynamics(m_bb, m_bq, m_qq, g_b, g_q, jc_base, jc_leg, feet[..., 2])

    # ---- simulation ---------------------------------------------------------------------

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
        """``(B, 100, 18)`` joint target table -> ``(B, 7)`` final pose and the final state;
        ``state``/``start``/``steps`` run part of the schedule from a given state."""
        batch, dtype, dev = table.shape[0], table.dtype, table.device
        rot, pos, q, v = state if state is not None else self.initial_state(batch, dtype, dev)
        padded = self._kernels.padded(batch)
        if padded != batch:   # compiled kernels: batch padded (repeating the last controller)
            pad = lambda x: torch.cat([x, x[-1:].expand(padded - batch, *x.shape[1:])])  # noqa: E731
            table, rot, pos, q, v = (pad(x) for x in (table, rot, pos, q, v))
        lam = torch.zeros(18, padded, dtype=dtype, device=dev)
        end = len(self.schedule) if steps is None else start + steps
        self._consts(dtype, dev)
        if self._kernels.batch_last:
            # (samples, 18, B) targets; state (3, 3, B), (3, B), (18, B), (24, B)
            targets = table.permute(1, 2, 0).contiguous()
            rot, pos, q, v = rot.permute(1, 2, 0).contiguous(), pos.t().contiguous(), q.t().contiguous(), v.t().contiguous()
        else:
            targets = table.transpose(0, 1).contiguous()        # (samples, B, 18)
        for k in range(start, end):
            rot, pos, q, v, lam = self._step(rot, pos, q, v, lam, targets[self.schedule[k]])
        if self._kernels.batch_last:
            rot, pos, q, v = rot.permute(2, 0, 1), pos.t(), q.t(), v.t()
        rot, pos, q, v = rot[:batch], pos[:batch], q[:batch], v[:batch]
        yaw = torch.atan2(-rot[:, 0, 1], rot[:, 0, 0])
        roll = torch.atan2(-rot[:, 1, 2], rot[:, 2, 2])
        pitch = torch.asin(torch.clamp(rot[:, 0, 2], -1.0, 1.0))
        pose = torch.stack([pos[:, 0], pos[:, 1], pos[:, 2], yaw, roll, pitch, torch.zeros_like(yaw)], 1)
        return pose, (rot, pos, q, v)

    def _step(self, rot, pos, q, v, lam, targets):
        """One DART step for the batch: state (R, r, q, v), contact impulses ``lam``
        (18, B) of the previous step (warm start) and joint targets ``(B, 18)``.

        The step is a short sequence of kernels (``front``, Gauss-Seidel ``sweep`` x
        iterations, ``finish``; later active-set passes ``setup``/``sweep``/``finish`` on the
        controllers that need them; ``integrate``), plain methods here or their compiled
        versions with ``compile=True``. The first pass (all joints held) runs on the whole
        batch; the later ones only on the controllers whose active set changed."""
        k = self._kernels
        bdim = -1 if k.batch_last else 0
        ctx, held, fixed, lin, gs = k.front(rot, pos, q, v, lam, targets)
        lam = self._sweeps(gs)
        v_b, v_q, held, fixed, changed = k.finish(ctx, held, fixed, lin, lam, self.passes == 1, True)
        # Later passes only on the controllers whose active set changed in the previous pass:
        # a controller's set-up (and so its trajectory) does not depend on the others in the
        # batch.
        rows = torch.nonzero(changed)[:, 0] if self.passes > 1 else changed[:0]
        s_ctx, s_held, s_fixed, s_lam = ctx, held, fixed, lam
        local = rows
        for attempt in range(1, self.passes):
            n = rows.numel()
            if n == 0:
                break
            last = attempt == self.passes - 1
            s_ctx, s_held, s_fixed, s_lam = k.gather(s_ctx, s_held, s_fixed, s_lam, k.pad_rows(local))
            lin, gs = k.setup(s_ctx, s_held, s_fixed, s_lam)
            s_lam = self._sweeps(gs)
            s_vb, s_vq, s_held, s_fixed, again = k.finish(s_ctx, s_held, s_fixed, lin, s_lam, last, False)
            v_b = v_b.index_copy(bdim, rows, s_vb.narrow(bdim, 0, n))
            v_q = v_q.index_copy(bdim, rows, s_vq.narrow(bdim, 0, n))
            lam = lam.index_copy(1, rows, s_lam[:, :n])
            if not last:
                local = torch.nonzero(again[:n])[:, 0]
                rows = rows[local]
        rot, pos, q, v = k.integrate(rot, pos, q, v_b, v_q)
        return rot, pos, q, v, lam

    def _sweeps(self, gs):
        wt, v, lam, goal, inv_diag = gs
        for _ in range(self.iterations):
            v, lam = self._kernels.sweep(wt, v, lam, goal, inv_diag)
        return lam

    def _front(self, rot, pos, q, v, lam, targets):
        """Dynamics, unconstrained step, constraint rows and the first active-set pass's set-up.
        Returns the pass context ``ctx`` (the ``Dynamics`` fields, the momentum ``p_b``,
        ``p_q`` of the unconstrained velocity, joint row targets/bounds, contact flags and
        targets), the first pass's held/fixed joints, and its set-up (``_pass_setup``)."""
        m, dt = self.model, self.dt
        vmax, effort = m.velocity_limit, m.effort_limit
        batch = q.shape[0]
        cmd = servo_velocity(targets, q, dt, vmax)
        dyn = self.dynamics(rot, pos, q, v)
        # Unconstrained step v' = v + dt M^-1 (g - C v).
        all_free = torch.ones(batch, NUM_LEGS, 3, dtype=torch.bool, device=q.device)
        acc_b, acc_q = self._solve_factored(self._factor(dyn, all_free), dyn.g_b, dyn.g_q)
        v_free = v + dt * torch.cat([acc_b, acc_q.reshape(batch, 18)], 1)
        qd_free = v_free[:, 6:]
        target, lo, hi = joint_rows(qd_free, cmd, vmax, effort * dt, self.velocity_limit_rows)
        depth = m.foot_radius - dyn.height
        target_n = torch.clamp(self.erp * depth / dt, max=self.max_erv)
        target = target.reshape(batch, NUM_LEGS, 3)
        lo, hi = lo.reshape(batch, NUM_LEGS, 3), hi.reshape(batch, NUM_LEGS, 3)
        # Momentum of the unconstrained velocity, by blocks.
        vb, vq = v_free[:, :6], v_free[:, 6:].reshape(batch, NUM_LEGS, 3)
        p_b = _mv(dyn.m_bb, vb) + _mv(dyn.m_bq, vq).sum(1)
        p_q = _mv(_tr(dyn.m_bq), vb[:, None]) + _mv(dyn.m_qq, vq)
        ctx = tuple(getattr(dyn, f) for f in Dynamics.__dataclass_fields__) + (
            p_b, p_q, target, lo, hi, depth > 0, target_n)
        held = torch.ones(batch, NUM_LEGS, 3, dtype=torch.bool, device=q.device)
        fixed = torch.zeros(batch, NUM_LEGS, 3, dtype=q.dtype, device=q.device)  # impulses of released joints
        lin, gs = self._pass_setup(ctx, held, fixed, lam, first=True)
        return ctx, held, fixed, lin, gs

    @staticmethod
    def _factor(dyn: Dynamics, free: torch.Tensor):
        """Schur complement on the base of the mass matrix restricted to the base and the
        ``free`` joints ``(B, 6, 3)`` (others held): per-leg 3 x 3 inverses ``a`` and the
        6 x 6 inverse ``s_inv``, instead of a 24 x 24 system. Returns (a, masked m_bq, s_inv)."""
        fm = free.to(dyn.m_bb.dtype)
        m_bq = dyn.m_bq * fm[:, :, None, :]
        a = torch.linalg.inv(dyn.m_qq * (fm[..., :, None] * fm[..., None, :]) + torch.diag_embed(1 - fm))
        s_inv = torch.linalg.inv(dyn.m_bb - ((m_bq @ a) @ _tr(m_bq)).sum(1))
        return a * (fm[..., :, None] * fm[..., None, :]), m_bq, s_inv

    @staticmethod
    def _solve_factored(factors, y_b: torch.Tensor, y_q: torch.Tensor):
        """``M_ff x = y`` with ``_factor``'s output: ``x_b`` (B, 6), ``x_q`` (B, 6, 3)."""
        a, m_bq, s_inv = factors
        x_b = _mv(s_inv, y_b - _mv(m_bq @ a, y_q).sum(1))
        x_q = _mv(a, y_q - _mv(m_bq.transpose(-1, -2), x_b[:, None]))
        return x_b, x_q

    def _pass_setup(self, ctx, held, fixed, lam, first=False):
        """Set-up of one active-set pass: joints in ``held`` at their target velocity,
        released ones pushed by their ``fixed`` impulse. Returns the linear algebra the pass
        finishes with (velocities without contact impulses, ``K``, factors) and the contact
        problem for Gauss-Seidel (``_gs_prepare``)."""
        dyn = Dynamics(*ctx[:8])
        p_b, p_q, target, lo, hi, active, target_n = ctx[8:]
        batch, dtype, dev = p_b.shape[0], p_b.dtype, p_b.device
        g, h = dyn.jc_base, dyn.jc_leg
        free = ~held
        q_held = target * held.to(dtype)
        # Right-hand side with held joints moved over: y = p + fixed - M_{f,h} target_h.
        y_b = p_b - _mv(dyn.m_bq, q_held).sum(1)
        y_q = p_q + fixed - _mv(dyn.m_qq, q_held)
        if first:
            # All joints held: the robot moves as one rigid body (6 x 6 composite inertia).
            s_inv = torch.linalg.inv(dyn.m_bb)
            x_b, x_q = _mv(s_inv, y_b), torch.zeros_like(y_q)
            kmat = g
            w = (kmat.reshape(batch, 18, 6) @ s_inv) @ _tr(kmat.reshape(batch, 18, 6))
            lin = (x_b, x_q + q_held, kmat, s_inv)
        else:
            factors = self._factor(dyn, free)
            a, m_bq, s_inv = factors
            x_b, x_q = self._solve_factored(factors, y_b, y_q)
            # Delassus operator of the contacts with the held joints: W = K S^-1 K^T + local.
            h_f = h * free.to(dtype)[:, :, None, :]
            kmat = g - (h_f @ a) @ _tr(m_bq)                            # (B, 6, 3, 6)
            k18 = kmat.reshape(batch, 18, 6)
            local = (h_f @ a) @ _tr(h_f)                                 # (B, 6, 3, 3)
            eye = torch.eye(NUM_LEGS, dtype=dtype, device=dev)
            w = (k18 @ s_inv) @ _tr(k18) + (local[:, :, :, None, :] * eye[None, :, None, :, None]).reshape(
                batch, 18, 18)
            lin = (x_b, x_q + q_held, kmat, s_inv, a, m_bq, h_f)
        vel_q = lin[1]
        u = (_mv(g, x_b[:, None]) + _mv(h, vel_q)).reshape(batch, 18)
        return lin, self._gs_prepare(w, u, target_n, active, lam)

    def _pass_finish(self, ctx, held, fixed, lin, lam, last, first=False):
        """End of an active-set pass, from the contact impulses ``lam`` (18, B). Returns the
        base and joint velocities, the next ``held``/``fixed`` and which controllers changed
        their active set ``(B,)``."""
        dyn = Dynamics(*ctx[:8])
        p_b, p_q, target, lo, hi, active, target_n = ctx[8:]
        batch, dtype, dev = p_b.shape[0], p_b.dtype, p_b.device
        h = dyn.jc_leg
        free = ~held
        x_b, vel_q, kmat, s_inv = lin[:4]
        lam_f = lam.t().reshape(batch, NUM_LEGS, 3)
        # Velocity change from the contact impulses.
        d_b = _mv(s_inv, _mv(_tr(kmat), lam_f).sum(1))
        if first:
            d_q = torch.zeros_like(vel_q)
        else:
            a, m_bq, h_f = lin[4:]
            d_q = _mv(a, _mv(_tr(h_f), lam_f) - _mv(_tr(m_bq), d_b[:, None]))
        v_b, v_q = x_b + d_b, vel_q + d_q
        if last:
            v_q = project_released(v_q, free, fixed, target, hi, lo)
            return v_b, v_q, held, fixed, torch.zeros(batch, dtype=torch.bool, device=dev)
        # Impulses the held joints needed: their rows of M v+ - p - J^T lam.
        lam_joint = _mv(_tr(dyn.m_bq), v_b[:, None]) + _mv(dyn.m_qq, v_q) - p_q - _mv(_tr(h), lam_f)
        held, fixed, changed = update_active_set(held, free, fixed, lam_joint, v_q, target, hi, lo)
        return v_b, v_q, held, fixed, changed.any(2).any(1)

    def _integrate(self, rot, pos, q, v_b, v_q):
        """``r += v dt``, ``R <- exp(w dt) R``, ``q += qd dt``; returns (R, r, q, v (B, 24))."""
        dt = self.dt
        v = torch.cat([v_b, v_q.reshape(v_b.shape[0], 18)], 1)
        pos = pos + v[:, 3:6] * dt
        rot = _rodrigues(v[:, :3] * dt) @ rot
        q = q + dt * v[:, 6:]
        return rot, pos, q, v

    def _gs_prepare(self, w, u, target_n, active, lam):
        """The contact problem ``v = u + W lam`` for ``_gs_sweep``, batch-last: ``W`` as
        (column, row, B), velocities, warm-start impulses (feet off the floor get none),
        normal targets and inverse diagonal, each (18, B)."""
        wt = w.permute(2, 1, 0).contiguous()                           # (col r, row, B)
        v = u.t().contiguous()                                          # (18, B)
        on = active.t().repeat_interleave(3, 0).to(u.dtype)            # (18, B)
        lam = lam * on
        v = v + torch.einsum("rib,rb->ib", wt, lam)
        inv_diag = on / (torch.diagonal(w, dim1=1, dim2=2).t() * (1 + 1e-5))
        goal = torch.zeros_like(v)
        goal[2::3] = target_n.t()
        return wt, v, lam, goal, inv_diag

    def _gs_sweep(self, wt, v, lam, goal, inv_diag):
        """One projected Gauss-Seidel sweep on ``v = u + W lam`` over the 18 contact rows
        (foot, x/y/normal): normal impulse >= 0 with velocity >= target (complementary),
        friction within +-mu normal per axis; rows of feet off the floor get no impulse
        (``inv_diag`` 0). Updates ``v`` and ``lam`` (18, B) in place (batch-last: every row
        update works on contiguous memory) and returns them."""
        mu = self.friction
        for foot in range(NUM_LEGS):
            n = 3 * foot + 2
            new = torch.clamp(lam[n] - (v[n] - goal[n]) * inv_diag[n], min=0.0)
            v.addcmul_(wt[n], (new - lam[n])[None])
            lam[n] = new
            bound = mu * new
            for r in (n - 2, n - 1):
                new = torch.minimum(torch.maximum(lam[r] - v[r] * inv_diag[r], -bound), bound)
                v.addcmul_(wt[r], (new - lam[r])[None])
                lam[r] = new
        return v, lam


class _EagerKernels:
    """The step's kernels as plain methods (the default), batch-first."""

    batch_last = False

    def __init__(self, sim: TorchHexapodSimulator):
        self.front, self.sweep, self.finish = sim._front, sim._gs_sweep, sim._pass_finish
        self.setup, self.integrate = sim._pass_setup, sim._integrate

    @staticmethod
    def gather(ctx, held, fixed, lam, rows):
        """The controllers ``rows`` of a pass's context and state."""
        return tuple(x[rows] for x in ctx), held[rows], fixed[rows], lam[:, rows]

    @staticmethod
    def padded(batch: int) -> int:
        return batch

    @staticmethod
    def pad_rows(rows: torch.Tensor) -> torch.Tensor:
        return rows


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
