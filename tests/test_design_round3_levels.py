"""Epsilon levels of an objective that is constant on the front: one level, not
``epsilon_points`` copies of it (each copy is another identical NLP solve per combination
and level of the other objectives, reported as another design)."""
import pytest

from design.optimiser import epsilon_levels, run_study, sample_stage
from design.study import parse_study


def _study(variables, objectives, points=4):
    return parse_study({"study": {"name": "lv", "model": "foldable"}, "variables": variables,
                        "objectives": objectives,
                        "optimiser": {"epsilon_points": points, "refine": 0, "grid_points": 4}})


def test_a_constant_objective_gets_one_level_and_the_varying_one_all_of_its_levels():
    # valve_count is 4 for every foldable module; stowed_length varies with arm_length
    study = _study({"n_slices": 8, "radius": 0.04, "arm_length": {"min": 0.2, "max": 0.4}},
                   {"lateral_reach": "max", "valve_count": "min", "stowed_length": "min"})
    _, state = sample_stage(study, {"n_slices": 8})
    levels = epsilon_levels(study, [state])
    assert {lv["valve_count"] for lv in levels} == {4.0}
    assert len({lv["stowed_length"] for lv in levels}) == 4
    assert len(levels) == 4       # 4 x 1, not 4 x 4 identical pairs


def test_a_fully_fixed_design_with_four_objectives_is_evaluated_a_few_times_not_a_thousand():
    # Table 1 of paper 000: a = 0.1 m (R = a / sqrt 3), N = 16, L_full = 0.442 m
    study = _study({"n_slices": 16, "radius": 0.1 / 3 ** 0.5, "arm_length": 0.442},
                   {"lateral_reach": "max", "stowed_length": "min", "deployed_length": "min",
                    "mass": "min"}, points=10)
    res = run_study(study, workers=1)
    assert len(res.rows) <= 10
    assert len(res.pareto) == 1
    assert res.rows[res.pareto[0]]["deployed_length"] == pytest.approx(0.762)   # N T + L_full
