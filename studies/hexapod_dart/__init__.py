"""The hexapod's torch and native simulators against DART: whole runs (``crosscheck``), a
DART ensemble (``ensemble``), one step (``step_check``). Their results go to ``RESULTS``
(docs/hexapod_dart links there, for the documentation site)."""

RESULTS = "studies/hexapod_dart/results"
