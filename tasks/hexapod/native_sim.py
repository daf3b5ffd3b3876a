"""The hexapod simulation as native C on the CPU: ``TorchHexapodSimulator``'s model and time
step, one controller at a time, in double precision.

``native/step.c`` holds the step of ``torch_sim.py`` (same dynamics, joint rows, contacts,
active-set passes, Gauss-Seidel sweeps, constants and options, in the same order) as scalar
C for one controller; ``hexapod_simulate`` runs a range of controllers through a range of
steps. The library is built on first use by ``dgtorch.native.loader.build_shared`` (same
compiler flags and cache as the library's own kernels: ``-O3 -ffp-contract=off
-fno-fast-math``). Python computes what the torch backend computes outside its step (the
joint target table, the sample schedule, the model's constant arrays) and hands them over;
the batch is split into contiguous chunks run on ``threads`` Python threads (ctypes releases
the GIL during the call). A controller's result depends neither on its batch nor on the
thread count (bit for bit), and agrees with ``TorchHexapodSimulator(compute_dtype=
torch.float64)`` to rounding (``tests/test_hexapod_native.py``).

There is no silent fallback: when the C library cannot be built, ``run`` raises a
RuntimeError that says why (this backend is an explicit choice; the torch backend is the
portable one). ``DGTORCH_NATIVE=0`` does not apply here (it switches dgtorch's own kernels).
"""

from __future__ import annotations

import ctypes
import math
import subprocess
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from dgtorch.distributed import machine_cores  # the cores this process may use; ray is not imported
from tasks.hexapod.contact import DEFAULT_CONTACT
from tasks.hexapod.controller import check_params, joint_target_table
from tasks.hexapod.joint_rows import JOINT_SPEED_GUARD
from tasks.hexapod.model import HexapodModel
from tasks.hexapod.torch_sim import TorchHexapodSimulator
from tasks.hexapod.torch_step import GRAVITY

_FOLDER = Path(__file__).parent / "native"
_SOURCES = ["step.c"]
TABLE_CHUNK = 32   # controllers per joint_target_table call (its intermediates then stay in cache)
STATE_SIZE = 72    # per controller: R (9, row-major), r (3), q (18), v (24), contact impulses (18)

_lock = threading.Lock()
_library = None
_failure: str | None = None


def library() -> ctypes.CDLL:
    """The native step's library, built on first call; RuntimeError naming the cause when it
    cannot be built or loaded (tried once per process)."""
    global _library, _failure
    with _lock:
        if _library is None and _failure is None:
            from dgtorch.native.loader import FLAGS, build_shared
            try:
                lib = build_shared("hexapod", _FOLDER, _SOURCES, [], FLAGS)
                for name in ("hexapod_consts_size", "hexapod_options_size",
                             "hexapod_state_size"):
                    getattr(lib, name).restype = ctypes.c_int64
                lib.hexapod_simulate.restype = ctypes.c_int64
                lib.hexapod_simulate.argtypes = [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p,
                                                 ctypes.c_int64, ctypes.c_int64, ctypes.c_int64,
                                                 ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64,
                                                 ctypes.c_int64, ctypes.c_int64, ctypes.c_void_p,
                                                 ctypes.c_void_p]
                if lib.hexapod_state_size() != STATE_SIZE:
                    raise RuntimeError("the built library has another state layout")
                _library = lib
            except (OSError, RuntimeError, subprocess.SubprocessError) as error:
                _failure = str(error)
        if _library is None:
            raise RuntimeError(f"the native hexapod simulator (tasks/hexapod/native/step.c) could not be "
                               f"built or loaded: {_failure}; use backend='torch' instead")
        return _library


class NativeHexapodSimulator:
    """``run(params)``: ``(B, 36)`` controller parameters in [0, 1] -> ``(B, 7)`` final base
    pose ``(x, y, z, yaw, roll, pitch, 0)``, like ``TorchHexapodSimulator.run``, in the
    input's floating dtype and on its device (simulated on the CPU in float64).

    Options as ``TorchHexapodSimulator``'s (same meaning, same defaults); ``threads``: CPU
    threads the batch is spread over (default: the cores this process may use)."""

    def __init__(self, model: HexapodModel | None = None, dt: float = 0.02, duration: float = 3.0,
                 start_height: float = 0.15, contact: str = DEFAULT_CONTACT, friction: float | None = None,
                 iterations: int | None = None, passes: int = 4, erp: float = 0.01, max_erv: float = 1e-3,
                 velocity_limit_rows: bool = True, threads: int | None = None, friction_rule: str | None = None,
                 relaxation: float | None = None, pivots: int | None = None):
        if int(passes) < 1:
            raise ValueError(f"passes must be >= 1, got {passes}")
        if iterations is not None and int(iterations) < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations}")
        if threads is not None and int(threads) < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        # The torch simulator's constant arrays, so both backends read the same figures.
        reference = TorchHexapodSimulator(model=model, dt=dt, duration=duration, start_height=start_height,
                                          contact=contact, friction=friction, iterations=iterations, passes=passes,
                                          erp=erp,
                                          max_erv=max_erv, velocity_limit_rows=velocity_limit_rows,
                                          friction_rule=friction_rule, relaxation=relaxation, pivots=pivots)
        self.model = reference.model
        self.dt, self.duration, self.start_height = reference.dt, reference.duration, reference.start_height
        self.friction, self.iterations, self.passes = reference.friction, reference.iterations, reference.passes
        self.erp, self.max_erv = reference.erp, reference.max_erv
        self.velocity_limit_rows = reference.velocity_limit_rows
        self.threads = int(threads) if threads is not None else machine_cores()
        self.schedule = np.ascontiguousarray(reference.schedule, dtype=np.int64)
        m = self.model
        self._consts = np.concatenate([
            reference._masses.numpy().ravel(), reference._coms.numpy().ravel(),
            reference._inertias.numpy().ravel(), reference._trunk_inertia.numpy().ravel(),
            reference._hip_xy.numpy().ravel(), reference._hip_yaw.numpy().ravel(),
            [m.hip_length, m.femur_length, *m.foot_offset, m.foot_radius, m.trunk.mass,
             float(reference._masses.sum()), m.velocity_limit, m.effort_limit, GRAVITY, JOINT_SPEED_GUARD],
        ]).astype(np.float64)
        self.friction_rule, self.relaxation = reference.friction_rule, reference.relaxation
        self.pivots, self.contact = reference.pivots, reference.contact
        self._options = np.array([self.dt, self.friction, self.erp, self.max_erv, self.start_height,
                                  m.effort_limit * self.dt, float(self.friction_rule == "dart"), self.relaxation,
                                  float(self.pivots)], dtype=np.float64)
        self._executor = None

    def config(self) -> dict:
        return {"contact": self.contact, "friction": self.friction, "iterations": self.iterations,
                "passes": self.passes, "erp": self.erp, "max_erv": self.max_erv,
                "velocity_limit_rows": self.velocity_limit_rows,
                "compute_dtype": "float64", "threads": self.threads, "friction_rule": self.friction_rule,
                "relaxation": self.relaxation, "pivots": self.pivots}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_executor"] = None    # threads do not pickle; started again on use
        return state

    def close(self) -> None:
        """Stop the threads (a later ``run`` starts them again)."""
        executor, self._executor = getattr(self, "_executor", None), None
        if executor is not None:
            executor.shutdown(wait=True)

    def __del__(self):
        executor = getattr(self, "_executor", None)
        if executor is not None:
            executor.shutdown(wait=False)

    # ---- simulation ------------------------------------------------------------------------

    def run(self, params: torch.Tensor) -> torch.Tensor:
        """``(B, 36)`` -> ``(B, 7)`` final poses (NaN genes give NaN poses)."""
        check_params(params)
        out_dtype = params.dtype if params.is_floating_point() else torch.float32
        if params.shape[0] == 0:
            return torch.zeros(0, 7, dtype=out_dtype, device=params.device)
        return self._simulate_genes(params.detach().to("cpu")).to(device=params.device, dtype=out_dtype)

    def _simulate_genes(self, genes: torch.Tensor) -> torch.Tensor:
        """``(B, 36)`` CPU genes -> ``(B, 7)`` float64 final poses."""
        batch = genes.shape[0]
        poses = np.zeros((batch, 7), dtype=np.float64)
        end = len(self.schedule)
        # The joint targets are made here (torch, in this thread) for up to TABLE_CHUNK
        # controllers at a time, while the threads simulate the chunks already made.
        chunks = self._chunks(batch)
        futures = []
        try:
            while chunks:
                group = [chunks.pop(0)]
                while chunks and chunks[0][1] - group[0][0] <= TABLE_CHUNK:
                    group.append(chunks.pop(0))
                first = group[0][0]
                with torch.no_grad():
                    table = np.ascontiguousarray(joint_target_table(genes[first:group[-1][1]]).numpy())
                futures += [self._submit(self._call, table[lo - first:hi - first], None, poses[lo:hi], 0, end)
                            for lo, hi in group]
        finally:
            for future in futures:
                future.result()
        return torch.from_numpy(poses)

    def initial_state(self, batch: int) -> tuple:
        """(R (B, 3, 3), r (B, 3), q (B, 18), v (B, 24)) float64: at rest at ``start_height``."""
        rot = torch.eye(3, dtype=torch.float64).expand(batch, 3, 3).clone()
        pos = torch.zeros(batch, 3, dtype=torch.float64)
        pos[:, 2] = self.start_height
        return rot, pos, torch.zeros(batch, 18, dtype=torch.float64), torch.zeros(batch, 24, dtype=torch.float64)

    def simulate(self, table: torch.Tensor, state: tuple | None = None, start: int = 0,
                 steps: int | None = None) -> tuple[torch.Tensor, tuple]:
        """As ``TorchHexapodSimulator.simulate``: ``(B, 100, 18)`` joint target table -> ``(B, 7)``
        final pose and the final state ``(R, r, q, v)`` (float64, CPU); ``state``/``start``/
        ``steps`` run part of the schedule from a given state (contact impulses start at zero)."""
        if table.ndim != 3 or table.shape[2] != 18 or table.shape[1] < 1:
            raise ValueError(f"joint target table must have shape (B, samples, 18), got {tuple(table.shape)}")
        batch = table.shape[0]
        end = len(self.schedule) if steps is None else start + int(steps)
        if not 0 <= start <= end <= len(self.schedule):
            raise ValueError(f"steps [{start}, {end}) outside the schedule's {len(self.schedule)} steps")
        if int(self.schedule[start:end].max(initial=0)) >= table.shape[1]:
            raise ValueError(f"the schedule uses samples up to {int(self.schedule.max())}, "
                             f"the table has {table.shape[1]}")
        targets = np.ascontiguousarray(table.detach().to("cpu", torch.float64).numpy())
        packed = np.zeros((batch, STATE_SIZE), dtype=np.float64)
        if state is None:
            state = self.initial_state(batch)
        rot, pos, q, v = (np.asarray(x.detach().to("cpu", torch.float64).numpy()) for x in state)
        packed[:, 0:9], packed[:, 9:12] = rot.reshape(batch, 9), pos.reshape(batch, 3)
        packed[:, 12:30], packed[:, 30:54] = q.reshape(batch, 18), v.reshape(batch, 24)
        poses = np.zeros((batch, 7), dtype=np.float64)
        self._run(targets, packed, poses, start, end)
        rot = torch.from_numpy(packed[:, 0:9].reshape(batch, 3, 3).copy())
        out_state = (rot, torch.from_numpy(packed[:, 9:12].copy()), torch.from_numpy(packed[:, 12:30].copy()),
                     torch.from_numpy(packed[:, 30:54].copy()))
        return torch.from_numpy(poses), out_state

    def _run(self, targets: np.ndarray, state: np.ndarray, poses: np.ndarray, start: int, end: int) -> None:
        futures = [self._submit(self._call, targets[lo:hi], state[lo:hi], poses[lo:hi], start, end)
                   for lo, hi in self._chunks(targets.shape[0])]
        for future in futures:
            future.result()

    def _call(self, targets: np.ndarray, state: np.ndarray | None, poses: np.ndarray, start: int,
              end: int) -> None:
        """``hexapod_simulate`` on C-contiguous float64 arrays: targets ``(n, samples, 18)``,
        state ``(n, STATE_SIZE)`` in and out (None: start at rest), poses ``(n, 7)`` out."""
        lib = library()
        if lib.hexapod_consts_size() != self._consts.size or lib.hexapod_options_size() != self._options.size:
            raise RuntimeError("native hexapod simulator: the library's constants layout is not this module's")
        for array in (targets, poses) if state is None else (targets, state, poses):
            if array.dtype != np.float64 or not array.flags.c_contiguous:
                raise ValueError("native hexapod simulator: arrays must be C-contiguous float64")
        rc = lib.hexapod_simulate(targets.shape[0], self._consts.ctypes.data, self._options.ctypes.data,
                                  self.iterations, self.passes, int(self.velocity_limit_rows),
                                  targets.ctypes.data, self.schedule.ctypes.data, targets.shape[1], start, end,
                                  None if state is None else state.ctypes.data, poses.ctypes.data)
        if rc != 0:
            raise RuntimeError(f"native hexapod simulator: bad arguments (code {rc})")

    def _chunks(self, batch: int) -> list[tuple[int, int]]:
        """Contiguous chunks of ``range(batch)``, one C call each: a few per thread
        (controllers that need more active-set passes cost more), at most ``TABLE_CHUNK``
        controllers each."""
        n_chunks = max(min(batch, 4 * self.threads) if self.threads > 1 else 1, math.ceil(batch / TABLE_CHUNK))
        bounds = [round(i * batch / n_chunks) for i in range(n_chunks + 1)]
        return [(lo, hi) for lo, hi in zip(bounds, bounds[1:]) if hi > lo]

    def _submit(self, function, *args) -> Future:
        """``function(*args)`` on one of the ``threads`` threads (here, at once, with one)."""
        if self.threads <= 1:
            future = Future()
            try:
                future.set_result(function(*args))
            except Exception as error:  # noqa: BLE001 - re-raised by result()
                future.set_exception(error)
            return future
        if self._executor is None:
            self._executor = ThreadPoolExecutor(self.threads, thread_name_prefix="hexapod-native")
        return self._executor.submit(function, *args)
