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

    def run(self, params: torch.Tensor) -> torch.Tensor:
        if params.shape[0] > self.chunk:
            return torch.cat([self.run(p) for p in params.split(self.chunk)], 0)
        dtype = params.dtype if params.is_floating_point() else torch.float32
        params = params.to(dtype)
        qs, cmds = self.joint_trajectory(params)
        prev = torch.cat([torch.zeros_like(cmds[:, :1]), cmds[:, :-1]], 1)
        kin = self.kinematics(qs[:, :-1], [prev, cmds])
        return self._integrate(kin, params.shape[0], dtype, params.device)

    def _integrate(self, kin: dict, batch: int, dtype, dev) -> torch.Tensor:
        dt, mass, mu, radius = self.dt, self.total_mass, self.friction, self.model.foot_radius
        eye = torch.eye(3, dtype=dtype, device=dev)
        rot = eye.expand(batch, 3, 3).clone()
        pos = torch.zeros(batch, 3, dtype=dtype, device=dev)
        pos[:, 2] = self.start_height
        vel = torch.zeros(batch, 3, dtype=dtype, device=dev)      # base origin velocity (world)
        omega = torch.zeros(batch, 3, dtype=dtype, device=dev)    # base angular velocity (world)
        lam = torch.zeros(batch, 6, 3, dtype=dtype, device=dev)   # warm start (x, y, normal)
        inv_inertia_b = torch.linalg.inv(kin["inertia"])
        gravity = torch.tensor([0.0, 0.0, -GRAVITY * dt], dtype=dtype, device=dev)
        for k in range(len(self.schedule)):
            rt = rot.transpose(1, 2)
            com_off = rot @ kin["com"][:, k, :, None]
            com_off = com_off[..., 0]
            inertia = rot @ kin["inertia"][:, k] @ rt
            inv_inertia = rot @ inv_inertia_b[:, k] @ rt
            # CoM velocity and angular momentum at the start of the step, plus gravity.
            vc_prev = (rot @ kin["com_vel"][0][:, k, :, None])[..., 0]
            lin = vel + torch.cross(omega, com_off, dim=-1) + vc_prev + gravity
            ang = (inertia @ omega[..., None])[..., 0] + (rot @ kin["ang_mom"][0][:, k, :, None])[..., 0]
            # Free motion with this step's joint velocities.
            ang_new = (rot @ kin["ang_mom"][1][:, k, :, None])[..., 0]
            omega_free = (inv_inertia @ (ang - ang_new)[..., None])[..., 0]
            vc_new = (rot @ kin["com_vel"][1][:, k, :, None])[..., 0]
            feet = pos[:, None] + (rot[:, None] @ kin["feet"][:, k, :, :, None])[..., 0]
            feet_rel_vel = (rot[:, None] @ kin["feet_vel"][1][:, k, :, :, None])[..., 0]
            depth = radius - feet[..., 2]                          # (B, 6)
            active = depth > 0
            point = feet.clone()
            point[..., 2] -= radius
            arm = point - (pos + com_off)[:, None]                  # (B, 6, 3) from the CoM
            u = lin[:, None] + torch.cross(omega_free[:, None].expand_as(arm), arm, dim=-1) \
                + feet_rel_vel - vc_new[:, None]
            # Delassus operator W (B, 18, 18): v = u + W lam, rows (foot, axis).
            s = _skew(arm)                                          # (B, 6, 3, 3)
            w = eye / mass - s[:, :, None] @ inv_inertia[:, None, None] @ s[:, None, :]
            w = w.permute(0, 1, 3, 2, 4).reshape(batch, 18, 18)
            target = torch.clamp(self.erp * depth / dt, max=self.max_erv)
            lam = self._solve(w, u.reshape(batch, 18), target, active, lam, mu)
            impulse = lam.reshape(batch, 6, 3) * active[..., None]
            lin = lin + impulse.sum(1) / mass
            omega = omega_free + (inv_inertia @ torch.cross(arm, impulse, dim=-1).sum(1)[..., None])[..., 0]
            vel = lin - vc_new - torch.cross(omega, com_off, dim=-1)
            pos = pos + vel * dt
            rot = _rodrigues(omega * dt) @ rot
            lam = impulse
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
