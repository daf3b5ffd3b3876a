"""Batched torch approximation of the DART hexapod simulation.

Model (see docs/hexapod.md for the reasoning and the cross-check against DART):

- Joints are kinematic: each joint follows the servo law exactly,
  ``q_{k+1} = q_k + dt * clip((q*_k - q_k) / (pi dt), -vmax, vmax)``. DART's SERVO actuator
  enforces the commanded velocity with a constraint, so this holds there too except while a
  servo is at its 4 N m effort limit (brief yields under impacts and leg fights; ignored).
  The whole joint trajectory is therefore known before the body moves, and all the leg
  kinematics (feet, centre of mass, composite inertia, internal momentum) are computed for
  every step at once.
- The robot is one free composite body whose shape changes: the total linear momentum and
  the angular momentum about the centre of mass change only through gravity and the foot
  contact impulses; the base twist is recovered from them at each step given the joint
  velocities (so leg swings turn and push the trunk as in a multibody simulator).
- Contacts: the six foot spheres against the plane z = 0, as DART/Bullet report them (a
  contact while a sphere penetrates the floor, at its deepest point). Velocity-level
  time stepping with DART's step (dt = 0.02, semi-implicit Euler, the same contact
  constraint): inelastic normal impulse with DART's penetration correction
  (target normal velocity ``min(0.01 * depth / dt, 1e-3)``), Coulomb friction mu = 1 as a
  box aligned with the world x and y axes (DART's boxed LCP with the ODE tangent basis),
  solved by projected Gauss-Seidel with warm start, batched over controllers.
- The base pose is integrated like DART's FreeJoint: ``r += v dt``, ``R = exp(w dt) R``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from tasks.hexapod.controller import control_schedule, joint_target_table
from tasks.hexapod.model import NUM_LEGS, HexapodModel, inertia_matrix

GRAVITY = 9.81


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
    """``run(params)``: ``(B, 36)`` controller parameters -> ``(B, 7)`` final base pose
    ``(x, y, z, yaw, roll, pitch, 0)`` in the initial base frame (same columns as
    ``DartSimulator.run``), on the device and dtype of ``params`` (float32 by default).

    ``iterations``: projected Gauss-Seidel sweeps per step; ``chunk``: largest batch
    simulated at once (bigger batches are split to bound memory).
    """

    def __init__(self, model: HexapodModel | None = None, dt: float = 0.02, duration: float = 3.0,
                 start_height: float = 0.15, friction: float = 1.0, iterations: int = 12,
                 erp: float = 0.01, max_erv: float = 1e-3, chunk: int = 8192):
        self.model = model or HexapodModel()
        self.dt, self.duration, self.start_height = float(dt), float(duration), float(start_height)
        self.friction, self.iterations = float(friction), int(iterations)
        self.erp, self.max_erv, self.chunk = float(erp), float(max_erv), int(chunk)
        self.schedule = control_schedule(self.dt, self.duration)
        self.record, self.history = False, None
        m = self.model
        # Per-leg tables in link frames: (6, 3 links) masses, (6, 3, 3) CoMs, (6, 3, 3, 3) inertias.
        links = [m.leg_links(leg) for leg in range(NUM_LEGS)]
        self._masses = torch.tensor([[l.mass for l in ls] for ls in links], dtype=torch.float64)
        self._coms = torch.tensor([[l.com for l in ls] for ls in links], dtype=torch.float64)
        self._inertias = torch.tensor(np.array([[inertia_matrix(l) for l in ls] for ls in links]), dtype=torch.float64)
        self._trunk_inertia = torch.tensor(inertia_matrix(m.trunk), dtype=torch.float64)
        self._hip_xy = torch.tensor(m.hip_xy, dtype=torch.float64)
        self._hip_yaw = torch.tensor(m.hip_yaw, dtype=torch.float64)
        self.total_mass = m.total_mass

    # ---- joint motion -------------------------------------------------------------------

    def joint_trajectory(self, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, 36)`` -> joint positions ``(B, T + 1, 18)`` and commanded velocities
        ``(B, T, 18)`` (the servo law applied to the controller's targets)."""
        table = joint_target_table(params).to(params.dtype)
        vmax, dt = self.model.velocity_limit, self.dt
        q = torch.zeros(params.shape[0], 18, dtype=params.dtype, device=params.device)
        qs, cmds = [q], []
        for sample in self.schedule:
            cmd = torch.clamp((table[:, sample] - q) / (math.pi * dt), -vmax, vmax)
            q = q + dt * cmd
            qs.append(q)
            cmds.append(cmd)
        return torch.stack(qs, 1), torch.stack(cmds, 1)

    # ---- kinematics (base frame) --------------------------------------------------------

    def kinematics(self, q: torch.Tensor, qd_list: list[torch.Tensor]) -> dict:
        """Leg kinematics in the base frame for joint positions ``q`` ``(..., 18)`` and
        joint velocity sets ``qd_list`` (each ``(..., 18)``).

        Returns feet centres ``feet`` ``(..., 6, 3)``, centre of mass ``com`` ``(..., 3)``,
        composite inertia about it ``inertia`` ``(..., 3, 3)``, and per velocity set:
        ``feet_vel`` ``(..., 6, 3)``, ``com_vel`` ``(..., 3)`` and ``ang_mom`` ``(..., 3)``
        (momentum of the joint motion with the base fixed, about the CoM).
        """
        dtype, dev = q.dtype, q.device
        m = self.model
        q = q.reshape(*q.shape[:-1], NUM_LEGS, 3)
        yaw = q[..., 0] + self._hip_yaw.to(dev, dtype)
        pitch = q[..., 1]
        tibia = q[..., 1] - q[..., 2]          # knee axis is -y: the tibia pitches by q1 - q2
        cy, sy = torch.cos(yaw), torch.sin(yaw)
        zeros, ones = torch.zeros_like(cy), torch.ones_like(cy)

        def rot(cp, sp):  # Rz(yaw) Ry(p)
            return torch.stack([torch.stack([cy * cp, -sy, cy * sp], -1),
                                torch.stack([sy * cp, cy, sy * sp], -1),
                                torch.stack([-sp, zeros, cp], -1)], -2)

        r1 = rot(ones, zeros)
        r2 = rot(torch.cos(pitch), torch.sin(pitch))
        r3 = rot(torch.cos(tibia), torch.sin(tibia))
        hip = torch.cat([self._hip_xy.to(dev, dtype).expand(*q.shape[:-1], 2),
                         torch.zeros_like(cy)[..., None]], -1)          # (..., 6, 3)
        o2 = hip + m.hip_length * r1[..., 0]
        o3 = o2 + m.femur_length * r2[..., 0]
        fx, _, fz = m.foot_offset
        feet = o3 + fx * r3[..., 0] + fz * r3[..., 2]
        rots = torch.stack([r1, r2, r3], -3)                           # (..., 6, 3, 3, 3)
        origins = torch.stack([hip, o2, o3], -2)                       # (..., 6, 3, 3)
        coms = origins + (rots @ self._coms.to(dev, dtype)[..., None])[..., 0]
        masses = self._masses.to(dev, dtype)
        total = self.total_mass
        com = (masses[..., None] * coms).sum((-3, -2)) / total         # trunk CoM at the origin
        inert = rots @ self._inertias.to(dev, dtype) @ rots.transpose(-1, -2)
        d = coms - com[..., None, None, :]
        eye = torch.eye(3, dtype=dtype, device=dev)
        parallel = masses[..., None, None] * ((d * d).sum(-1)[..., None, None] * eye - d[..., :, None] * d[..., None, :])
        c0 = -com
        inertia = (self._trunk_inertia.to(dev, dtype) + (inert + parallel).sum((-4, -3))
                   + m.trunk.mass * ((c0 * c0).sum(-1)[..., None, None] * eye - c0[..., :, None] * c0[..., None, :]))
        # Joint axes in the base frame: z, R1 y, -R1 y.
        axes = torch.stack([torch.zeros_like(hip).index_fill_(-1, torch.tensor([2], device=dev), 1.0),
                            r1[..., 1], -r1[..., 1]], -2)              # (..., 6, 3 joints, 3)
        out = {"feet": feet, "com": com, "inertia": inertia, "feet_vel": [], "com_vel": [], "ang_mom": []}
        for qd in qd_list:
            qd = qd.reshape(*qd.shape[:-1], NUM_LEGS, 3)
            w = axes * qd[..., None]                                   # per-joint angular velocity
            omega = torch.cumsum(w, -2)                                # link angular velocities
            # velocity of a point p on link i: sum_{j<=i} w_j x (p - o_j)
            def point_vel(p, upto):
                return sum(torch.cross(w[..., j, :], p - origins[..., j, :], dim=-1) for j in range(upto))
            link_vel = torch.stack([point_vel(coms[..., i, :], i + 1) for i in range(3)], -2)
            foot_vel = point_vel(feet, 3)
            com_vel = (masses[..., None] * link_vel).sum((-3, -2)) / total
            ang = ((inert @ omega[..., None])[..., 0]
                   + masses[..., None] * torch.cross(d, link_vel, dim=-1)).sum((-3, -2))
            out["feet_vel"].append(foot_vel)
            out["com_vel"].append(com_vel)
            out["ang_mom"].append(ang)
        return out

    # ---- simulation ---------------------------------------------------------------------

    def step_quantities(self, params: torch.Tensor, time_chunk: int = 30) -> dict:
        """Everything the time stepping needs from the (prescribed) joint motion, per step, in
        the base frame: ``(B, T, ...)`` tensors in the dtype of ``params``.

        ``feet``, ``com``, ``inertia`` at q_k; for this step's joint velocity (cmd_k):
        ``feet_vel``, ``com_vel``, ``ang_mom``; for the joint velocity the step starts with
        (cmd_{k-1}): ``com_vel0``, ``ang_mom0`` and the rates of change of the momentum map
        along the joint motion (``dcom_vel0``, ``dinertia``, ``dang_mom0``; finite differences
        in float64), which DART's velocity update contains through its Coriolis terms.
        """
        dtype = params.dtype
        qs, cmds = self.joint_trajectory(params.to(torch.float64))
        prev = torch.cat([torch.zeros_like(cmds[:, :1]), cmds[:, :-1]], 1)
        keys = ("feet", "com", "inertia", "feet_vel", "com_vel", "ang_mom",
                "com_vel0", "ang_mom0", "dcom_vel0", "dinertia", "dang_mom0")
        parts = {key: [] for key in keys}
        eps = 1e-6
        for t0 in range(0, cmds.shape[1], time_chunk):
            q, cmd, qd0 = (x[:, t0:t0 + time_chunk] for x in (qs, cmds, prev))
            now = self.kinematics(q, [cmd, qd0])
            ahead = self.kinematics(q + eps * qd0, [qd0])
            values = (now["feet"], now["com"], now["inertia"], now["feet_vel"][0], now["com_vel"][0],
                      now["ang_mom"][0], now["com_vel"][1], now["ang_mom"][1],
                      (ahead["com_vel"][0] - now["com_vel"][1]) / eps,
                      (ahead["inertia"] - now["inertia"]) / eps,
                      (ahead["ang_mom"][0] - now["ang_mom"][1]) / eps)
            for key, value in zip(keys, values):
                parts[key].append(value.to(dtype))
        return {key: torch.cat(value, 1) for key, value in parts.items()}

    def run(self, params: torch.Tensor) -> torch.Tensor:
        """``(B, 36)`` -> ``(B, 7)`` final poses (see class doc)."""
        if params.shape[0] > self.chunk:
            return torch.cat([self.run(p) for p in params.split(self.chunk)], 0)
        dtype = params.dtype if params.is_floating_point() else torch.float32
        kin = self.step_quantities(params.to(dtype))
        return self._integrate(kin, params.shape[0], dtype, params.device)

    def _integrate(self, kin: dict, batch: int, dtype, dev, state=None, steps=None, start=0):
        """Time stepping, DART's scheme restricted to the base: with the joint velocities
        prescribed, the base rows of ``M (v+ - v) = dt (-C v + g) + J^T lam`` are the change
        of the robot's momentum (linear, and angular about the CoM) by gravity, contacts and
        the Coriolis-type rate of the momentum map evaluated at the start of the step."""
        dt, mass, mu, radius = self.dt, self.total_mass, self.friction, self.model.foot_radius
        eye = torch.eye(3, dtype=dtype, device=dev)
        rot = eye.expand(batch, 3, 3).clone()
        pos = torch.zeros(batch, 3, dtype=dtype, device=dev)
        pos[:, 2] = self.start_height
        vel = torch.zeros(batch, 3, dtype=dtype, device=dev)      # base origin velocity (world)
        omega = torch.zeros(batch, 3, dtype=dtype, device=dev)    # base angular velocity (world)
        lam = torch.zeros(batch, 6, 3, dtype=dtype, device=dev)   # warm start (x, y, normal)
        if state is not None:
            pos, rot, vel, omega = (x.clone() for x in state)
        inv_inertia_b = torch.linalg.inv(kin["inertia"])
        gravity = torch.tensor([0.0, 0.0, -GRAVITY * dt], dtype=dtype, device=dev)
        self.history = [] if self.record else None
        cross = torch.linalg.cross
        for k in range(start, len(self.schedule) if steps is None else start + steps):
            if self.record:
                self.history.append((pos.clone(), rot.clone(), lam.clone()))
            rt = rot.transpose(1, 2)
            # Base-frame momentum map at the start of the step (joint velocity cmd_{k-1}).
            w_b = (rt @ omega[..., None])[..., 0]
            v_b = (rt @ vel[..., None])[..., 0]
            com_b = kin["com"][:, k]
            u = v_b + cross(w_b, com_b) + kin["com_vel0"][:, k]            # CoM velocity
            ell = (kin["inertia"][:, k] @ w_b[..., None])[..., 0] + kin["ang_mom0"][:, k]
            du = cross(w_b, u) + cross(w_b, kin["com_vel0"][:, k]) + kin["dcom_vel0"][:, k]
            dell = (cross(w_b, ell) + (kin["dinertia"][:, k] @ w_b[..., None])[..., 0]
                    + kin["dang_mom0"][:, k])
            com_vel = (rot @ (u - dt * du)[..., None])[..., 0] + gravity
            ang = (rot @ (ell - dt * dell)[..., None])[..., 0]
            # Free motion with this step's joint velocities.
            com_off = (rot @ com_b[..., None])[..., 0]
            inv_inertia = rot @ inv_inertia_b[:, k] @ rt
            ang_rel = (rot @ kin["ang_mom"][:, k, :, None])[..., 0]
            vc_rel = (rot @ kin["com_vel"][:, k, :, None])[..., 0]
            omega_free = (inv_inertia @ (ang - ang_rel)[..., None])[..., 0]
            feet = pos[:, None] + (rot[:, None] @ kin["feet"][:, k, :, :, None])[..., 0]
            feet_rel_vel = (rot[:, None] @ kin["feet_vel"][:, k, :, :, None])[..., 0]
            depth = radius - feet[..., 2]                          # (B, 6)
            active = depth > 0
            point = feet.clone()
            point[..., 2] -= radius
            arm = point - (pos + com_off)[:, None]                  # (B, 6, 3) from the CoM
            u_feet = com_vel[:, None] + cross(omega_free[:, None].expand_as(arm), arm) \
                + feet_rel_vel - vc_rel[:, None]
            # Delassus operator W (B, 18, 18): v = u + W lam, rows (foot, axis).
            s = _skew(arm)                                          # (B, 6, 3, 3)
            w = eye / mass - s[:, :, None] @ inv_inertia[:, None, None] @ s[:, None, :]
            w = w.permute(0, 1, 3, 2, 4).reshape(batch, 18, 18)
            target = torch.clamp(self.erp * depth / dt, max=self.max_erv)
            lam = self._solve(w, u_feet.reshape(batch, 18), target, active, lam, mu)
            impulse = lam.reshape(batch, 6, 3) * active[..., None]
            com_vel = com_vel + impulse.sum(1) / mass
            ang = ang + cross(arm, impulse).sum(1)
            omega = (inv_inertia @ (ang - ang_rel)[..., None])[..., 0]
            vel = com_vel - vc_rel - cross(omega, com_off)
            pos = pos + vel * dt
            rot = _rodrigues(omega * dt) @ rot
            lam = impulse
        self._last_lam = lam
        self.final_state = (pos, rot, vel, omega)
        yaw = torch.atan2(-rot[:, 0, 1], rot[:, 0, 0])
        roll = torch.atan2(-rot[:, 1, 2], rot[:, 2, 2])
        pitch = torch.asin(torch.clamp(rot[:, 0, 2], -1.0, 1.0))
        return torch.stack([pos[:, 0], pos[:, 1], pos[:, 2], yaw, roll, pitch, torch.zeros_like(yaw)], 1)

    def _solve(self, w, u, target, active, lam, mu):
        """Projected Gauss-Seidel on the boxed LCP: for each active foot, normal impulse
        ``>= 0`` with velocity ``>= target`` (complementary), friction impulses within
        ``+-mu * normal`` per world axis; inactive feet get no impulse."""
        batch = u.shape[0]
        lam = (lam * active[..., None]).reshape(batch, 18)
        v = u + (w @ lam[..., None])[..., 0]
        diag = torch.diagonal(w, dim1=1, dim2=2) * (1 + 1e-5)
        act = active.to(u.dtype)
        for _ in range(self.iterations):
            for foot in range(6):
                a = act[:, foot]
                for axis in (2, 0, 1):                 # normal first, then friction
                    r = 3 * foot + axis
                    goal = target[:, foot] if axis == 2 else 0.0
                    new = lam[:, r] - (v[:, r] - goal) / diag[:, r]
                    if axis == 2:
                        new = torch.clamp(new, min=0.0)
                    else:
                        bound = mu * lam[:, 3 * foot + 2]
                        new = torch.maximum(torch.minimum(new, bound), -bound)
                    delta = (new - lam[:, r]) * a
                    lam[:, r] = lam[:, r] + delta
                    v = v + w[:, :, r] * delta[:, None]
        return lam
