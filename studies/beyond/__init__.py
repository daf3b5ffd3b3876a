"""The later uncertain-QD methods against Deep-Grid, on Rastrigin and the arm (``beyond``)."""
