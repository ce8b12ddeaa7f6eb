import os

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

try:
    from hypothesis import settings

    settings.register_profile("softctl", derandomize=True, deadline=None, print_blob=True)
    settings.load_profile("softctl")
except ImportError:  # pragma: no cover
    pass


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
