"""``TorchHexapodSimulator``: the hexapod's batched torch simulator, on any device.

It runs the time step of ``torch_step.py`` (``HexapodStep``, DART's time stepping
re-implemented) over the control schedule of each controller, for a whole batch at once,
under a contact model of ``contact.py`` (default ``dart-pivoting``, the closest to DART:
docs/hexapod.md). One formulation, two ways to run it: the step's functions as they are
(eager) or, with ``compile=True``, through torch.compile (``torch_compiled.py`` only marks
the batch dynamic and pads it). It does not reproduce DART's Dantzig pivoting order nor
Bullet's cached multi-point contacts, so individual trajectories drift apart (docs/hexapod_validation.md
measures how far, against a DART ensemble). ``TorchPool`` runs it in worker processes. The
public state (``initial_state``, ``simulate``) is batch-first.
"""

from __future__ import annotations

import numpy as np
import torch

from tasks.hexapod.contact import DEFAULT_CONTACT, contact_settings
from tasks.hexapod.controller import check_params, control_schedule, joint_target_table
from tasks.hexapod.model import NUM_LEGS, HexapodModel, inertia_matrix
from tasks.hexapod.pivoting import solve_box_lcp
from tasks.hexapod.pool import SimulatorPool
from tasks.hexapod.torch_step import (
    FRICTION_RULES,
    NDOF,
    ContactProblem,
    Dynamics,
    HexapodStep,
    batch_first,
    batch_last,
    pad_batch,
)

COMPILED_CHUNK = 1024


class TorchHexapodSimulator:
    """``run(params)``: ``(B, 36)`` controller parameters in [0, 1] -> ``(B, 7)`` final base
    pose ``(x, y, z, yaw, roll, pitch, 0)`` in the initial base frame (the columns of
    ``DartSimulator.run``), on the device of ``params`` and in its floating dtype.

    ``contact``: the contact model, a name of ``contact.CONTACT_MODELS`` (default
    ``dart-pivoting``, the closest to DART); ``friction``, ``friction_rule``, ``iterations``,
    ``relaxation`` and ``pivots``, when given, override its settings.
    ``compute_dtype``: dtype used inside (default: the input's; float32 and float64 final
    poses agree to ~3e-5 m). ``iterations``: Gauss-Seidel sweeps over the contacts per
    active-set pass; ``passes``: active-set passes over the joint rows; ``chunk``: largest
    batch simulated at once; ``compile``: run the step's functions through torch.compile.
    ``friction_rule``: ``"coulomb"`` bounds each foot's friction by ``friction`` times its
    normal impulse in the solution; ``"dart"`` by ``friction`` times its normal impulse in
    the same step solved without friction (joints included), as DART's Dantzig solver does
    (it sets the bounds of the friction rows when it reaches them, after every other row:
    docs/hexapod_validation.md, "One step against DART"). It solves each step twice; the frictionless
    solve sweeps the normal rows only after its first sweep (which drops the warm start's
    friction), and its normal impulses are the warm start of the step proper.
    ``relaxation``: successive over-relaxation
    factor of the sweeps, in (0, 2) (1: plain Gauss-Seidel; docs/hexapod_validation.md, "Faster
    convergence"). ``pivots``: under DART's rule, after the sweeps, solve each contact problem
    exactly by principal pivoting (``pivoting.py``; at most ``pivots`` linear solves,
    0: off, the sweeps' impulses as they are); ``pivoting_counts`` adds up, over this
    simulator's steps, the contact problems pivoted, those solved at the first solve and
    those not solved (which keep the sweeps' impulses).
    """

    def __init__(self, model: HexapodModel | None = None, dt: float = 0.02, duration: float = 3.0,
                 start_height: float = 0.15, contact: str = DEFAULT_CONTACT, friction: float | None = None,
                 iterations: int | None = None, passes: int = 4, erp: float = 0.01, max_erv: float = 1e-3,
                 chunk: int | None = None, compute_dtype: torch.dtype | None = None,
                 velocity_limit_rows: bool = True, compile: bool = False, friction_rule: str | None = None,
                 relaxation: float | None = None, pivots: int | None = None):
        settings = contact_settings(contact, friction=friction, friction_rule=friction_rule, iterations=iterations,
                                    relaxation=relaxation, pivots=pivots)
        friction, friction_rule, iterations = settings["friction"], settings["friction_rule"], settings["iterations"]
        relaxation, pivots = settings["relaxation"], settings["pivots"]
        self.contact = contact
        if friction_rule not in FRICTION_RULES:
            raise ValueError(f"friction_rule must be one of {FRICTION_RULES}, got {friction_rule!r}")
        if not 0.0 < float(relaxation) < 2.0:
            raise ValueError(f"relaxation must be in (0, 2) (Gauss-Seidel converges there), got {relaxation}")
        if int(pivots) < 0 or (int(pivots) > 0 and friction_rule != "dart"):
            raise ValueError(f"pivots must be >= 0, and > 0 only with friction_rule='dart' (the rule under "
                             f"which the contact problem is a box LCP), got {pivots} with {friction_rule!r}")
        self.friction_rule, self.relaxation, self.pivots = friction_rule, float(relaxation), int(pivots)
        self.pivoting_counts = {"problems": 0, "first_solve": 0, "not_solved": 0}
        self.model = model or HexapodModel()
        self.dt, self.duration, self.start_height = float(dt), float(duration), float(start_height)
        self.friction, self.iterations, self.passes = float(friction), int(iterations), int(passes)
        # Compiled kernels are fastest on chunks that stay in cache, eager ones on large
        # chunks (docs/hexapod_performance.md, "Compiled step").
        chunk = chunk if chunk is not None else (COMPILED_CHUNK if compile else 4096)
        self.erp, self.max_erv, self.chunk = float(erp), float(max_erv), int(chunk)
        self.compute_dtype = compute_dtype
        self.velocity_limit_rows = bool(velocity_limit_rows)
        self.schedule = control_schedule(self.dt, self.duration)
        model = self.model
        links = [model.leg_links(leg) for leg in range(NUM_LEGS)]
        self._masses = torch.tensor([[link.mass for link in leg] for leg in links], dtype=torch.float64)
        self._coms = torch.tensor([[link.com for link in leg] for leg in links], dtype=torch.float64)
        self._inertias = torch.tensor(np.array([[inertia_matrix(link) for link in leg] for leg in links]),
                                      dtype=torch.float64)
        self._trunk_inertia = torch.tensor(inertia_matrix(model.trunk), dtype=torch.float64)
        self._hip_xy = torch.tensor(model.hip_xy, dtype=torch.float64)
        self._hip_yaw = torch.tensor(model.hip_yaw, dtype=torch.float64)
        self._cache = {}
        self.compile = bool(compile)
        self._kernel_set = None

    def config(self) -> dict:
        return {"contact": self.contact, "friction": self.friction, "iterations": self.iterations,
                "passes": self.passes, "erp": self.erp, "max_erv": self.max_erv,
                "velocity_limit_rows": self.velocity_limit_rows,
                "compute_dtype": str(self.compute_dtype).replace("torch.", "") if self.compute_dtype else None,
                "compile": self.compile, "friction_rule": self.friction_rule, "relaxation": self.relaxation,
                "pivots": self.pivots}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_kernel_set"] = None          # compiled functions do not pickle; rebuilt on use
        return state

    @property
    def _kernels(self):
        """The step's functions: ``HexapodStep`` itself, or the same functions compiled."""
        if self._kernel_set is None:
            step = HexapodStep(self)
            if self.compile:
                from tasks.hexapod.torch_compiled import CompiledStep
                step = CompiledStep(step)
            self._kernel_set = step
        return self._kernel_set

    def _consts(self, dtype, dev):
        """The model's arrays in ``dtype`` on ``dev`` (cached): per leg and link ``masses``
        (6, 3), ``coms`` (6, 3, 3), ``inertias`` (6, 3, 3, 3); ``trunk_inertia`` (3, 3),
        ``hip_xy`` (6, 2), ``hip_yaw`` (6,), and the legs' total ``leg_mass`` (a float)."""
        key = (dtype, dev)
        if key not in self._cache:
            self._cache[key] = {name: getattr(self, "_" + name).to(dev, dtype) for name in
                                ("masses", "coms", "inertias", "trunk_inertia", "hip_xy", "hip_yaw")}
            self._cache[key]["leg_mass"] = float(self._cache[key]["masses"].sum())
        return self._cache[key]

    def dynamics(self, rot, pos, q, v) -> Dynamics:
        """``Dynamics`` (batch-last blocks) at the batch-first state of ``simulate``: base pose
        (rot (B, 3, 3), pos (B, 3)), joints q (B, 18) and velocities v (B, 24), world frame."""
        return HexapodStep(self).dynamics(*(batch_last(x) for x in (rot, pos, q, v)))

    # ---- simulation -----------------------------------------------------------------------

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
        """``(B, 100, 18)`` joint target table -> ``(B, 7)`` final pose and the final state
        (as ``initial_state``, batch-first); ``state``/``start``/``steps`` run part of the
        schedule from a given state."""
        batch, dtype, dev = table.shape[0], table.dtype, table.device
        state = state if state is not None else self.initial_state(batch, dtype, dev)
        kernels = self._kernels
        padded = kernels.padded(batch)
        table, *state = pad_batch(padded, table, *state)
        self._consts(dtype, dev)   # filled outside the compiled functions
        targets = table.permute(1, 2, 0).contiguous()                       # (samples, 18, B)
        rot, pos, q, v = (batch_last(x) for x in state)                    # (3, 3, B), (3, B), (18, B), (24, B)
        impulse = torch.zeros(18, padded, dtype=dtype, device=dev)
        end = len(self.schedule) if steps is None else start + steps
        for k in range(start, end):
            rot, pos, q, v, impulse = self._step(kernels, rot, pos, q, v, impulse, targets[self.schedule[k]])
        rot, pos, q, v = (batch_first(x)[:batch].contiguous() for x in (rot, pos, q, v))
        yaw = torch.atan2(-rot[:, 0, 1], rot[:, 0, 0])
        roll = torch.atan2(-rot[:, 1, 2], rot[:, 2, 2])
        pitch = torch.asin(torch.clamp(rot[:, 0, 2], -1.0, 1.0))
        pose = torch.stack([pos[:, 0], pos[:, 1], pos[:, 2], yaw, roll, pitch, torch.zeros_like(yaw)], 1)
        return pose, (rot, pos, q, v)

    def step(self, state: tuple, targets: torch.Tensor,
             impulse: torch.Tensor | None = None) -> tuple[tuple, torch.Tensor]:
        """One time step of every controller from ``state`` (as ``initial_state``,
        batch-first) towards joint ``targets (B, 18)``, warm-started from the previous step's
        contact impulses ``impulse (B, 6, 3)`` (per foot, world x, y, z in N s; None: zero,
        as at the start of ``simulate``). Returns the next state and this step's contact
        impulses ``(B, 6, 3)``: the step-level view that ``studies.hexapod_dart.step_check`` compares
        with DART's."""
        batch, dtype, dev = targets.shape[0], targets.dtype, targets.device
        if targets.shape != (batch, 18) or len(state) != 4 or any(x.shape[0] != batch for x in state):
            raise ValueError(f"targets must be (B, 18) and state four tensors of batch B, got "
                             f"{tuple(targets.shape)} and {[tuple(x.shape) for x in state]}")
        impulse = torch.zeros(batch, 6, 3, dtype=dtype, device=dev) if impulse is None else impulse
        kernels = self._kernels
        padded = kernels.padded(batch)
        targets, impulse, *state = pad_batch(padded, targets, impulse, *state)
        self._consts(dtype, dev)   # filled outside the compiled functions
        rot, pos, q, v = (batch_last(x.to(dtype)) for x in state)
        *after, impulse = self._step(kernels, rot, pos, q, v, impulse.reshape(padded, 18).t().contiguous(),
                                     targets.t().contiguous())
        next_state = tuple(batch_first(x)[:batch].contiguous() for x in after)
        return next_state, impulse.t()[:batch].reshape(batch, 6, 3).contiguous()

    def _step(self, kernels, rot, pos, q, v, impulse, targets):
        """One DART step for the batch (batch-last state, contact impulses (18, B) of the
        previous step as warm start, joint targets (18, B)) with ``kernels`` (``HexapodStep``
        or its compiled form). Under ``friction_rule="dart"`` the step is first solved
        without friction (joints and normal impulses, as DART's Dantzig solver does before it
        reaches the friction rows), and each foot's friction is then bounded by ``friction``
        times that normal impulse; the step proper starts from those normal impulses (DART's
        solver reaches the friction rows with them) and the previous step's friction."""
        ctx, held, fixed, algebra, problem = kernels.front(rot, pos, q, v, impulse, targets)
        normals = None
        if self.friction_rule == "dart":
            zero = torch.zeros(NUM_LEGS, impulse.shape[1], dtype=impulse.dtype, device=impulse.device)
            normals = self._passes(kernels, ctx, held, fixed, algebra, problem, zero, frictionless=True)[2][2::3]
            warm = torch.stack([impulse[0::3], impulse[1::3], normals], 1).reshape(impulse.shape)
            problem = kernels.warm_start(ctx, problem, warm)
        v_b, v_q, impulse = self._passes(kernels, ctx, held, fixed, algebra, problem, normals)
        return (*kernels.integrate(rot, pos, q, v_b, v_q), impulse)

    def _passes(self, kernels, ctx, held, fixed, algebra, problem, normals, frictionless: bool = False):
        """The active-set passes from the first pass's set-up (``front``): base (6, B) and
        joint (6, 3, B) velocities and contact impulses (18, B). Friction is bounded by
        ``friction`` times each foot's normal impulse in the solution (``normals`` None) or
        in ``normals`` (6, B); ``frictionless``: ``normals`` are zeros. The first pass (all
        joints held) runs on the whole batch; the later ones only on the controllers whose
        active set changed in the pass before: a controller's set-up (and so its trajectory)
        does not depend on the others."""
        impulse = self._sweeps(kernels, problem, normals, frictionless)
        v_b, v_q, held, fixed, changed = kernels.pass_finish(ctx, held, fixed, algebra, impulse,
                                                             self.passes == 1, True)
        rows = torch.nonzero(changed)[:, 0] if self.passes > 1 else changed[:0]   # in the batch
        local = rows                                                              # in the last pass's subset
        sub_ctx, sub_held, sub_fixed, sub_impulse, sub_normals = ctx, held, fixed, impulse, normals
        for attempt in range(1, self.passes):
            count = rows.numel()
            if count == 0:
                break
            last = attempt == self.passes - 1
            picked = kernels.pad_rows(local)
            sub_ctx, sub_held, sub_fixed, sub_impulse = kernels.gather(sub_ctx, sub_held, sub_fixed, sub_impulse,
                                                                       picked)
            sub_normals = None if normals is None else sub_normals[:, picked]
            algebra, problem = kernels.pass_setup(sub_ctx, sub_held, sub_fixed, sub_impulse)
            sub_impulse = self._sweeps(kernels, problem, sub_normals, frictionless)
            sub_vb, sub_vq, sub_held, sub_fixed, again = kernels.pass_finish(
                sub_ctx, sub_held, sub_fixed, algebra, sub_impulse, last, False)
            v_b = v_b.index_copy(-1, rows, sub_vb[..., :count])
            v_q = v_q.index_copy(-1, rows, sub_vq[..., :count])
            impulse = impulse.index_copy(1, rows, sub_impulse[:, :count])
            if not last:
                local = torch.nonzero(again[:count])[:, 0]
                rows = rows[local]
        return v_b, v_q, impulse

    def _sweeps(self, kernels, problem: ContactProblem, normals=None, frictionless: bool = False) -> torch.Tensor:
        """``iterations`` Gauss-Seidel sweeps, friction within ``friction`` times the normal
        impulses ``normals`` (6, B) if given; the final contact impulses (18, B).
        ``frictionless`` (``normals`` zeros): after the first sweep has set every friction
        impulse to zero, the sweeps of the normal rows alone give the same impulses."""
        vel, impulse = problem.vel, problem.impulse
        bounds = None if normals is None else [self.friction * normals[foot] for foot in range(NUM_LEGS)]
        for sweep in range(self.iterations):
            vel, impulse = kernels.sweep(problem.delassus_t, vel, impulse, problem.goal, problem.inv_diag, bounds,
                                         frictionless and sweep > 0)
        if self.pivots and normals is not None:
            impulse = self._pivot(problem, impulse, normals, frictionless)
        return impulse

    def _pivot(self, problem: ContactProblem, impulse, normals, frictionless: bool) -> torch.Tensor:
        """The contact problem solved exactly from the sweeps' ``impulse`` (18, B), friction
        within ``friction`` times ``normals`` (6, B) (``pivoting.solve_box_lcp``);
        ``frictionless``: on the normal rows alone, the friction rows at zero."""
        if frictionless:
            rows = slice(2, None, 3)
            off = problem.inv_diag[rows] <= 0
            normal, solves = solve_box_lcp(problem.delassus_t[rows, rows], problem.free_vel[rows], problem.goal[rows],
                                           torch.zeros_like(normals), torch.full_like(normals, float("inf")), off,
                                           impulse[rows], self.pivots)
            self._count_pivoting(solves, off)
            zero = torch.zeros_like(normal)
            return torch.stack([zero, zero, normal], 1).reshape(impulse.shape)
        bound = (self.friction * normals)[:, None].expand(NUM_LEGS, 2, normals.shape[1])
        infinite = torch.full_like(normals, float("inf"))[:, None]
        hi = torch.cat([bound, infinite], 1).reshape(impulse.shape)
        lo = torch.cat([-bound, torch.zeros_like(infinite)], 1).reshape(impulse.shape)
        fixed = (problem.inv_diag <= 0) | (lo >= hi)
        impulse, solves = solve_box_lcp(problem.delassus_t, problem.free_vel, problem.goal, lo, hi, fixed, impulse,
                                        self.pivots)
        self._count_pivoting(solves, fixed)
        return impulse

    def _count_pivoting(self, solves, fixed) -> None:
        """Adds the problems with a row to solve (``fixed`` (n, B) not all set) to
        ``pivoting_counts``."""
        live = ~fixed.all(0)
        added = torch.stack([live.sum(), (live & (solves == 1)).sum(), (live & (solves == 0)).sum()]).tolist()
        for key, count in zip(("problems", "first_solve", "not_solved"), added):   # one device sync
            self.pivoting_counts[key] += count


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
