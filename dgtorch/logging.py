"""Run output: TensorBoard scalars, images and config, and a console progress line."""

from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import TYPE_CHECKING, TextIO

import numpy as np

if TYPE_CHECKING:
    import torch


class TensorBoardLog:
    """Writes a run's metrics to TensorBoard with the evaluation count as step.

    Tags: ``<metric>/median`` (median over replications) and ``<metric>/rep_XX`` (one per
    replication); images under ``container/...``; the config as text and as hparams.
    ``purge_step`` (on resume) makes TensorBoard drop events at or after that step written
    by the interrupted run.
    """

    def __init__(self, logdir: str | os.PathLike[str], purge_step: int | None = None):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ModuleNotFoundError as error:
            if error.name != "tensorboard":
                raise
            raise ImportError('TensorBoard output needs tensorboard, which is not installed: pip install '
                              '"dgtorch[harness]"  (in a checkout: pip install -e ".[harness]") or pip '
                              'install tensorboard') from error

        self.logdir = str(logdir)
        self.writer = SummaryWriter(self.logdir, purge_step=purge_step)

    def config(self, config: dict) -> None:
        text = "```\n" + json.dumps(config, indent=2, sort_keys=True) + "\n```"
        self.writer.add_text("config", text, 0)

    def hparams(self, config: dict, final: dict[str, float]) -> None:
        flat = {k: v for k, v in _flatten(config).items() if isinstance(v, (int, float, str, bool))}
        metrics = {f"hparam/{k}": float(v) for k, v in final.items() if math.isfinite(float(v))}
        self.writer.add_hparams(flat, metrics, run_name="hparams")

    def scalars(self, step: int, values: dict[str, list[float]]) -> None:
        """``values[metric]`` holds one number per replication."""
        for name, per_replication in values.items():
            finite = [v for v in per_replication if v is not None and math.isfinite(v)]
            if finite:
                self.writer.add_scalar(f"{name}/median", float(np.median(finite)), step)
            if len(per_replication) > 1 or name.startswith("rep"):
                for r, v in enumerate(per_replication):
                    if v is not None:
                        self.writer.add_scalar(f"{name}/rep_{r:02d}", float(v), step)

    def image(self, tag: str, chw_uint8: np.ndarray | torch.Tensor, step: int) -> None:
        self.writer.add_image(tag, chw_uint8, step, dataformats="CHW")

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def _flatten(config: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        elif isinstance(value, (list, tuple)):
            out[name] = json.dumps(value)
        elif value is None:
            out[name] = "none"
        else:
            out[name] = value
    return out


def format_count(n: float) -> str:
    for unit, scale in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(n) >= scale:
            return f"{n / scale:.2f}{unit}"
    return f"{n:.0f}"


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = max(int(seconds), 0)
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class Progress:
    """A one-line progress bar on stderr: evaluations, rate, ETA and a status note.

    With ``set_clock`` the rate is the search's alone and the metrics' time is shown
    apart (an experiment's metric re-evaluations would otherwise hide the search's speed).

    Redraws in place on a terminal (at most every ``interval`` s); elsewhere (logs, CI)
    prints a new line every ``log_interval`` s.
    """

    def __init__(self, total: int, label: str, start: int = 0, stream: TextIO | None = None, enabled: bool = True,
                 interval: float = 0.25, log_interval: float = 15.0, width: int = 24):
        self.total, self.label, self.enabled = max(int(total), 1), label, enabled
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.interval = interval if self.tty else log_interval
        self.width = width
        self.start_count = start
        self.start_time = time.perf_counter()
        self.last_draw = -math.inf
        self.note = ""
        self.clock: tuple[float, float] | None = None  # (search, metric) seconds, see set_clock
        self._clock_start: tuple[int, float] | None = None

    def set_clock(self, search_seconds: float, metric_seconds: float, count: int) -> None:
        """Split the time: the rate shown becomes the search's (``count`` evaluations after
        ``search_seconds`` of search, from the first call on) and the metrics' time is
        shown apart; the ETA stays the wall clock's."""
        if self._clock_start is None:
            self._clock_start = (int(count), float(search_seconds))
        self.clock = (float(search_seconds), float(metric_seconds))

    def search_rate(self, count: int) -> float | None:
        """Search evaluations per second since the first ``set_clock``, None without one."""
        if self.clock is None or self._clock_start is None:  # set_clock sets both
            return None
        start_count, start_seconds = self._clock_start
        seconds = self.clock[0] - start_seconds
        return (count - start_count) / seconds if seconds > 0 else None

    def rate(self, count: int) -> float:
        elapsed = time.perf_counter() - self.start_time
        return (count - self.start_count) / elapsed if elapsed > 0 else 0.0

    def update(self, count: int, note: str | None = None, force: bool = False) -> None:
        if note is not None:
            self.note = note
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self.last_draw < self.interval:
            return
        self.last_draw = now
        fraction = min(count / self.total, 1.0)
        rate = self.rate(count)
        eta = max(self.total - count, 0) / rate if rate > 0 else math.inf  # the last generation may overshoot
        bar = "#" * int(fraction * self.width)
        search = self.search_rate(count)
        speed = (f"{format_count(rate)} evals/s" if search is None or self.clock is None else
                 f"search {format_count(search)} evals/s | metrics {format_duration(self.clock[1])}")
        line = (f"{self.label} [{bar:<{self.width}}] {format_count(count)}/{format_count(self.total)} evals "
                f"{fraction:6.1%} | {speed} | ETA {format_duration(eta)}")
        if self.note:
            line += f" | {self.note}"
        if self.tty:
            self.stream.write("\r" + line + "\x1b[K")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self, count: int) -> None:
        self.update(count, force=True)
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()
