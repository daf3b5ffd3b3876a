"""The paper's reproduction: protocols and runs (``reproduce``), its report (``report``)."""
