"""Native CPU kernels for the hot paths: inserts, roulette, Cartesian cell ids, adaptive sampling,
the integer half of the keyed noise.

The containers' batched torch code is the reference; on a CPU it spends most of a large
batch's time in the fixed cost of ~20 tensor ops per call. The C sources hold the same
rules as plain sequential loops over the rows, compiled on first use with the system's C
compiler (``$CC``, else ``cc``) into a cache folder and loaded with ``ctypes``. Given the
same random numbers the two paths give bit-identical containers, parents and evaluation
counts (tested), so the choice never changes a run's results, only its speed.

``loader`` builds and loads the library; ``containers`` and ``adaptive`` wrap its kernels.

- Used for CPU tensors when a compiler is found; GPU tensors always take the torch path.
- ``DGTORCH_NATIVE=0`` in the environment, or ``set_enabled(False)``, turns it off.
- The build goes to ``$DGTORCH_CACHE`` (default ``~/.cache/dgtorch``); when it fails
  (no compiler, read-only disk) a warning says why once and the torch path is used.
"""

from dgtorch.native.adaptive import SampleTable, adaptive_advance, adaptive_drift_run, cell_workspace, reused_table
from dgtorch.native.containers import cartesian_index, deep_grid_insert, map_elites_insert, roulette
from dgtorch.native.loader import enabled, library, set_enabled, switched, usable

__all__ = ["SampleTable", "adaptive_advance", "adaptive_drift_run", "cartesian_index", "cell_workspace",
           "deep_grid_insert",
           "enabled", "library", "map_elites_insert", "reused_table", "roulette", "set_enabled", "switched",
           "usable"]
