"""Stopping a run cleanly: ``Experiment.run``'s per-generation callback and its stop requests.

``stop_requests`` turns the first SIGINT/SIGTERM into a request the callback reads between
generations (the run then ends with a checkpoint); ``RunCallback`` does what happens after
each generation: search time, due metrics, periodic checkpoints, the progress line, and
stopping when asked.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
from types import FrameType
from typing import TYPE_CHECKING, Iterator

if TYPE_CHECKING:
    from dgtorch.experiment import Experiment
    from dgtorch.logging import Progress, TensorBoardLog
    from dgtorch.loop import MapElitesLoop


class RunCallback:
    """``Experiment.run``'s callback for ``MapElitesLoop.run``: after each generation it
    counts the generation's time as search, takes due metrics, checkpoints every
    ``checkpoint_every`` evaluations, updates the progress line and stops the loop when a
    stop was requested."""

    def __init__(self, experiment: Experiment, log: TensorBoardLog, bar: Progress, stop: dict):
        self.experiment, self.log, self.bar, self.stop = experiment, log, bar, stop
        budget = experiment.config["evals"]
        self.every = experiment.config["checkpoint_every"] or max(1, budget // 10)
        self.next_checkpoint = (int(experiment.loop.evaluations.min()) // self.every + 1) * self.every
        self.interrupted = False
        self.tick = time.perf_counter()  # the search clock: restarted after each callback

    def __call__(self, loop: MapElitesLoop) -> bool:
        experiment = self.experiment
        experiment.search_seconds += time.perf_counter() - self.tick
        experiment.after_generation(self.log, self.bar)
        done = int(loop.evaluations.min())
        if done >= self.next_checkpoint:
            experiment.save()
            self.next_checkpoint = (done // self.every + 1) * self.every
        count = int(loop.evaluations.sum())
        self.bar.set_clock(experiment.search_seconds, experiment.metric_seconds, count)
        self.bar.update(count)
        self.interrupted = self.stop["signal"] is not None
        self.tick = time.perf_counter()
        return self.interrupted


@contextlib.contextmanager
def stop_requests() -> Iterator[dict[str, int | None]]:
    """SIGINT/SIGTERM, while inside, only record the signal in the yielded dict's
    ``"signal"`` (in the main thread; elsewhere signals cannot be caught); a second one
    raises ``KeyboardInterrupt`` where the program is (the last checkpoint is whole)."""
    stop: dict[str, int | None] = {"signal": None}

    def request(number: int, frame: FrameType | None) -> None:
        if stop["signal"] is not None:  # the second: a hung evaluator must not keep the run alive
            raise KeyboardInterrupt(f"second {signal.Signals(number).name}: stopped at once; the last checkpoint "
                                    "is intact")
        stop["signal"] = number
        sys.stderr.write(f"\n{signal.Signals(number).name}: stopping after this generation with a checkpoint "
                         "(send it again to stop at once)\n")

    previous = {s: signal.signal(s, request) for s in (signal.SIGINT, signal.SIGTERM)} if main_thread() else {}
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def main_thread() -> bool:
    """Whether this is the main thread (the only one that may set signal handlers)."""
    return threading.current_thread() is threading.main_thread()
