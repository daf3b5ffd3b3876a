"""The hexapod in DART (dartpy), set up as the reference: SERVO actuators with the model's
velocity and effort limits, joint limits enforced, self-collision on, Bullet collision
detector, a floor, dt 0.02 s, 3 s, base starting at z = 0.15.

``DartSimulator`` holds one world and simulates controllers one by one;
``DartPool`` spreads a batch over a persistent pool of worker processes (spawn/forkserver
context), each of which builds its world once.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from tasks.hexapod.controller import control_schedule, joint_target_table
from tasks.hexapod.model import HexapodModel, write_urdf
from tasks.hexapod.pool import SimulatorPool

FLOOR_SIZE = (10.0, 10.0, 0.1)   # box whose top face is the plane z = 0
CONTACTS = ("all", "feet")       # every shape of the URDF collides (reference), or the foot spheres only


def yaw_xyz(rotation: np.ndarray) -> float:
    """z angle of the XYZ Euler decomposition ``R = Rx(a) Ry(b) Rz(c)``."""
    return math.atan2(-rotation[0, 1], rotation[0, 0])


class DartSimulator:
    """One DART world with the hexapod and a floor.

    ``run(params)``: ``(N, 36)`` controller parameters -> ``(N, 7)`` float64 final base pose
    ``(x, y, z, yaw, roll_xyz, pitch_xyz, max_speed_error)`` in the initial base frame, where
    the last column is the largest |joint velocity - command| seen (0 when the servos always
    reached their command within their effort limit).

    ``collision`` and ``contacts`` other than the defaults are diagnostics: another of DART's
    collision detectors, or (``contacts="feet"``) only the six foot spheres touching the
    floor, no self-collision, as in the torch and native backends.
    """

    def __init__(self, model: HexapodModel | None = None, dt: float = 0.02, duration: float = 3.0,
                 start_height: float = 0.15, velocity_limit_rows: bool = True,
                 collision: str = "bullet", contacts: str = "all"):
        if contacts not in CONTACTS:
            raise ValueError(f"contacts must be one of {CONTACTS}, got {contacts!r}")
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
        self.robot.setSelfCollisionCheck(contacts == "all")
        self.robot.setAdjacentBodyCheck(False)
        if contacts == "feet":
            # Diagnostic only: the torch/native contact model (the foot spheres on the floor).
            for body in range(self.robot.getNumBodyNodes()):
                node = self.robot.getBodyNode(body)
                for k in range(node.getNumShapeNodes()):
                    shape = node.getShapeNode(k)
                    if shape.hasCollisionAspect() and shape.getShape().getType() != "SphereShape":
                        shape.removeCollisionAspect()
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

class DartPool(SimulatorPool):
    """A persistent pool of ``workers`` processes (default: all cores), each with its own
    ``DartSimulator(**sim_kwargs)``; ``run(params)`` takes ``(N, 36)`` parameters and returns
    ``(N, 7)`` poses in order (chunks of at most 64, about 4 per worker, to balance the load).
    ``workers=0`` simulates in this process.
    """

    def __init__(self, workers: int | None = None, **sim_kwargs):
        super().__init__(DartSimulator, workers, max_chunk=64, chunks_per_worker=4, **sim_kwargs)
