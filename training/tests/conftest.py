import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(__file__))

from _synth import synthetic_sets

# Two cores are shared with the rest of the test session; one torch thread keeps timings stable.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_sets():
    return synthetic_sets(8, seed=1)
