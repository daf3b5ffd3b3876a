"""The batched torch form of adaptive sampling (``dgtorch.protocols.adaptive``), in rounds:

- ``state``: the records of a round (frames, visit histograms, workspace of cells,
  tallies; a micro-step's ``Step`` and ``Plan``) and the functions that build, grow and
  load them;
- ``samples``: keyed evaluations and the samples of one micro-step;
- ``step``: the micro-step and its phases; ``bursts`` and ``challenges``: its two
  kinds of sampling;
- ``driver``: ``batched_rounds``, which picks each round's offspring, runs the round and
  commits it.
"""

from dgtorch.protocols.rounds.driver import batched_rounds
from dgtorch.protocols.rounds.samples import evaluate_keyed

__all__ = ["batched_rounds", "evaluate_keyed"]
