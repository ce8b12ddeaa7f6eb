"""A foldable module that bends past a full turn of top-plate tilt is no real design (its N
identical slices close their polygon and pass through one another): ``curl_margin`` marks it
infeasible, in the single module's and in the chain's problem.

The reference tilt is the closed form of MODELS.md, by hand: one bellows at p_max elongates a
slice by ``dL = p S / k``, ``D = 4/3 dL^2``, ``u = (a - sqrt(a^2 - D)) / sqrt(D)``, each slice
tilts by ``1.5 u``; two bellows at p_max give the same ``D``."""
import math

import numpy as np
import pytest

from design.metrics import problem_class
from design.optimiser import run_study
from design.study import parse_study
from softctl.models.foldable import FoldableParams


def _tilt(n_slices, side, p=FoldableParams()):
    dl = p.p_max * math.pi * p.d_in ** 2 / 4 / p.stiffness
    d = 4 / 3 * dl * dl
    u = (side - math.sqrt(side * side - d)) / math.sqrt(d)
    return n_slices * 1.5 * u


def test_128_slices_of_table_1_bend_past_a_full_turn_and_are_infeasible():
    cls = problem_class("foldable")
    pb = cls(cls.default_params())
    radii = np.array([0.1 / math.sqrt(3), 0.09])
    out = pb.numeric({"n_slices": 128}, {"radius": radii}, box=False)
    want = np.array([_tilt(128, math.sqrt(3) * r) for r in radii])
    np.testing.assert_allclose(out["max_bending"], want, rtol=1e-9)
    assert math.degrees(want[0]) > 360 > math.degrees(want[1])
    np.testing.assert_allclose(out["curl_margin"], 2 * math.pi - want, rtol=1e-9)
    assert out["curl_margin"][0] < 0 < out["curl_margin"][1]


def test_a_foldable_study_with_too_many_slices_names_the_full_turn():
    study = parse_study({"study": {"name": "c", "model": "foldable"},
                         "variables": {"n_slices": {"values": [16, 128]}, "radius": {"min": 0.05, "max": 0.07},
                                       "arm_length": 0.3},
                         "objectives": {"lateral_reach": "max"},
                         "optimiser": {"grid_points": 3, "epsilon_points": 2, "polish": False, "refine": 0}},
                        "c.toml")
    res = run_study(study, workers=1)
    rows128 = [r for r in res.rows if r["n_slices"] == 128]
    assert rows128 and not any(r["feasible"] for r in rows128)
    assert all(r["curl_margin"] < 0 for r in rows128)
    assert any(r["feasible"] for r in res.rows if r["n_slices"] == 16)
    per = {e["combination"]["n_slices"]: e for e in res.best_per_combination()}
    assert per[128]["id"] is None and per[128]["ruled_out_by"] == "curl_margin"
    why = [w for w in res.infeasibility() if w["limit"] == "curl_margin"][0]
    assert "full turn" in why["text"] and why["violated"] == len(rows128)


def test_a_chain_of_modules_that_curl_past_a_full_turn_is_infeasible():
    cls = problem_class("chain")
    pb = cls(cls.default_params())
    radii = np.array([0.1 / math.sqrt(3), 0.1])
    out = pb.numeric({"n_segments": 1, "n_slices": 100}, {"radius": radii, "arm_length": np.full(2, 0.3)})
    want = np.array([_tilt(100, math.sqrt(3) * r) for r in radii])
    np.testing.assert_allclose(out["curl_margin"], 2 * math.pi - want, rtol=1e-9)
    assert out["curl_margin"][0] < 0 < out["curl_margin"][1]
    assert "curl_margin" in cls.margins


@pytest.mark.parametrize("model", ["foldable", "chain"])
def test_the_curl_limit_is_named_as_a_full_turn(model):
    from design.report import _margin_meaning

    cls = problem_class(model)
    assert "full turn" in _margin_meaning(cls(cls.default_params()))["curl_margin"]
