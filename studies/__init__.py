"""Studies: each one folder with its script and its committed results.

- ``studies/reproduction``: the paper's experiments (``python train.py --reproduce``),
  results in ``studies/reproduction/results*``;
- ``studies/beyond``: the later uncertain-QD methods against Deep-Grid
  (``python -m studies.beyond.beyond``), results in ``studies/beyond/results``;
- ``studies/hexapod_dart``: the hexapod simulators against DART (cross-check, ensemble,
  one-step check), results in ``studies/hexapod_dart/results``.

A study imports the library and the tasks; nothing in ``dgtorch`` or ``tasks`` imports a study.
"""
