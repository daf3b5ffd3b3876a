"""The hexapod in DART (dartpy), set up as the reference: SERVO actuators with the model's
velocity and effort limits, joint limits enforced, self-collision on, Bullet collision
detector, a floor, dt 0.02 s, 3 s, base starting at z = 0.15.

``DartSimulator`` holds one world and simulates controllers one by one;
``DartPool`` spreads a batch over a persistent pool of worker processes (spawn/forkserver
context), each of which builds its world once.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os

import numpy as np
import torch

from tasks.hexapod.controller import control_schedule, joint_target_table
from tasks.hexapod.model import HexapodModel, write_urdf

FLOOR_SIZE = (10.0, 10.0, 0.1)   # box whose top face is the plane z = 0


def yaw_xyz(rotation: np.ndarray) -> float:
    """z angle of the XYZ Euler decomposition ``R = Rx(a) Ry(b) Rz(c)``."""
    return math.atan2(-rotation[0, 1], rotation[0, 0])


class DartSimulator:
    """One DART world with the hexapod and a floor.

    ``run(params)``: ``(N, 36)`` controller parameters -> ``(N, 7)`` float64 final base pose
    ``(x, y, z, yaw, roll_xyz, pitch_xyz, max_speed_error)`` in the initial base frame, where
    the last column is the largest |joint velocity - command| seen (0 when the servos always
    reached their command within their effort limit).
    """

    def __init__(self, model: HexapodModel | None = None, dt: float = 0.02, duration: float = 3.0,
                 start_height: float = 0.15, velocity_limit_rows: bool = True,
                 collision: str = "bullet"):
        import dartpy as dart
        self.dart = dart
        self.model = model or HexapodModel()
        self.dt, self.duration, self.start_height = float(dt), float(duration), float(start_height)
        self.schedule = control_schedule(self.dt, self.duration)
        self.world = dart.simulation.World()
        self.world.setTimeStep(self.dt)
        self.world.setGravity([0.0, 0.0, -9.81])
        # Reference: Bullet; the other detectors are diagnostics.
        detector = {"bullet": dart.collision.BulletCollisionDetector,
                    "fcl": dart.collision.FCLCollisionDetector,
                    "ode": getattr(dart.collision, "OdeCollisionDetector", None),
                    "dart": dart.collision.DARTCollisionDetector}[collision]
        self.world.getConstraintSolver().setCollisionDetector(detector())

        loader = dart.utils.DartLoader()
        self.robot = loader.parseSkeletonString(write_urdf(self.model), dart.common.Uri())
        self.robot.setSelfCollisionCheck(True)
        self.robot.setAdjacentBodyCheck(False)
        for k in range(1, self.robot.getNumJoints()):
            joint = self.robot.getJoint(k)
            joint.setActuatorType(dart.dynamics.ActuatorType.SERVO)
            joint.setLimitEnforcement(True)
            if not velocity_limit_rows:
                # Diagnostic only (not the reference): without DART's velocity-limit rows the
                # servo always gets its (already clipped) command.
                joint.setVelocityLowerLimit(0, -1e9)
                joint.setVelocityUpperLimit(0, 1e9)
        self.world.addSkeleton(self.robot)
        self.world.addSkeleton(self._floor())
        self.num_dofs = self.robot.getNumDofs()
        self.reset()

    def _floor(self):
        dart = self.dart
        floor = dart.dynamics.Skeleton("floor")
        joint, body = floor.createWeldJointAndBodyNodePair()
        shape = dart.dynamics.BoxShape(list(FLOOR_SIZE))
        node = body.createShapeNode(shape)
        node.createVisualAspect()
        node.createCollisionAspect()
        node.createDynamicsAspect()
        offset = dart.math.Isometry3()
        offset.set_translation([0.0, 0.0, -FLOOR_SIZE[2] / 2])
        joint.setTransformFromParentBodyNode(offset)
        return floor

    def reset(self) -> None:
        positions = np.zeros(self.num_dofs)
        positions[5] = self.start_height     # FreeJoint: (rotation vector, translation)
        self.robot.setPositions(positions)
        self.robot.setVelocities(np.zeros(self.num_dofs))
        self.robot.resetCommands()
        self.world.reset()                   # time 0

    def simulate(self, targets: np.ndarray, record: bool = False):
        """``(100, 18)`` joint targets -> final pose row (see class doc); with ``record``,
        also ``(T + 1, 7)`` base trajectory (x, y, z, rotation vector) and ``(T + 1, 18)``
        joint positions."""
        self.reset()
        dt, vmax = self.dt, self.model.velocity_limit
        start = self.robot.getBodyNode(0).getWorldTransform().matrix().copy()
        traj, joints = [], []
        worst = 0.0
        command = np.zeros(self.num_dofs)
        while self.world.getTime() < self.duration:
            if record:
                traj.append(self.robot.getPositions()[:6].copy())
                joints.append(self.robot.getPositions()[6:].copy())
            t = self.world.getTime()
            target = targets[int(math.floor(100 * t)) % 100]
            q = self.robot.getPositions()[6:]
            # controller.servo_velocity, in numpy
            command[6:] = np.clip((target - q) / (math.pi * dt), -vmax, vmax)
            self.robot.setCommands(command)
            self.world.step()
            worst = max(worst, float(np.abs(self.robot.getVelocities()[6:] - command[6:]).max()))
        final = self.robot.getBodyNode(0).getWorldTransform().matrix()
        rel = np.linalg.inv(start) @ final
        rot = rel[:3, :3]
        roll = math.atan2(-rot[1, 2], rot[2, 2])
        pitch = math.asin(max(-1.0, min(1.0, rot[0, 2])))
        row = np.array([rel[0, 3], rel[1, 3], final[2, 3], yaw_xyz(rot), roll, pitch, worst])
        if record:
            traj.append(self.robot.getPositions()[:6].copy())
            joints.append(self.robot.getPositions()[6:].copy())
            return row, np.array(traj), np.array(joints)
        return row

    def run(self, params: np.ndarray) -> np.ndarray:
        """``(N, 36)`` parameters in [0, 1] -> ``(N, 7)`` final poses (NaN rows for NaN genes)."""
        params = np.asarray(params, dtype=np.float64).reshape(-1, 36)
        table = joint_target_table(torch.from_numpy(params)).numpy()
        out = np.full((params.shape[0], 7), np.nan)
        for n in range(params.shape[0]):
            if np.isfinite(table[n]).all():
                out[n] = self.simulate(table[n])
        return out


# ---- process pool ----------------------------------------------------------------------

_WORKER_SIM: DartSimulator | None = None


def _init_worker(kwargs: dict) -> None:
    # A failing initializer would make the pool respawn workers forever: keep the error
    # and raise it from the first task instead.
    global _WORKER_SIM
    torch.set_num_threads(1)
    try:
        _WORKER_SIM = DartSimulator(**kwargs)
    except Exception as error:  # noqa: BLE001
        _WORKER_SIM = error


def _run_chunk(params: np.ndarray) -> np.ndarray:
    if isinstance(_WORKER_SIM, Exception):
        raise RuntimeError(f"DART worker failed to start: {_WORKER_SIM!r}")
    return _WORKER_SIM.run(params)


class DartPool:
    """A persistent pool of ``workers`` processes, each with its own ``DartSimulator``.

    ``run(params)`` splits ``(N, 36)`` parameters into chunks and returns ``(N, 7)`` poses in
    order. ``workers=0`` simulates in this process. Uses the ``forkserver`` start method where
    available (``spawn`` otherwise), so workers never inherit a half-initialised torch/DART.
    """

    def __init__(self, workers: int | None = None, **sim_kwargs):
        self.workers = (os.cpu_count() or 1) if workers is None else int(workers)
        self.sim_kwargs = sim_kwargs
        self._pool = None
        self._local = None

    def _ensure(self):
        if self.workers <= 0:
            if self._local is None:
                self._local = DartSimulator(**self.sim_kwargs)
            return
        if self._pool is None:
            method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
            ctx = mp.get_context(method)
            self._pool = ctx.Pool(self.workers, initializer=_init_worker, initargs=(self.sim_kwargs,))

    def run(self, params: np.ndarray) -> np.ndarray:
        params = np.asarray(params, dtype=np.float64).reshape(-1, 36)
        self._ensure()
        if self.workers <= 0 or params.shape[0] == 0:
            return (self._local.run(params) if params.shape[0] else np.zeros((0, 7)))
        chunk = max(1, min(64, math.ceil(params.shape[0] / (4 * self.workers))))
        parts = [params[i:i + chunk] for i in range(0, params.shape[0], chunk)]
        return np.concatenate(self._pool.map(_run_chunk, parts), axis=0)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None

    def __del__(self):
        try:
            if self._pool is not None:
                self._pool.terminate()
        except Exception:
            pass
