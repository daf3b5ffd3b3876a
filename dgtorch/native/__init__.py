"""Native CPU forms of the hot rules: inserts, roulette, Cartesian cell ids, adaptive
sampling, the integer half of the keyed noise, the uniform draw of filled cells.

Only ``dgtorch.kernels`` (the seam) calls these, under the name of the torch rule each one
stands in for; the torch rules are the reference and run everywhere else. The C sources
hold the same rules as plain sequential loops over the rows, compiled on first use with
the system's C compiler (``$CC``, else ``cc``) into a cache folder and loaded with
``ctypes``. Given the same random numbers the two forms give bit-identical containers,
parents and evaluation counts (tests/test_native.py), so the choice never changes a
run's results, only its speed.

- ``loader`` builds and loads the library; ``containers``, ``noise`` and ``adaptive`` wrap
  its kernels (each checks what its loop assumes); ``sample_table`` holds the keyed samples
  the adaptive kernels read, ``kernel_arguments`` their arguments as records.
- ``DGTORCH_NATIVE=0`` in the environment, or ``set_enabled(False)``, turns it off.
- The build goes to ``$DGTORCH_CACHE`` (default ``~/.cache/dgtorch``); when it fails
  (no compiler, read-only disk) a warning says why once and the torch rules are used.
"""

from dgtorch.native.adaptive import adaptive_advance, adaptive_drift_run
from dgtorch.native.containers import cartesian_index, deep_grid_insert, draw_filled, map_elites_insert, roulette
from dgtorch.native.loader import library, set_enabled, switched, usable
from dgtorch.native.noise import keyed_box_muller_inputs

__all__ = ["adaptive_advance", "adaptive_drift_run", "cartesian_index", "deep_grid_insert", "draw_filled",
           "keyed_box_muller_inputs", "library", "map_elites_insert", "roulette", "set_enabled", "switched",
           "usable"]
