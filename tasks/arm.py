"""The paper's redundant planar arm, and any revolute serial chain given as a URDF.

The arm is a real pytorch-kinematics ``SerialChain``: ``ArmTask()`` generates the URDF of the
paper's arm (8 revolute joints about z, 8 links of length 1/8), and ``ArmTask.from_urdf`` takes
any URDF whose revolute joints form one serial chain. Either way the URDF is parsed into the
root-to-end-link path, and pytorch-kinematics' Frame/Joint/Link objects are built from it in the
dtype and on the device of the angles being evaluated (once per (device, dtype), then reused).

- phenotype: genotype ``g`` in ``[0, 1]`` -> joint angles ``-pi + 2 pi g``.
- fitness: ``-std(angles)`` (population std, ddof 0), in ``[-pi, 0]``; normalised with
  ``fitness_range = (-3.5, 0)`` as the reference does.
- descriptor: the end link's position relative to the first revolute joint, projected on the
  root frame's x-y plane, divided by ``2 * reach``, plus 0.5: the workspace disk maps onto the
  paper's polar grid (radius 0.5 around (0.5, 0.5)). For the paper's arm that is
  ``(x / 2 + 0.5, y / 2 + 0.5)``.
- reach: the sum of the lengths of the chain's rigid segments, from the first revolute joint to
  the next, and so on to the end link. For a planar chain (every joint axis along the root's z)
  only their x-y part counts, and the reach is the exact radius of the workspace; a non-planar
  chain is accepted with a warning, its descriptor is the x-y projection of the end link and
  its reach (3-D lengths) an upper bound, so its descriptors may not fill the disk.
"""

from __future__ import annotations

import math
import operator
import os
import warnings
from dataclasses import dataclass

import pytorch_kinematics as pk
import torch
from pytorch_kinematics.urdf_parser_py.urdf import URDF

from dgtorch.grids import PolarGrid
from dgtorch.noise import PAPER_NOISE
from dgtorch.task import Evaluation

SUPPORTED_DTYPES = (torch.float32, torch.float64)
_REVOLUTE_TYPES = ("revolute", "continuous")


def planar_arm_urdf(link_lengths, name: str = "planar_arm") -> str:
    """URDF text of a planar arm: one revolute joint about z per link, all in the x-y plane.

    Joint ``k`` sits at the end of link ``k - 1`` (joint 0 at the base origin); the fixed joint
    ``tip`` places the end link ``end_effector`` at the end of the last link.
    """
    lengths = [float(length) for length in link_lengths]
    if not lengths or any(not (length > 0 and math.isfinite(length)) for length in lengths):
        raise ValueError(f"link lengths must be positive and finite, got {lengths}")
    lines = [f'<robot name="{name}">', '  <link name="base"/>']
    lines += [f'  <link name="link{k}"/>' for k in range(len(lengths))]
    lines.append('  <link name="end_effector"/>')
    parent, offset = "base", 0.0
    for k, length in enumerate(lengths):
        lines += [f'  <joint name="joint{k}" type="continuous">',
                  f'    <parent link="{parent}"/><child link="link{k}"/>',
                  f'    <origin xyz="{offset!r} 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>',
                  '  </joint>']
        parent, offset = f"link{k}", length
    lines += ['  <joint name="tip" type="fixed">',
              f'    <parent link="{parent}"/><child link="end_effector"/>',
              f'    <origin xyz="{offset!r} 0 0" rpy="0 0 0"/>',
              '  </joint>', '</robot>']
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class _PathJoint:
    """One joint of the root-to-end path: origin (xyz, rpy) in the parent link's frame."""

    name: str
    child: str
    revolute: bool
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    axis: tuple[float, float, float]


def _serial_path(urdf_text: str, end_link: str) -> tuple[str, list[_PathJoint]]:
    """Parse ``urdf_text`` and return (root link, joints from the root to ``end_link``).

    Raises ``ValueError`` for malformed XML, a missing end link, a link with two parents, a
    moving joint that is not on the root-to-end path (branches of fixed joints, e.g. sensor
    frames, are ignored), a path joint that is not revolute, continuous or fixed, or a mimic
    joint.
    """
    try:
        robot = URDF.from_xml_string(urdf_text)
    except Exception as err:  # the parser raises assorted types for malformed XML
        raise ValueError(f"could not parse the URDF: {err}") from err
    if end_link not in robot.link_map:
        raise ValueError(f"URDF has no link named {end_link!r}; links: {sorted(robot.link_map)}")
    parent_joint = {}
    for joint in robot.joints:
        if joint.child in parent_joint:
            raise ValueError(f"URDF is not a tree: link {joint.child!r} is the child of joints "
                             f"{parent_joint[joint.child].name!r} and {joint.name!r}")
        parent_joint[joint.child] = joint
    path, link = [], end_link
    while link in parent_joint:
        joint = parent_joint[link]
        if len(path) > len(robot.joints):
            raise ValueError(f"URDF has a kinematic loop through link {link!r}")
        path.append(joint)
        link = joint.parent
    root = link
    path.reverse()

    for joint in path:
        if joint.type not in _REVOLUTE_TYPES + ("fixed",):
            raise ValueError(f"joint {joint.name!r} is {joint.type}; the arm supports revolute, "
                             "continuous and fixed joints only")
        if joint.mimic is not None:
            raise ValueError(f"joint {joint.name!r} mimics another joint; mimic joints are not supported")
    # Fixed branches off the path (sensor frames, say) are harmless; moving ones mean the genotype
    # would not be the whole robot.
    on_path = {joint.name for joint in path}
    moving_off_path = [j.name for j in robot.joints if j.type != "fixed" and j.name not in on_path]
    if moving_off_path:
        raise ValueError(f"URDF is not a serial chain ending at {end_link!r}: joints {moving_off_path} "
                         f"move but are not between the root {root!r} and {end_link!r}")

    joints = []
    for joint in path:
        origin = joint.origin
        xyz = tuple(float(v) for v in (origin.xyz if origin is not None and origin.xyz is not None
                                       else (0.0, 0.0, 0.0)))
        rpy = tuple(float(v) for v in (origin.rpy if origin is not None and origin.rpy is not None
                                       else (0.0, 0.0, 0.0)))
        revolute = joint.type in _REVOLUTE_TYPES
        # URDF's default axis is x (pytorch-kinematics would default to z).
        axis = tuple(float(v) for v in (joint.axis if joint.axis is not None else (1.0, 0.0, 0.0)))
        if revolute and not math.hypot(*axis) > 0:
            raise ValueError(f"joint {joint.name!r} has a zero axis")
        if not all(math.isfinite(v) for v in xyz + rpy + axis):
            raise ValueError(f"joint {joint.name!r} has a non-finite origin or axis")
        joints.append(_PathJoint(joint.name, joint.child, revolute, xyz, rpy, axis))
    if not any(j.revolute for j in joints):
        raise ValueError(f"no revolute joint between the root {root!r} and {end_link!r}")
    return root, joints


def _origin_matrix(xyz, rpy) -> torch.Tensor:
    """``(4, 4)`` float64 transform of a URDF origin: ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    (cr, cp, cy), (sr, sp, sy) = [math.cos(a) for a in rpy], [math.sin(a) for a in rpy]
    return torch.tensor([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, xyz[0]],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, xyz[1]],
        [-sp, cp * sr, cp * cr, xyz[2]],
        [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)


def _workspace(joints: list[_PathJoint]) -> tuple[tuple[float, float], float, bool]:
    """(shoulder x-y, reach, planar) of a path, from its zero pose in float64.

    The shoulder is the first revolute joint's origin in the root frame. Between consecutive
    revolute joints (and from the last one to the end link) the chain is a rigid segment; the
    reach is the sum of the segments' lengths. The chain is planar when every revolute axis is
    +-z in the root frame at the zero pose (rotations about z keep the following axes along z,
    so it then holds in every pose); then only the segments' x-y lengths count, each segment
    can point anywhere in the plane, and the reach is the exact workspace radius. Otherwise it
    is an upper bound on the distance from the shoulder.
    """
    frame = torch.eye(4, dtype=torch.float64)
    points, planar = [], True
    for joint in joints:
        frame = frame @ _origin_matrix(joint.xyz, joint.rpy)
        if joint.revolute:
            axis = frame[:3, :3] @ torch.tensor(joint.axis, dtype=torch.float64)
            planar = planar and abs(abs(float(axis[2] / axis.norm())) - 1.0) < 1e-6
            points.append(frame[:3, 3].clone())
    points.append(frame[:3, 3])
    segments = torch.stack(points).diff(dim=0)
    reach = torch.linalg.vector_norm(segments[:, :2] if planar else segments, dim=1).sum()
    return (float(points[0][0]), float(points[0][1])), float(reach), planar


def _build_chain(root: str, joints: list[_PathJoint], device, dtype) -> pk.SerialChain:
    """A pytorch-kinematics SerialChain of ``joints``, built directly in ``dtype`` on ``device``
    (pytorch-kinematics' own URDF loader parses origins in float32 only)."""
    root_frame = pk.Frame(root, link=pk.Link(root), joint=pk.Joint(dtype=dtype, device=device))
    parent = root_frame
    for joint in joints:
        offset = pk.Transform3d(matrix=_origin_matrix(joint.xyz, joint.rpy).to(device=device, dtype=dtype))
        frame = pk.Frame(joint.child, link=pk.Link(joint.child), joint=pk.Joint(
            joint.name, offset=offset, joint_type="revolute" if joint.revolute else "fixed",
            axis=joint.axis, dtype=dtype, device=device))
        parent.children = [frame]
        parent = frame
    chain = pk.Chain(root_frame, dtype=dtype, device=device)
    return pk.SerialChain(chain, joints[-1].child, dtype=dtype, device=device)


def _matmul_4x4(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for broadcastable ``(..., 4, 4)`` operands, as a multiply and a sum."""
    return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)


def _fk_backend(gm: torch.fx.GraphModule, example_inputs):
    """torch.compile backend for the chain: inductor, after rewriting the (..., 4, 4) matmuls
    pytorch-kinematics composes transforms with into broadcast multiply-adds.

    Inductor would call an external bmm for each of them (one per chain level, 4x4 matrices on
    which BLAS is slow); as pointwise products it fuses the whole FK into one C++ kernel.
    """
    from torch._inductor.compile_fx import compile_fx

    def is_4x4(arg):
        value = arg.meta.get("example_value") if isinstance(arg, torch.fx.Node) else None
        return isinstance(value, torch.Tensor) and value.ndim >= 2 and tuple(value.shape[-2:]) == (4, 4)

    for node in gm.graph.nodes:
        if (node.op == "call_function" and node.target in (operator.matmul, torch.matmul)
                and len(node.args) == 2 and all(is_4x4(a) for a in node.args)):
            node.target = _matmul_4x4
    gm.recompile()
    return compile_fx(gm, example_inputs)


class _Kinematics:
    """The chain and the whole evaluation built on it, for one (device, dtype).

    ``run(angles)`` maps ``(B, n)`` angles to ``(positions (B, 3), fitness (B,), descriptors
    (B, 2), valid (B,))``; with ``compile_fk`` all of it is one compiled graph, which at small
    batches saves more in per-op overhead than the FK itself costs.
    """

    def __init__(self, root, joints, shoulder, reach: float, device, dtype, compile_fk: bool):
        self.chain = _build_chain(root, joints, device, dtype)
        self.end_index = self.chain.get_frame_indices(joints[-1].child).item()
        self.shoulder = torch.tensor(shoulder, device=device, dtype=dtype)
        self.inv_reach = 1.0 / reach
        eps = torch.finfo(dtype).eps
        # A stretched arm is exactly at its reach, but rounding puts some a few ulps beyond it,
        # off the grid's disk: the band up to 64 ulps out stays valid and is pulled 8 ulps inside
        # the edge, enough for 0.5 + offset / 2 to round back onto the disk.
        self.edge_low, self.edge_high, self.edge_radius = 1 - 8 * eps, 1 + 64 * eps, 1 - 8 * eps
        self.compiled = compile_fk
        self._compiled = (torch.compile(self._run, dynamic=False, fullgraph=True, backend=_fk_backend)
                          if compile_fk else None)

    def run(self, angles: torch.Tensor):
        if self._compiled is None:
            return self._run(angles)
        # One graph for all batch sizes: only the batch dimension is symbolic (the chain's sizes
        # stay constants), on a fresh tensor rather than a view, whose base size dynamo would
        # guard on. Sizes 0 and 1 are always specialised, so pad to 2.
        n = angles.shape[0]
        padded = angles.new_zeros((max(n, 2), angles.shape[1]))
        padded[:n] = angles
        torch._dynamo.mark_dynamic(padded, 0)
        return tuple(out[:n] for out in self._compiled(padded))

    def _run(self, angles: torch.Tensor):
        positions = self.chain.forward_kinematics_tensor(angles)[self.end_index, :, :3, 3]
        offset = (positions[:, :2] - self.shoulder) * self.inv_reach  # workspace -> unit disk
        norm = torch.linalg.vector_norm(offset, dim=1)
        edge = (norm > self.edge_low) & (norm <= self.edge_high)
        scale = torch.where(edge, self.edge_radius / norm, torch.ones_like(norm))
        descriptors = 0.5 + 0.5 * offset * scale[:, None]
        valid = norm <= self.edge_high  # also False for NaN (non-finite angles)
        fitness = -angles.std(dim=1, correction=0)
        return positions, fitness, descriptors, valid


class ArmTask:
    """Redundant arm: joint angles -> end-effector position (descriptor), -std(angles) (fitness).

    ``ArmTask()`` is the paper's arm: ``dof`` (default 8) links of length ``1/dof`` (reach 1),
    or ``link_lengths`` if given. ``ArmTask(urdf=text, end_link=name)`` (or ``from_urdf``) uses
    any serial revolute chain; ``dof``, if given, must match its number of revolute joints, and
    ``reach``, if given, replaces the chain's (ends beyond it are invalid). ``device`` and
    ``dtype`` only say where to build the first chain (so that URDF errors show at
    construction); evaluation follows its inputs, and each (device, dtype) seen gets its own
    chain, built once and reused.

    ``compile_fk=True`` evaluates through ``torch.compile`` (fitness and descriptor included in
    the graph): 4 to 7 times faster on CPU (docs/arm.md), for a one-off compile of several
    seconds per (device, dtype) at the first call; results differ from eager by float rounding.
    Batches are evaluated in chunks of ``chunk_size`` configurations, which keeps
    pytorch-kinematics' per-frame 4x4 intermediates in cache.
    """

    name = "arm"
    deterministic = True  # a configuration's outcome depends on it alone (eager; see __init__)

    synthetic_noise = PAPER_NOISE  # the paper's benchmark noise, added by the evaluator

    def __init__(self, dof: int | None = None, device=None, dtype: torch.dtype = torch.float32, *,
                 link_lengths=None, urdf: str | None = None, end_link: str | None = None,
                 reach: float | None = None, compile_fk: bool = False, chunk_size: int = 4096):
        if urdf is None:
            if end_link is not None:
                raise ValueError("end_link is only meaningful with urdf")
            if dof is None:
                dof = 8 if link_lengths is None else len(link_lengths)
            if int(dof) < 1:
                raise ValueError(f"dof must be a positive int, got {dof}")
            lengths = [1.0 / int(dof)] * int(dof) if link_lengths is None else list(link_lengths)
            if len(lengths) != int(dof):
                raise ValueError(f"dof={dof} does not match link_lengths={link_lengths}")
            self.link_lengths = tuple(float(length) for length in lengths)
            self.urdf, self.end_link = planar_arm_urdf(self.link_lengths), "end_effector"
        else:
            if end_link is None:
                raise ValueError("a URDF arm needs end_link, the link whose position is the descriptor")
            if link_lengths is not None:
                raise ValueError("link_lengths is only meaningful without urdf")
            self.link_lengths, self.urdf, self.end_link = None, str(urdf), str(end_link)
        if int(chunk_size) < 2:
            raise ValueError(f"chunk_size must be >= 2, got {chunk_size}")

        self._root, self._joints = _serial_path(self.urdf, self.end_link)
        self.joint_names = tuple(j.name for j in self._joints if j.revolute)
        shoulder, chain_reach, self.planar = _workspace(self._joints)
        if dof is not None and len(self.joint_names) != int(dof):
            raise ValueError(f"dof={dof} but the URDF chain has {len(self.joint_names)} revolute "
                             f"joints {self.joint_names}")
        if not self.planar:
            warnings.warn(f"the chain to {self.end_link!r} is not planar in the root's x-y plane: "
                          "its descriptor is the x-y projection of the end link", stacklevel=2)
        self.chain_reach = chain_reach
        self.reach = float(reach) if reach is not None else chain_reach
        if not (self.reach > 0 and math.isfinite(self.reach)):
            raise ValueError(f"reach must be positive and finite, got {self.reach} "
                             "(a chain whose links all lie along its axes has no planar reach)")
        self._user_reach = reach is not None
        self._shoulder = shoulder
        self.compile_fk = bool(compile_fk)
        # Compiled kernels may round a row differently in another batch size: no promise then.
        self.deterministic = not self.compile_fk
        self.chunk_size = int(chunk_size)

        self.genotype_dim = len(self.joint_names)
        self.descriptor_dim = 2
        self.fitness_range = (-3.5, 0.0)
        self.grid = PolarGrid()
        self._kinematics: dict = {}
        self._kinematics_for(torch.device(device) if device is not None else torch.device("cpu"),
                             _check_dtype(dtype))

    @classmethod
    def from_urdf(cls, path_or_string, end_link: str, **options) -> "ArmTask":
        """An arm from a URDF file path or URDF text (anything starting with ``<``)."""
        if isinstance(path_or_string, str) and path_or_string.lstrip().startswith("<"):
            text = path_or_string
        else:
            with open(os.fspath(path_or_string), encoding="utf-8") as f:
                text = f.read()
        return cls(urdf=text, end_link=end_link, **options)

    def __repr__(self) -> str:
        source = f"link_lengths={self.link_lengths}" if self.link_lengths else f"end_link={self.end_link!r}"
        return f"ArmTask(dof={self.genotype_dim}, {source}, reach={self.reach:g})"

    def config(self) -> dict:
        """JSON-able options that rebuild this task: ``ArmTask(**{k: v for k != 'name'})``."""
        config = {"name": self.name, "dof": self.genotype_dim}
        if self.link_lengths is not None:
            config["link_lengths"] = list(self.link_lengths)
        else:
            config.update(urdf=self.urdf, end_link=self.end_link)
        if self._user_reach:
            config["reach"] = self.reach
        config.update(compile_fk=self.compile_fk, chunk_size=self.chunk_size)
        return config

    def __getstate__(self):
        # Compiled functions do not pickle; chains are rebuilt on first use.
        state = self.__dict__.copy()
        state["_kinematics"] = {}
        return state

    def _kinematics_for(self, device: torch.device, dtype: torch.dtype) -> _Kinematics:
        key = (device, dtype)
        if key not in self._kinematics:
            self._kinematics[key] = _Kinematics(self._root, self._joints, self._shoulder, self.reach,
                                                device, dtype, self.compile_fk)
        return self._kinematics[key]

    def phenotype(self, genotypes: torch.Tensor) -> torch.Tensor:
        """``(B, dof)`` genotypes in [0, 1] -> ``(B, dof)`` joint angles in ``[-pi, pi]``."""
        self._check_batch(genotypes, "genotypes")
        return -math.pi + genotypes * (2 * math.pi)

    def end_positions(self, angles: torch.Tensor) -> torch.Tensor:
        """``(B, dof)`` joint angles -> ``(B, 3)`` end-link positions in the root frame, through
        the pytorch-kinematics chain for the angles' device and dtype."""
        return self._run(angles)[0]

    def evaluate(self, angles: torch.Tensor) -> Evaluation:
        """``(B, dof)`` joint angles -> raw fitness ``(B,)``, descriptors ``(B, 2)``, valid ``(B,)``.

        Invalid: descriptors off the grid's disk (the end link beyond ``reach``, possible only
        with a user-given ``reach`` smaller than the chain's) and non-finite angles.
        """
        _, fitness, descriptors, valid = self._run(angles)
        return Evaluation(fitness, descriptors, valid)

    def _run(self, angles: torch.Tensor):
        self._check_batch(angles, "angles")
        kin = self._kinematics_for(angles.device, angles.dtype)
        if angles.shape[0] == 0:
            return (angles.new_zeros((0, 3)), angles.new_zeros((0,)), angles.new_zeros((0, 2)),
                    torch.zeros(0, dtype=torch.bool, device=angles.device))
        with torch.no_grad():
            chunks = [kin.run(chunk) for chunk in angles.split(self.chunk_size)]
        if len(chunks) == 1:
            return chunks[0]
        return tuple(torch.cat(parts) for parts in zip(*chunks))

    def _check_batch(self, x, what: str) -> None:
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{what} must be a torch.Tensor, got {type(x).__name__}")
        if x.ndim != 2 or x.shape[1] != self.genotype_dim:
            raise ValueError(f"{what} must have shape (B, {self.genotype_dim}) for this "
                             f"{self.genotype_dim}-joint arm, got {tuple(x.shape)}")
        _check_dtype(x.dtype)


def _check_dtype(dtype: torch.dtype) -> torch.dtype:
    if dtype not in SUPPORTED_DTYPES:
        raise TypeError(f"the arm computes in float32 or float64, got {dtype}")
    return dtype
