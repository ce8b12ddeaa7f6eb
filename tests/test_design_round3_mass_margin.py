"""A chain design whose module weighs more than the chain model's bound on a module (50 kg,
softctl.models.chain.params.MASS_MAX) is infeasible by its ``mass_margin``, named as the reason,
rather than a design the model then refuses to build (a workspace plot, a closed-loop check)."""
import numpy as np

from design.metrics import problem_class
from design.optimiser import run_study
from design.study import parse_study
from softctl.models.chain.params import MASS_MAX


def _study(radius, n_slices):
    return {
        "study": {"name": "heavy", "model": "chain"},
        "variables": {"n_segments": 1, "n_slices": n_slices, "stiffness": 2e5,
                      "arm_length": {"min": 0.2, "max": 0.44, "grid": 2}, "radius": radius},
        "objectives": {"reach": "max", "mass": "min"},
        "metrics": {"payload": 0.05},
        "optimiser": {"epsilon_points": 2, "refine": 0, "polish": False},
    }


def test_the_margin_is_the_bound_less_one_modules_mass():
    cls = problem_class("chain")
    problem = cls(cls.default_params(), {"payload": 0.05})
    vals = {"radius": np.array([0.3, 1.0]), "arm_length": np.array([0.44, 0.44]), "stiffness": np.array([2e5, 2e5])}
    one = problem.numeric({"n_segments": 1, "n_slices": 24}, vals)
    two = problem.numeric({"n_segments": 2, "n_slices": 24}, vals)
    np.testing.assert_allclose(one["mass_margin"], MASS_MAX - one["mass"], rtol=1e-12)
    # per module, not the chain's total: two modules weigh twice as much, the margin is the same
    np.testing.assert_allclose(two["mass"], 2 * one["mass"], rtol=1e-9)
    np.testing.assert_allclose(two["mass_margin"], one["mass_margin"], rtol=1e-9)
    assert one["mass_margin"][0] > 0 > one["mass_margin"][1]


def test_a_study_of_only_heavy_modules_has_no_feasible_design_and_names_the_mass():
    study = parse_study(_study({"min": 0.9, "max": 1.0, "grid": 2}, 24), "heavy.toml")
    res = run_study(study, workers=1)
    assert res.chosen is None
    assert not any(r["feasible"] for r in res.rows)
    why = {w["limit"]: w for w in res.infeasibility()}
    assert why["mass_margin"]["violated"] == len(res.rows)
    assert "50 kg" in why["mass_margin"]["text"]


def test_light_modules_of_the_same_study_stay_feasible_and_buildable():
    study = parse_study(_study({"min": 0.1, "max": 0.3, "grid": 2}, 24), "light.toml")
    res = run_study(study, workers=1)
    assert res.chosen is not None and all(r["mass_margin"] > 0 for r in res.rows if r["feasible"])
