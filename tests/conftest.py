"""Shared test set-up. Our tests/ has no __init__.py (dartpy installs a top-level `tests`
package); helper modules are imported from this folder by path."""

import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(__file__))


@pytest.fixture(autouse=True)
def _single_thread():
    # Small tensors: one intra-op thread is faster and keeps timings out of the tests.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
