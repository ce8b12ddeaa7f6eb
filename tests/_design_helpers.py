"""Shared checks of the design tests."""
import math

import pytest


def assert_same_rows(rows_a, rows_b):
    """Two runs of a study evaluated the same designs to the same metrics (NaN == NaN)."""
    assert len(rows_a) == len(rows_b)
    for a, b in zip(rows_a, rows_b):
        assert a.keys() == b.keys()
        for k, v in a.items():
            if isinstance(v, float) and math.isnan(v):
                assert math.isnan(b[k]), k
            elif isinstance(v, float):
                assert b[k] == pytest.approx(v, rel=1e-12, abs=1e-15), k
            else:
                assert b[k] == v, k
