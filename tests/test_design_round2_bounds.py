"""A design is "at its bound" only within a relative tolerance of the bound's own value (and of
the span): a 6.9e7 m design of a range 0.05 m .. 1e30 m is not at its lower bound 0.05 m."""
import dataclasses
from types import SimpleNamespace

from design.optimiser import ACTIVE_TOL
from design.report import active_limits
from design.study import parse_study


def _result(lower, upper, radius):
    study = parse_study({"study": {"name": "b", "model": "extensa"},
                         "variables": {"n_bellows": 6, "radius": {"min": 0.05, "max": 0.2}, "area": 2e-3},
                         "objectives": {"payload_capacity": "max"}}, "b.toml")
    # the bounds as a study that bypassed the range check would hold them
    var = dataclasses.replace(study.variables["radius"], lower=lower, upper=upper)
    study = dataclasses.replace(study, variables={**study.variables, "radius": var})
    row = {"n_bellows": 6, "radius": radius, "area": 2e-3}
    return SimpleNamespace(study=study, rows=[row])


def _bounds(res):
    return [a["text"] for a in active_limits(res, 0) if a["kind"] == "bound"]


def test_a_design_far_from_the_bound_of_a_huge_span_is_not_at_it_and_one_at_the_bound_is():
    assert _bounds(_result(0.05, 1e30, 6.9e7)) == []
    assert _bounds(_result(0.05, 1e30, 0.05 * (1 + 0.5 * ACTIVE_TOL))) == ["radius at its lower bound 0.05 m"]
    assert _bounds(_result(0.05, 0.2, 0.2 * (1 - 0.5 * ACTIVE_TOL))) == ["radius at its upper bound 0.2 m"]


def test_the_tolerance_is_relative_to_the_bound_value_as_well_as_to_the_span():
    # 3e-5 of the span 0.15 m is 4.5e-6 m: 9e-5 of the bound 0.05 m, within both tolerances
    assert _bounds(_result(0.05, 0.2, 0.05 + 3e-5 * 0.15)) == ["radius at its lower bound 0.05 m"]
    # a bound small against its span: 1e-5 m is 7e-5 of the span but 2e-4 of the bound 0.05 m
    assert _bounds(_result(0.05, 0.2, 0.05 + 1e-5 * 0.999)) == []
    # a span small against its bound: judged by the span
    assert _bounds(_result(1.0, 1.001, 1.0 + 2 * ACTIVE_TOL * 0.001)) == []
    assert _bounds(_result(1.0, 1.001, 1.0 + 0.5 * ACTIVE_TOL * 0.001)) == ["radius at its lower bound 1 m"]
