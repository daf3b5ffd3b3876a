"""The settings of an experiment, described once.

``Settings`` is a frozen dataclass; each field's metadata (a ``Setting``) says what the
setting means (its ``--help`` text), whether it shapes the search trajectory (a checkpoint
only resumes a run that agrees on all of those), whether it reaches the loop (passed to
``build_loop`` under its own name), how it is parsed on the command line and how it is
checked. Everything else is derived from it: ``DEFAULTS``, ``TRAJECTORY_KEYS``,
``make_config``, the command line's flags (``add_setting_arguments``,
``settings_from_args``) and the loop (``Settings.build_loop``).

A config is the plain dict of a ``Settings`` (``as_config``): what ``config.json`` and
checkpoints hold.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any, Callable, Protocol

import torch

from dgtorch.containers import DeepGrid, MapElitesGrid
from dgtorch.noise import synthetic_noise_of
from dgtorch.selection import SELECTORS
from dgtorch.variants import VARIANT_NAMES, VARIANTS, SearchOptions, VariantSpec, build_loop, field_help, variant_spec
from dgtorch.variation import MUTATIONS

if TYPE_CHECKING:
    from dgtorch.interfaces import Task
    from dgtorch.loop import MapElitesLoop

    class _ArgumentAdder(Protocol):
        """What ``add_setting_arguments`` adds flags to: an argparse parser or argument group."""

        def add_argument(self, *name_or_flags: str, **options: Any) -> argparse.Action: ...


SECTIONS = ("experiment", "algorithm", "output")  # the --help groups, in order


# ------------------------------------------------------------------ command-line types
def count(text: str) -> int:
    """A count written as an integer or in scientific notation (2e7)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value.is_integer() or value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive whole number, got {text!r}")
    return int(value)


def non_negative(text: str) -> float:
    """A number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


# ------------------------------------------------------------------------- checks
# A check takes the setting's name and value and returns the value to keep (the same
# value, or its normalised form), raising ValueError for a bad one.
def positive_int(name: str, value: Any) -> int:
    if int(value) < 1:
        raise ValueError(f"{name} must be >= 1, got {value}")
    return int(value)


def non_negative_int(name: str, value: Any) -> int:
    if int(value) < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
    return int(value)


def evaluation_count(name: str, value: Any) -> int | None:
    """``None`` (the setting's schedule default) or a positive whole number of evaluations."""
    if value is None:
        return None
    if int(value) < 1:
        raise ValueError(f"{name} must be >= 1 evaluations, got {value}")
    return int(value)


def noise_std(name: str, value: Any) -> Any:
    # Checked, not converted: the config keeps the number as given (None: the task's own).
    if value is None:
        return None
    if not (float(value) >= 0 and math.isfinite(float(value))):
        raise ValueError(f"{name} must be a finite number >= 0, got {value}")
    return value


def torch_device(name: str, value: Any) -> str:
    """A device string torch parses (``cpu``, ``cuda``, ``cuda:1``, ``mps``); whether this
    machine has it is checked when the loop is built (``require_device``)."""
    try:
        torch.device(value)
    except (RuntimeError, TypeError):
        raise ValueError(f"{name} must be a torch device such as cpu, cuda or cuda:1, got {value!r}") from None
    return value


def require_device(device: str) -> None:
    """ValueError naming the device when this machine's torch cannot use it."""
    parsed = torch.device(device)
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            built = "this torch is built without CUDA" if torch.version.cuda is None else "no CUDA GPU is visible"
            raise ValueError(f"device {device!r} is not available: {built}; use --device cpu")
        if parsed.index is not None and parsed.index >= torch.cuda.device_count():
            raise ValueError(f"device {device!r} is not available: this machine has {torch.cuda.device_count()} "
                             "CUDA device(s), numbered from 0")
    elif parsed.type == "mps":
        if not torch.backends.mps.is_available():
            raise ValueError(f"device {device!r} is not available: no Apple MPS backend on this machine; use "
                             "--device cpu")
    elif parsed.type not in ("cpu", "meta"):
        raise ValueError(f"device {device!r} is not supported here; use cpu or cuda")


def task_dict(name: str, value: object) -> dict:
    if not isinstance(value, dict) or "name" not in value:
        raise ValueError("task must be a dict with a 'name'")
    return value


@dataclass(frozen=True)
class Setting:
    """What one ``Settings`` field means and how it is given (the field's metadata).

    - ``help``, ``section``: its ``--help`` line and group (one of ``SECTIONS``);
      ``default_help`` replaces the default in the help's "(default: ...)" (``None``: the
      default, formatted with ``default_format``; ``""``: no default shown).
    - ``trajectory``: it shapes the search; a resumed run must keep it.
    - ``loop``: ``Settings.build_loop`` passes it to ``build_loop`` under its name.
    - ``check``: ``(name, value) -> value``, raises ``ValueError``; ``choices`` also
      limits the value (``None`` always passes).
    - ``parse``, ``metavar``: the flag's argparse type and metavar; ``flag``: its name
      (default ``--name-with-dashes``); ``switch``: the flag takes no argument and sets
      the setting to this value; ``from_cli``: turns the parsed value into the setting.
    """

    help: str
    section: str
    trajectory: bool = False
    loop: bool = False
    check: Callable[[str, Any], Any] | None = None
    choices: tuple | None = None
    parse: Callable[[str], Any] | None = None
    metavar: str | None = None
    default_help: str | None = None
    default_format: str = ""
    flag: str | None = None
    switch: Any = None
    from_cli: Callable[[Any], Any] | None = None


def setting(default: Any = None, *, factory: Callable[[], Any] | None = None, **meta: Any) -> Any:
    """A ``Settings`` field with ``default`` (or ``factory()``) and ``Setting(**meta)``."""
    metadata = {"setting": Setting(**meta)}
    if factory is not None:
        return field(default_factory=factory, metadata=metadata)
    return field(default=default, metadata=metadata)


_SEARCH = SearchOptions()  # the loop-level defaults


def search_setting(name: str, **meta: Any) -> Any:
    """A ``Settings`` field for search option ``name``: its default and meaning from
    ``SearchOptions`` (described there once), the rest of its ``Setting`` from ``meta``."""
    return setting(getattr(_SEARCH, name), help=field_help(SearchOptions, name), loop=True, trajectory=True, **meta)


def variant_setting(name: str, **meta: Any) -> Any:
    """A ``Settings`` field overriding ``VariantSpec.name`` (None: the variant's own), its
    meaning from ``VariantSpec``."""
    return setting(None, help=field_help(VariantSpec, name), loop=True, trajectory=True, **meta)

_DEEP_GRID = VARIANTS["deep-grid"]
_MAP_ELITES = VARIANTS["map-elites"]  # the mutation rate of every variant but deep-grid


@dataclass(frozen=True)
class Settings:
    """One experiment: a variant on a task for a budget of evaluations, ``R`` replications.

    Fields are in ``--help`` order. ``Settings(**values)`` checks every value (``ValueError``
    with the setting's name); ``depth``, ``mutation_rate`` and ``selector`` ``None`` mean
    the variant's own.
    """

    # -- experiment
    task: dict = setting(factory=lambda: {"name": "rastrigin"}, section="experiment", trajectory=True,
                         help="benchmark task", default_help="rastrigin", check=task_dict,
                         from_cli=lambda name: {"name": name})
    algo: str = setting("deep-grid", section="experiment", trajectory=True, metavar="NAME",
                        help=f"variant: {', '.join(VARIANT_NAMES)}")
    evals: int = setting(2_000_000, section="experiment", parse=count, check=positive_int,
                         default_format=".0e", help="evaluation budget per replication")
    seed: int = search_setting("seed", section="experiment", parse=int)
    replications: int = setting(1, section="experiment", trajectory=True, loop=True, parse=count,
                                check=positive_int,
                                help="independent runs advanced together in one batched program")
    device: str = setting("cpu", section="experiment", trajectory=True, loop=True, check=torch_device,
                          help="torch device, e.g. cpu, cuda, cuda:1")
    # -- algorithm
    batch_size: int = search_setting("batch_size", section="algorithm", parse=count, check=positive_int)
    sampling_size: int | None = search_setting("sampling_size", section="algorithm", parse=count,
                                               check=evaluation_count, default_help="--batch-size offspring")
    init_size: int = search_setting("init_size", section="algorithm", parse=count, check=positive_int)
    depth: int | None = variant_setting("depth", section="algorithm", parse=count,
                                        default_help=f"the variant's; deep-grid {_DEEP_GRID.depth}")
    mutation: str = search_setting("mutation", section="algorithm", choices=tuple(MUTATIONS))
    mutation_rate: float | None = variant_setting(
        "mutation_rate", section="algorithm", parse=non_negative,
        default_help=f"the variant's; deep-grid {_DEEP_GRID.mutation_rate}, others {_MAP_ELITES.mutation_rate}")
    eta: float = search_setting("eta", section="algorithm", parse=non_negative, default_format="g")
    sigma: float = search_setting("sigma", section="algorithm", parse=non_negative, default_format="g")
    selector: str | None = variant_setting(
        "selector", section="algorithm", choices=tuple(SELECTORS),
        default_help=f"the variant's; deep-grid {DeepGrid.paper_selector}, others {MapElitesGrid.paper_selector}")
    fitness_noise: float | None = search_setting("fitness_noise", section="algorithm", parse=non_negative,
                                                 check=noise_std, default_help="the task's; the paper's tasks 0.05")
    descriptor_noise: float | None = search_setting("descriptor_noise", section="algorithm", parse=non_negative,
                                                    check=noise_std, default_help="the task's; the paper's tasks 0.01")
    out_of_range: str = search_setting("out_of_range", section="algorithm", choices=("reject", "clip"))
    # -- metrics and output
    metrics_every: int | None = setting(
        None, section="output", parse=count, check=evaluation_count,
        help="evaluations between metric points",
        default_help="budget/20, budget/4 for the hexapod, whose metric points cost ~10^5 simulations "
                     "each; the paper: 4e5")  # None: the task's metric_points over the run
    # The metrics' random stream is in the checkpoint: another n_repeat would make the
    # resumed run's metric points differ from an uninterrupted run's.
    n_repeat: int = setting(50, section="output", trajectory=True, parse=count, check=positive_int,
                            help="re-evaluations per cell for the corrected metrics")
    # The TEVC paper's methodology draws from the same metrics stream, after the 2020 one.
    uqd_reevals: int = setting(0, section="output", trajectory=True, parse=count, check=non_negative_int,
                               help="also take the TEVC paper's metrics (uqd_*, reproducibility) at each metric "
                                    "point, with this many re-evaluations per elite and their median (512 there; "
                                    "0: off)")
    checkpoint_every: int | None = setting(None, section="output", parse=count, check=evaluation_count,
                                           help="evaluations between checkpoints", default_help="budget/10")
    images: bool = setting(True, section="output", flag="--no-images", switch=False, default_help="",
                           help="do not log container images")

    def __post_init__(self) -> None:
        for f in fields(self):
            meta: Setting = f.metadata["setting"]
            value = getattr(self, f.name)
            if meta.choices is not None and value is not None and value not in meta.choices:
                raise ValueError(f"{f.name} must be one of {', '.join(map(str, meta.choices))}, got {value!r}")
            if meta.check is not None:
                object.__setattr__(self, f.name, meta.check(f.name, value))
        # validates the algorithm name and its overrides together
        variant_spec(self.algo, depth=self.depth, mutation_rate=self.mutation_rate, selector=self.selector)

    @classmethod
    def from_config(cls, config: dict) -> "Settings":
        """``Settings`` from a config dict (missing keys take their default); unknown keys
        raise ``ValueError``."""
        unknown = set(config) - set(DEFAULTS)
        if unknown:
            raise ValueError(f"unknown experiment settings: {sorted(unknown)}")
        return cls(**config)

    def as_config(self) -> dict:
        """The plain dict written to ``config.json`` and checkpoints."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def for_task(self, task: object) -> "Settings":
        """These settings with the synthetic noise left to the task (None) made the task's
        own (``dgtorch.noise.synthetic_noise_of``), so that a run's config records the figures
        it ran with. A figure given stays as it was given (the config keeps numbers as given)."""
        declared = synthetic_noise_of(task)
        return replace(self, fitness_noise=declared.fitness if self.fitness_noise is None else self.fitness_noise,
                       descriptor_noise=declared.descriptors if self.descriptor_noise is None
                       else self.descriptor_noise)

    def loop_options(self) -> dict:
        """The settings that ``build_loop`` takes, by name."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.metadata["setting"].loop}

    def build_loop(self, task: Task, dtype: torch.dtype | None = None) -> MapElitesLoop:
        """The ``MapElitesLoop`` of this experiment on ``task`` (a fresh, uninitialised one).

        Raises ValueError when this machine cannot use the ``device``."""
        require_device(self.device)
        return build_loop(self.algo, task, dtype=dtype, **self.loop_options())


# Every setting's metadata, by name, in --help order.
SETTING_FIELDS: dict[str, Setting] = {f.name: f.metadata["setting"] for f in fields(Settings)}
DEFAULTS = {f.name: f.default_factory() if callable(f.default_factory) else f.default for f in fields(Settings)}
TRAJECTORY_KEYS = tuple(name for name, meta in SETTING_FIELDS.items() if meta.trajectory)
LOOP_KEYS = tuple(name for name, meta in SETTING_FIELDS.items() if meta.loop)


def make_config(**settings: Any) -> dict:
    """``DEFAULTS`` updated with ``settings``, checked; unknown keys and bad values raise
    ``ValueError``."""
    return Settings.from_config(settings).as_config()


# ------------------------------------------------------------------------ command line
def flag_name(name: str) -> str:
    """The command-line flag of setting ``name``."""
    meta = SETTING_FIELDS[name]
    return meta.flag or "--" + name.replace("_", "-")


def setting_help(name: str, extra: str | None = None) -> str:
    """Setting ``name``'s ``--help`` text: its help, ``extra`` (", " joined) and the default."""
    meta = SETTING_FIELDS[name]
    text = meta.help + (f", {extra}" if extra else "")
    shown = meta.default_help if meta.default_help is not None else format(DEFAULTS[name], meta.default_format)
    return f"{text} (default: {shown})" if shown else text


def add_setting_arguments(group: _ArgumentAdder, section: str, choices: dict | None = None,
                          help_extra: dict | None = None) -> None:
    """Add the flags of the settings of ``section`` to the argparse ``group``.

    Args:
        group: an ``argparse`` parser or argument group.
        section: one of ``SECTIONS``.
        choices: per setting, the values its flag accepts, where the caller knows them
            (``{"task": TASK_NAMES}``).
        help_extra: per setting, text the caller's command line adds to its help.

    Every flag defaults to ``None`` (not given): a resumed run keeps its own value.
    """
    choices, help_extra = choices or {}, help_extra or {}
    for name, meta in SETTING_FIELDS.items():
        if meta.section != section:
            continue
        options: dict[str, Any] = {"dest": name, "default": None, "help": setting_help(name, help_extra.get(name))}
        if meta.switch is not None:
            options.update(action="store_const", const=meta.switch)
        else:
            options.update(type=meta.parse, choices=choices.get(name, meta.choices), metavar=meta.metavar)
        group.add_argument(flag_name(name), **options)


def settings_from_args(args: argparse.Namespace) -> dict:
    """The settings given on the command line (flags left out are not in the dict)."""
    given = {}
    for name, meta in SETTING_FIELDS.items():
        value = getattr(args, name, None)
        if value is not None:
            given[name] = meta.from_cli(value) if meta.from_cli is not None else value
    return given


__all__ = ["DEFAULTS", "LOOP_KEYS", "SECTIONS", "TRAJECTORY_KEYS", "Setting", "Settings", "add_setting_arguments",
           "count", "make_config", "non_negative", "SETTING_FIELDS", "settings_from_args"]
