"""The chain design problem (identical foldable modules, n_segments an integer variable) against
independent computations: the single foldable model, the foldable design problem's closed forms,
the scipy solve of the whole chain's equilibrium written in tests/test_chain_independent.py,
finite differences, and brute force over a fine grid for the optimiser's answer."""
import dataclasses
import math

import numpy as np
import pytest

from design.metrics import FoldableDesign, problem_class
from design.optimiser import run_study
from design.study import parse_study
from softctl.models.foldable import FoldableModule
from test_chain_independent import independent

PAYLOAD = 0.05


@pytest.fixture(scope="module")
def problem():
    cls = problem_class("chain")
    return cls(cls.default_params(), {"payload": PAYLOAD})


DESIGNS = [(1, 0.10, 0.05), (1, 0.40, 0.08), (2, 0.10, 0.08), (2, 0.20, 0.06), (3, 0.10, 0.08)]


@pytest.mark.parametrize("n, arm, radius", DESIGNS)
def test_reach_lengths_and_mass_are_n_single_modules(problem, n, arm, radius):
    vals = {"arm_length": arm, "radius": radius}
    out = problem.numeric({"n_segments": n}, vals)
    single = problem.model({"n_segments": 1}, vals).models[0]
    assert isinstance(single, FoldableModule)
    p = single.params
    tip = FoldableModule(p).tip(np.full(3, p.p_max))          # the single model, straight at p_max
    assert abs(tip[0]) < 1e-12 and abs(tip[1]) < 1e-12
    assert out["reach"][0] == pytest.approx(n * tip[2], rel=0, abs=1e-12)
    fold = FoldableDesign(FoldableDesign.default_params()).numeric({}, vals)
    for name in ("stowed_length", "deployed_length", "mass"):
        assert out[name][0] == pytest.approx(n * fold[name][0], rel=1e-12), name
    assert out["valve_count"][0] == 4 * n


@pytest.mark.parametrize("n, arm, radius", [d for d in DESIGNS if d[0] < 3])
def test_tip_sag_matches_an_independent_solve_of_the_whole_chain(problem, n, arm, radius):
    vals = {"arm_length": arm, "radius": radius}
    out = problem.numeric({"n_segments": n}, vals)
    cp = problem.model({"n_segments": n}, vals).params
    assert cp.orientation == "horizontal" and cp.gravity == pytest.approx(9.81)
    P = np.zeros(3 * n)
    loaded, _ = independent(cp, P, PAYLOAD)
    free, _ = independent(dataclasses.replace(cp, gravity=0.0), P, 0.0)
    down = cp.rotation.T @ np.array([0.0, 0.0, -1.0])         # world down in the base frame
    sag = float((loaded - free) @ down)
    assert sag > 1e-3                                          # it does sag
    assert out["tip_sag"][0] == pytest.approx(sag, rel=0, abs=1e-9)
    assert out["tip_deflection"][0] == pytest.approx(float(np.linalg.norm(loaded - free)), rel=0, abs=1e-9)
    assert out["validity_margin"][0] > 0


def test_sag_grows_with_segments_payload_and_arm_length(problem):
    cls = problem_class("chain")
    heavy = cls(cls.default_params(), {"payload": 0.2})
    arms = np.array([0.1, 0.2, 0.3])
    sags = [problem.numeric({"n_segments": n}, {"arm_length": arms})["tip_sag"] for n in (1, 2, 3)]
    assert np.all(np.diff(sags[0]) > 0)
    assert np.all(sags[1] > sags[0]) and np.all(sags[2] > sags[1])
    assert np.all(heavy.numeric({"n_segments": 2}, {"arm_length": arms})["tip_sag"] > sags[1])
    weightless = cls(cls.default_params(), {"gravity": 0.0})
    assert np.allclose(weightless.numeric({"n_segments": 3}, {"arm_length": arms})["tip_sag"], 0.0, atol=1e-15)


def test_casadi_metrics_and_gradients_match_the_numbers(problem):
    import casadi as ca

    z = ca.SX.sym("z", 2)
    ints = {"n_segments": 2}
    sym = problem.symbolic(ints, {"arm_length": z[0], "radius": z[1]})
    names = ["reach", "tip_sag", "mass", "stowed_length", "validity_margin"]
    f = ca.Function("f", [z], [ca.vertcat(*[sym[n] for n in names])])
    jac = ca.Function("j", [z], [ca.jacobian(ca.vertcat(*[sym[n] for n in names]), z)])
    x = np.array([0.22, 0.065])
    num = lambda v: np.array([problem.numeric(ints, {"arm_length": v[0], "radius": v[1]})[n][0] for n in names])
    assert np.allclose(np.asarray(f(x)).ravel(), num(x), rtol=0, atol=1e-12)
    h = 1e-6
    fd = np.stack([(num(x + h * e) - num(x - h * e)) / (2 * h) for e in np.eye(2)], axis=1)
    assert np.allclose(np.asarray(jac(x)), fd, rtol=1e-5, atol=1e-7)


SAG_MAX = 0.3


def _study(**optimiser):
    return parse_study({
        "study": {"name": "chain_reach_under_sag", "model": "chain"},
        "variables": {"n_segments": {"values": [1, 2, 3]}, "arm_length": {"min": 0.1, "max": 0.44, "grid": 5},
                      "radius": 0.08},
        "objectives": {"reach": "max"},
        "constraints": {"tip_sag": {"max": SAG_MAX}, "stowed_length": {"max": 1.0}},
        "metrics": {"payload": PAYLOAD},
        "optimiser": {"epsilon_points": 2, "refine": 0, **optimiser},
    }, "<test>")


def test_optimiser_finds_the_brute_force_best_number_of_segments_and_arm(problem):
    res = run_study(_study(), workers=1)
    feas = [r for r in res.rows if r["feasible"]]
    best = max(feas, key=lambda r: r["reach"])
    # brute force: every n on a fine grid of the arm length, the same metrics by numbers
    grid = np.linspace(0.1, 0.44, 3401)
    brute = []
    for n in (1, 2, 3):
        m = problem.numeric({"n_segments": n}, {"arm_length": grid, "radius": np.full_like(grid, 0.08)})
        ok = (m["tip_sag"] <= SAG_MAX) & (m["stowed_length"] <= 1.0) & (m["validity_margin"] >= 0)
        if ok.any():
            k = int(np.argmax(np.where(ok, m["reach"], -np.inf)))
            brute.append((float(m["reach"][k]), n, float(grid[k])))
    b_reach, b_n, b_arm = max(brute)
    assert int(best["n_segments"]) == b_n == 2                  # a second module beats a longer arm
    assert best["reach"] >= b_reach - 1e-6                      # at least the grid's best ...
    assert best["reach"] <= b_reach + (grid[1] - grid[0]) + 1e-6   # ... within one grid step of it
    assert best["arm_length"] == pytest.approx(b_arm, abs=2 * (grid[1] - grid[0]))
    # and at the optimum the sag limit is active, by the independent solve
    vals = {"arm_length": float(best["arm_length"]), "radius": 0.08}
    cp = problem.model({"n_segments": b_n}, vals).params
    P = np.zeros(3 * b_n)
    loaded, _ = independent(cp, P, PAYLOAD)
    free, _ = independent(dataclasses.replace(cp, gravity=0.0), P, 0.0)
    sag = float((loaded - free) @ (cp.rotation.T @ np.array([0.0, 0.0, -1.0])))
    assert sag == pytest.approx(SAG_MAX, abs=1e-6)


def test_study_file_refuses_zero_segments():
    from softctl.errors import FileFormatError

    with pytest.raises(FileFormatError, match="n_segments value 0 is below the allowed minimum 1"):
        parse_study({"study": {"name": "x", "model": "chain"}, "variables": {"n_segments": {"values": [0, 1]}},
                     "objectives": {"reach": "max"}}, "<test>")
