"""One step of the torch simulator against one step of DART, from the same states.

    python -m studies.hexapod_dart.step_check
    python -m studies.hexapod_dart.step_check --relaxation-grid     # DART's rule: sweeps x over-relaxation
    python -m studies.hexapod_dart.step_check --relaxation-grid --sweeps 10 --factors 1.3 --pivots 40

Whole runs of this robot part fast (docs/hexapod_validation.md, "Cross-check"), so a difference in
the final positions does not say which modelling choice causes it. Here chaos is taken
out: DART runs a few controllers (standing, tripod gaits, turning gaits, random ones); at
every ``--every``-th step its state (base frame, joint positions, all velocities), the
joint targets and its contact impulses of the step before are handed to the torch
simulator, which takes one step from there. Compared with DART's own next step: the base's
linear and angular velocity, the joint velocities, and each foot's contact impulse
(DART's contact forces times dt, summed over the points of a foot; world x, y, z).

States are labelled ``standing`` (the standing controller), ``sliding`` (a foot on the
floor moving > 2 cm/s along it in DART's next step), ``turning`` (base yaw rate > 0.3
rad/s) or ``walking``. Writes ``hexapod_step_check.json`` and ``hexapod_step_check.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os

import numpy as np
import torch

from studies.hexapod_dart import RESULTS
from tasks.hexapod.controller import joint_target_table
from tasks.hexapod.gaits import hand_made

GRID_SWEEPS = (12, 15, 18, 20, 25, 30)     # relaxation_grid's default sweep counts
GRID_FACTORS = (1.0, 1.2, 1.3, 1.4, 1.5)   # and over-relaxation factors
GAITS = ("standing", "tripod_forward", "tripod_backward", "tripod_left", "tripod_right")
FEET = tuple(f"leg_{leg}_3" for leg in range(6))


def dart_states(params: np.ndarray, every: int = 5, **dart_options) -> dict[str, np.ndarray]:
    """Run DART on ``(N, 36)`` controllers and keep every ``every``-th step (from step 1):
    ``rot (S, 3, 3)``, ``pos (S, 3)``, ``q (S, 18)``, ``v (S, 24)`` before the step, its joint
    ``targets (S, 18)``, the contact impulses of the step before (``warm (S, 6, 3)``) and of
    this step (``impulse (S, 6, 3)``), the velocities after it (``v_next (S, 24)``), foot
    velocities after it (``foot_speed (S, 6)`` along the floor, NaN off it), the contact
    points of each foot (``points (S, 6)``), the number of contacts that are not a foot
    sphere's (``other (S,)``) and the ``controller (S,)`` and ``step (S,)`` of each."""
    from tasks.hexapod.dart_sim import DartSimulator

    sim = DartSimulator(**dart_options)
    tables = joint_target_table(torch.as_tensor(params, dtype=torch.float64)).numpy()
    rows = {key: [] for key in ("rot", "pos", "q", "v", "targets", "warm", "impulse", "v_next", "foot_speed",
                                "points", "other", "controller", "step")}
    for n, table in enumerate(tables):
        sim.reset()
        command, warm = np.zeros(sim.num_dofs), np.zeros((6, 3))
        for k in range(len(sim.schedule)):
            frame = sim.robot.getBodyNode(0).getWorldTransform().matrix().copy()
            q, v = sim.robot.getPositions()[6:].copy(), sim.robot.getVelocities().copy()
            target = table[int(math.floor(100 * sim.world.getTime())) % 100]
            limit = sim.model.velocity_limit
            command[6:] = np.clip((target - q) / (math.pi * sim.dt), -limit, limit)
            sim.robot.setCommands(command)
            sim.world.step()
            impulse, points, other = _contact_impulses(sim)
            if k % every == 1 % every and k > 0:
                for key, value in (("rot", frame[:3, :3]), ("pos", frame[:3, 3]), ("q", q), ("v", v),
                                   ("targets", target), ("warm", warm), ("impulse", impulse),
                                   ("v_next", sim.robot.getVelocities().copy()),
                                   ("foot_speed", _foot_speeds(sim, impulse)), ("points", points), ("other", other),
                                   ("controller", n), ("step", k)):
                    rows[key].append(value)
            warm = impulse
    return {key: np.array(value) for key, value in rows.items()}


def _contact_impulses(sim) -> tuple[np.ndarray, np.ndarray, int]:
    """This step's contact impulses per foot sphere ``(6, 3)`` (N s, world axes), its
    contact points per foot ``(6,)`` and the number of contacts on any other shape of the
    robot."""
    result = sim.world.getLastCollisionResult()
    impulse, points, other = np.zeros((6, 3)), np.zeros(6, dtype=np.int64), 0
    for i in range(result.getNumContacts()):
        contact = result.getContact(i)
        names = [contact.collisionObject1.getShapeFrame().getName(), contact.collisionObject2.getShapeFrame().getName()]
        robot_shape = next((name for name in names if name.startswith("leg_") or name.startswith("base")), names[0])
        sign = 1.0 if robot_shape == names[0] else -1.0  # DART's force acts on the first object
        body = robot_shape.rsplit("_ShapeNode", 1)[0]
        foot = FEET.index(body) if body in FEET and _is_sphere(sim, robot_shape) else None
        if foot is None:
            other += 1
        else:
            impulse[foot] += sign * np.asarray(contact.force) * sim.dt
            points[foot] += 1
    return impulse, points, other


def _is_sphere(sim, shape_name: str) -> bool:
    body = sim.robot.getBodyNode(shape_name.rsplit("_ShapeNode", 1)[0])
    node = next(body.getShapeNode(i) for i in range(body.getNumShapeNodes())
                if body.getShapeNode(i).getName() == shape_name)
    return node.getShape().getType() == "SphereShape"


def _foot_speeds(sim, impulse: np.ndarray) -> np.ndarray:
    """``(6,)`` speed along the floor of the lowest point of each foot sphere in contact
    (normal impulse > 0), NaN for the others."""
    radius = sim.model.foot_radius
    speeds = np.full(6, np.nan)
    for foot, name in enumerate(FEET):
        if impulse[foot, 2] <= 0:
            continue
        body = sim.robot.getBodyNode(name)
        world = body.getWorldTransform().matrix()
        centre = world[:3, :3] @ np.asarray(sim.model.foot_offset) + world[:3, 3]
        local = np.linalg.inv(world) @ np.r_[centre - [0.0, 0.0, radius], 1.0]
        speeds[foot] = float(np.linalg.norm(body.getLinearVelocity(local[:3])[:2]))
    return speeds


def labels(states: dict[str, np.ndarray], standing: int | None) -> np.ndarray:
    """A label per state (module docstring)."""
    sliding = np.nan_to_num(states["foot_speed"], nan=0.0).max(1) > 0.02
    turning = np.abs(states["v_next"][:, 2]) > 0.3  # DART's FreeJoint: angular velocity first
    out = np.where(sliding, "sliding", np.where(turning, "turning", "walking")).astype("<U8")
    if standing is not None:
        out[states["controller"] == standing] = "standing"
    return out


def torch_step(states: dict[str, np.ndarray], warm_start: bool = True, sim=None,
               **options) -> tuple[np.ndarray, np.ndarray]:
    """One torch step (float64) from each DART state: velocities ``(S, 24)`` and contact
    impulses ``(S, 6, 3)`` after it, by ``sim`` (a ``TorchHexapodSimulator``) or one made
    with ``options``."""
    from tasks.hexapod.torch_sim import TorchHexapodSimulator

    sim = sim if sim is not None else TorchHexapodSimulator(**{"contact": "coulomb", **options})
    t = lambda key: torch.as_tensor(states[key], dtype=torch.float64)  # noqa: E731
    (_, _, _, v), impulse = sim.step((t("rot"), t("pos"), t("q"), t("v")), t("targets"),
                                     t("warm") if warm_start else None)
    return v.numpy(), impulse.numpy()


def differences(states: dict[str, np.ndarray], v: np.ndarray, impulse: np.ndarray) -> dict[str, np.ndarray]:
    """Per state ``(S,)``: |difference| of the base's linear velocity (m/s) and angular
    velocity (rad/s), the RMS joint-velocity difference (rad/s), and |difference| of the
    feet's summed normal impulse and of their tangential impulses (N s, summed over feet)."""
    dart_v, dart_impulse = states["v_next"], states["impulse"]
    return {"base_linear": np.linalg.norm(v[:, 3:6] - dart_v[:, 3:6], axis=1),
            "base_angular": np.linalg.norm(v[:, :3] - dart_v[:, :3], axis=1),
            "joints_rms": np.sqrt(((v[:, 6:] - dart_v[:, 6:]) ** 2).mean(1)),
            "normal": np.abs(impulse[..., 2].sum(-1) - dart_impulse[..., 2].sum(-1)),
            "tangential": np.linalg.norm(impulse[..., :2] - dart_impulse[..., :2], axis=-1).sum(-1)}


def friction_ratio(states: dict[str, np.ndarray]) -> np.ndarray:
    """DART's friction impulse over its normal impulse, per foot pushing on the floor
    (Coulomb with DART's mu = 1 keeps it <= 1 on a cone, <= sqrt(2) on its box)."""
    impulse = states["impulse"]
    on = impulse[..., 2] > 1e-9
    return np.linalg.norm(impulse[..., :2], axis=-1)[on] / impulse[..., 2][on]


# name -> (torch simulator options over the coulomb model, the default when they were measured;
# warm start from DART's impulses)
SETTINGS = {
    "default (mu 0.6, 6 sweeps)": ({}, True),
    "mu 1.0 (DART's)": ({"friction": 1.0}, True),
    "mu 1.0, 200 sweeps": ({"friction": 1.0, "iterations": 200}, True),
    "mu 0.6, cold start": ({}, False),
    "DART's friction rule, mu 1.0": ({"friction": 1.0, "friction_rule": "dart"}, True),
    "DART's friction rule, mu 1.0, 15 sweeps": ({"friction": 1.0, "friction_rule": "dart", "iterations": 15}, True),
    "DART's friction rule, mu 1.0, 50 sweeps": ({"friction": 1.0, "friction_rule": "dart", "iterations": 50}, True),
    "DART's friction rule, mu 1.0, 200 sweeps": ({"friction": 1.0, "friction_rule": "dart", "iterations": 200}, True),
    "DART's friction rule, mu 1.0, 20 sweeps, SOR 1.3": (
        {"friction": 1.0, "friction_rule": "dart", "iterations": 20, "relaxation": 1.3}, True),
    "DART's friction rule, mu 1.0, 25 sweeps, SOR 1.3": (
        {"friction": 1.0, "friction_rule": "dart", "iterations": 25, "relaxation": 1.3}, True),
}


def controllers(n_random: int, seed: int) -> np.ndarray:
    """The hand-made gaits (``GAITS`` order) and ``n_random`` random controllers, (G + n, 36)."""
    gaits = hand_made()
    return np.concatenate([np.stack([gaits[name] for name in GAITS]),
                           np.round(np.random.default_rng(seed).random((n_random, 36)), 3)])


def run(n_random: int = 8, every: int = 5, seed: int = 0, out: str | None = RESULTS) -> dict:
    """DART states of the hand-made gaits and ``n_random`` random controllers, one torch
    step from each under every ``SETTINGS`` entry; the report (also written to ``out``)."""
    states = dart_states(controllers(n_random, seed), every)
    kinds = labels(states, GAITS.index("standing"))
    ratio = friction_ratio(states)
    report = {"controllers": list(GAITS) + [f"random {i}" for i in range(n_random)], "every": every, "seed": seed,
              "states": {str(kind): int((kinds == kind).sum()) for kind in np.unique(kinds)},
              "other_contacts": int(states["other"].sum()),
              "points_per_foot": {str(k): int((states["points"] == k).sum()) for k in range(1, 5)},
              "dart_friction_over_normal": {"median": float(np.median(ratio)), "p90": float(np.quantile(ratio, 0.9)),
                                            "above_1": float((ratio > 1.0).mean()),
                                            "above_sqrt2": float((ratio > 2 ** 0.5 + 1e-9).mean())},
              "settings": {}}
    for name, (options, warm) in SETTINGS.items():
        diff = differences(states, *torch_step(states, warm, **options))
        report["settings"][name] = {kind: summary(diff, kinds == kind) for kind in report["states"]}
    if out:
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "hexapod_step_check.json"), "w") as f:
            json.dump(report, f, indent=2)
        with open(os.path.join(out, "hexapod_step_check.md"), "w") as f:
            f.write(markdown(report))
    return report


def relaxation_grid(n_random: int = 8, every: int = 5, seed: int = 0, sweeps=GRID_SWEEPS,
                    factors=GRID_FACTORS, pivots: int = 0) -> str:
    """DART's friction rule (mu 1.0) at each number of ``sweeps`` and over-relaxation factor
    (the sweeps finished by at most ``pivots`` pivoting solves, 0: none) on the states of
    ``run``: a markdown table of the 90th / 99th percentile of the base's linear-velocity
    difference (mm/s) over the states that are not standing; with ``pivots``, the shares of
    the contact problems solved at the first solve and not solved."""
    from tasks.hexapod.torch_sim import TorchHexapodSimulator

    states = dart_states(controllers(n_random, seed), every)
    moving = labels(states, GAITS.index("standing")) != "standing"
    lines = ["| sweeps | " + " | ".join(f"relaxation {w}" for w in factors) + " |", "|---|" + "---|" * len(factors)]
    for count in sweeps:
        cells = []
        for factor in factors:
            sim = TorchHexapodSimulator(contact="dart", iterations=count, relaxation=factor, pivots=pivots)
            diff = differences(states, *torch_step(states, sim=sim))["base_linear"][moving]
            cells.append(f"{1e3 * np.quantile(diff, 0.9):.2f} / {1e3 * np.quantile(diff, 0.99):.1f}")
            if pivots:
                counts = sim.pivoting_counts
                cells[-1] += (f" ({100 * counts['first_solve'] / counts['problems']:.1f} % at the first solve, "
                              f"{100 * counts['not_solved'] / counts['problems']:.1f} % not solved)")
        lines.append(f"| {count} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summary(diff: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, float]:
    """Median (and 90th percentile of the base's linear velocity) over ``rows``."""
    out = {key: float(np.median(value[rows])) for key, value in diff.items()}
    out["base_linear_p90"] = float(np.quantile(diff["base_linear"][rows], 0.9))
    return out


def markdown(report: dict) -> str:
    ratio = report["dart_friction_over_normal"]
    lines = ["# One torch step against one DART step, from DART's states", "",
             f"`python -m studies.hexapod_dart.step_check --every {report['every']}`: "
             + ", ".join(f"{count} {kind}" for kind, count in report["states"].items())
             + f" states; {report['other_contacts']} contacts on a shape other than a foot sphere; feet with "
             + ", ".join(f"{k} point{'s' * (k != '1')}: {n}" for k, n in report["points_per_foot"].items() if n)
             + ". Medians per state (base linear velocity: median / 90th percentile): |difference| of the base's "
             "linear velocity (mm/s) and angular velocity (mrad/s), RMS joint-velocity difference (mrad/s), "
             "|difference| of the summed normal impulse and of the tangential impulses (mN s).", "",
             "| setting | state | base linear | base angular | joints | normal | tangential |",
             "|---|---|---|---|---|---|---|"]
    for name, kinds in report["settings"].items():
        for kind, f in kinds.items():
            lines.append(f"| {name} | {kind} | {1e3 * f['base_linear']:.1f} / {1e3 * f['base_linear_p90']:.1f} | "
                         f"{1e3 * f['base_angular']:.1f} | {1e3 * f['joints_rms']:.1f} | {1e3 * f['normal']:.1f} | "
                         f"{1e3 * f['tangential']:.1f} |")
    lines += ["", f"DART's friction impulse over its normal impulse, per foot pushing on the floor: median "
              f"{ratio['median']:.2f}, 90th percentile {ratio['p90']:.2f}; above 1 for {100 * ratio['above_1']:.0f} %, "
              f"above sqrt(2) (outside the friction box of mu = 1) for {100 * ratio['above_sqrt2']:.0f} %.", ""]
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--random", type=int, default=8, help="random controllers beside the hand-made gaits")
    parser.add_argument("--every", type=int, default=5, help="keep every N-th step of each DART run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=RESULTS)
    parser.add_argument("--relaxation-grid", action="store_true",
                        help="only print DART's rule's step error per number of sweeps and relaxation factor")
    parser.add_argument("--sweeps", type=int, nargs="+", default=list(GRID_SWEEPS), help="--relaxation-grid")
    parser.add_argument("--factors", type=float, nargs="+", default=list(GRID_FACTORS), help="--relaxation-grid")
    parser.add_argument("--pivots", type=int, default=0,
                        help="--relaxation-grid: finish the sweeps by at most this many pivoting solves")
    args = parser.parse_args(argv)
    if args.relaxation_grid:
        print(relaxation_grid(args.random, args.every, args.seed, args.sweeps, args.factors, args.pivots))
        return
    print(markdown(run(args.random, args.every, args.seed, args.out)))


if __name__ == "__main__":
    main()
