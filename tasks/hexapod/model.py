"""Our description of the hexapod: the reference model's figures as a Python table, and a URDF
written from that table (for the DART backend; the torch backend reads the table directly).

All lengths in metres, masses in kg, inertias in kg m^2, angles in radians. The figures are
those of the reference model used by the paper (an 18-DoF hexapod, 3 revolute joints per leg:
hip yaw about z, hip pitch about +y, knee about -y). Two small irregularities of the
reference model are kept on purpose, because the paper's results were produced with them:
the hip yaw mounting angles of legs 0 and 3 differ from +-pi/4, +-3pi/4 by a few mrad, and
the hip link of leg 2 has its centre of mass rotated by 90 degrees about the leg axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

NUM_LEGS = 6
JOINTS_PER_LEG = 3
NUM_JOINTS = NUM_LEGS * JOINTS_PER_LEG


@dataclass(frozen=True)
class Link:
    """A rigid link: mass, centre of mass (link frame), inertia about the CoM (link axes,
    ``(ixx, iyy, izz, ixy, ixz, iyz)``), collision shapes ``(kind, size, offset)`` where kind
    is ``box`` (size = edge lengths) or ``sphere`` (size = (radius,))."""

    name: str
    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]
    shapes: tuple = ()
    com_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class HexapodModel:
    """Figures of the robot. ``hip_xy`` and ``hip_yaw`` place each leg's hip-yaw joint on the
    trunk; the femur joint sits ``hip_length`` along the hip link's x, the knee
    ``femur_length`` along the femur's x; the foot sphere is centred at ``foot_offset`` in
    the tibia frame."""

    trunk: Link = Link(
        "base_link", 0.6791, (0.0, 0.0, 0.0), (0.001854, 0.003218, 0.004888, 0.0, 0.0, 0.0),
        (("box", (0.228, 0.181, 0.042), (0.0, 0.0, 0.0)),))
    hip: Link = Link(
        "hip", 0.0199, (0.028, 0.0, 0.0), (6.158e-06, 5.830e-06, 5.830e-06, 0.0, 0.0, 0.0),
        (("box", (0.061, 0.041, 0.041), (0.028, 0.0, 0.0)),))
    femur: Link = Link(
        "femur", 0.1872, (0.0405, 0.0, 0.0), (3.154e-05, 1.896e-04, 1.972e-04, 0.0, 0.0, 0.0),
        (("box", (0.0835, 0.0424, 0.0285), (0.0405, 0.0, 0.0)),))
    tibia: Link = Link(
        "tibia", 0.0911, (0.039, 0.0, -0.03195), (1.668e-04, 1.605e-04, 2.741e-05, 0.0, 9.703e-06, 0.0),
        (("box", (0.026, 0.026, 0.158), (0.039, 0.0, -0.03195)),
         ("sphere", (0.025,), (0.039, 0.0, -0.11095))))
    # Leg 2's hip link: CoM at (0, 0.028, 0) with its inertia frame rolled by pi/2.
    hip_leg2: Link = Link(
        "hip", 0.0199, (0.0, 0.028, 0.0), (6.158e-06, 5.830e-06, 5.830e-06, 0.0, 0.0, 0.0),
        (("box", (0.061, 0.041, 0.041), (0.028, 0.0, 0.0)),), com_rpy=(math.pi / 2, 0.0, 0.0))
    hip_xy: tuple = ((0.093, -0.053), (0.0, -0.075), (-0.093, -0.053),
                     (-0.093, 0.053), (0.0, 0.075), (0.093, 0.053))
    hip_yaw: tuple = (-0.7864, -1.5708, -2.3562, 2.3516, 1.5708, 0.7854)
    hip_length: float = 0.056
    femur_length: float = 0.081
    foot_offset: tuple = (0.039, 0.0, -0.11095)
    foot_radius: float = 0.025
    # Joint axes in the parent link frame: hip yaw, hip pitch, knee.
    axes: tuple = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0))
    joint_lower: float = -math.pi / 2
    joint_upper: float = math.pi / 2
    velocity_limit: float = 5.0
    effort_limit: float = 4.0

    def leg_links(self, leg: int) -> tuple[Link, Link, Link]:
        return (self.hip_leg2 if leg == 2 else self.hip, self.femur, self.tibia)

    @property
    def total_mass(self) -> float:
        return self.trunk.mass + sum(link.mass for leg in range(NUM_LEGS) for link in self.leg_links(leg))

    def to_dict(self) -> dict:
        return {"total_mass": self.total_mass, "hip_yaw": list(self.hip_yaw),
                "hip_xy": [list(p) for p in self.hip_xy], "foot_radius": self.foot_radius}


def inertia_matrix(link: Link) -> np.ndarray:
    """``(3, 3)`` inertia about the CoM, in the link frame (the CoM frame's rotation applied)."""
    ixx, iyy, izz, ixy, ixz, iyz = link.inertia
    inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    rot = rpy_matrix(*link.com_rpy)
    return rot @ inertia @ rot.T


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _fmt(values) -> str:
    return " ".join(f"{v:.10g}" for v in values)


def _link_xml(name: str, link: Link) -> str:
    ixx, iyy, izz, ixy, ixz, iyz = link.inertia
    out = [f'  <link name="{name}">',
           f'    <inertial><origin xyz="{_fmt(link.com)}" rpy="{_fmt(link.com_rpy)}"/>'
           f'<mass value="{link.mass:.10g}"/>'
           f'<inertia ixx="{ixx:.10g}" iyy="{iyy:.10g}" izz="{izz:.10g}" ixy="{ixy:.10g}" '
           f'ixz="{ixz:.10g}" iyz="{iyz:.10g}"/></inertial>']
    for kind, size, offset in link.shapes:
        geometry = (f'<box size="{_fmt(size)}"/>' if kind == "box" else f'<sphere radius="{size[0]:.10g}"/>')
        for tag in ("visual", "collision"):
            out.append(f'    <{tag}><origin xyz="{_fmt(offset)}" rpy="0 0 0"/>'
                       f'<geometry>{geometry}</geometry></{tag}>')
    out.append("  </link>")
    return "\n".join(out)


def _joint_xml(name: str, parent: str, child: str, xyz, rpy, axis, model: HexapodModel) -> str:
    return (f'  <joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/><axis xyz="{_fmt(axis)}"/>'
            f'<limit lower="{model.joint_lower:.10g}" upper="{model.joint_upper:.10g}" '
            f'velocity="{model.velocity_limit:.10g}" effort="{model.effort_limit:.10g}"/>'
            f'<dynamics damping="0"/></joint>')


def joint_names() -> list[str]:
    """The 18 joint names in controller order: leg by leg, (hip yaw, hip pitch, knee)."""
    return [f"leg_{leg}_{j}" for leg in range(NUM_LEGS) for j in ("yaw", "pitch", "knee")]


def write_urdf(model: HexapodModel | None = None) -> str:
    """The robot as a URDF string (trunk ``base_link``; links ``leg_<l>_<1|2|3>``)."""
    model = model or HexapodModel()
    parts = ['<?xml version="1.0"?>', '<robot name="dgtorch_hexapod">', _link_xml("base_link", model.trunk)]
    for leg in range(NUM_LEGS):
        links = model.leg_links(leg)
        names = [f"leg_{leg}_{k}" for k in (1, 2, 3)]
        origins = [((*model.hip_xy[leg], 0.0), (0.0, 0.0, model.hip_yaw[leg])),
                   ((model.hip_length, 0.0, 0.0), (0.0, 0.0, 0.0)),
                   ((model.femur_length, 0.0, 0.0), (0.0, 0.0, 0.0))]
        parents = ["base_link"] + names[:2]
        for k, jname in enumerate(joint_names()[3 * leg:3 * leg + 3]):
            parts.append(_link_xml(names[k], links[k]))
            parts.append(_joint_xml(jname, parents[k], names[k], *origins[k], model.axes[k], model))
    parts.append("</robot>")
    return "\n".join(parts)


if __name__ == "__main__":
    print(write_urdf())
