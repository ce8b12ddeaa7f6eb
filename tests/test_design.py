"""Design package: metrics against closed forms and the model's public API, gradients
against finite differences, the optimiser against brute-force enumeration, study-file
errors, the command line."""
import itertools
import json
import math

import casadi as ca
import numpy as np
import pytest
from _design_helpers import assert_same_rows
from scipy.optimize import brentq

from design.metrics import ExtensaDesign
from design.optimiser import evaluate_combination, finish, non_dominated, run_study
from design.study import load_study, parse_study
from softctl.errors import FileFormatError
from softctl.models.extensa import BellowsArm, BellowsArmParams

G = 9.81
BASE = BellowsArmParams()


def problem(**settings):
    return ExtensaDesign(BASE, settings)


def eq18_max_bending(n, radius, area, k=BASE.stiffness, dp=BASE.p_max - BASE.p_min):
    """Paper eq. 18 at the best corner: |sum_{i<n/2} e_i| = sin(pi m/n)/sin(pi/n), m = n//2."""
    m = n // 2
    phi = dp * math.sin(math.pi * m / n) / math.sin(math.pi / n)
    return phi / (n * k * radius / (2 * area))


# ----------------------------------------------------------------------------------
# the papers' design remark (ExtenSA eq. 18)
# ----------------------------------------------------------------------------------

@pytest.mark.parametrize("n", [3, 4, 6, 7])
def test_bending_grows_with_area_and_shrinks_with_radius(n):
    pb = problem()
    areas = np.linspace(1e-3, 4e-3, 7)
    radii = np.linspace(0.05, 0.2, 7)
    a = pb.numeric({"n_bellows": n}, {"radius": np.full(7, 0.11), "area": areas})["max_bending"]
    r = pb.numeric({"n_bellows": n}, {"radius": radii, "area": np.full(7, 2.8e-3)})["max_bending"]
    assert np.all(np.diff(a) > 0) and np.all(np.diff(r) < 0)
    # linear in A, inverse in R: the closed form of eq. 18
    np.testing.assert_allclose(a, [eq18_max_bending(n, 0.11, x) for x in areas], rtol=1e-12)
    np.testing.assert_allclose(r, [eq18_max_bending(n, x, 2.8e-3) for x in radii], rtol=1e-12)


def test_bending_gradient_signs_from_casadi():
    pb = problem()
    x = ca.SX.sym("x", 2)
    e = pb.symbolic({"n_bellows": 6}, {"radius": x[0], "area": x[1]})
    f = ca.Function("f", [x], [ca.jacobian(e["max_bending"], x), e["max_bending"]])
    for R, A in [(0.11, 2.8e-3), (0.06, 1.2e-3), (0.18, 3.9e-3)]:
        J, alpha = (np.array(v).ravel() for v in f([R, A]))
        assert J[0] < 0 < J[1]
        # alpha = c A / R exactly: d/dR = -alpha/R, d/dA = alpha/A
        np.testing.assert_allclose(J, [-alpha[0] / R, alpha[0] / A], rtol=1e-10)


# ----------------------------------------------------------------------------------
# other metrics against closed forms and the model's public API
# ----------------------------------------------------------------------------------

def test_corner_search_finds_the_maximum_over_all_corners():
    """The arc corners reach the largest bending of all 2**n corners of the pressure box."""
    for n in (3, 4, 5):
        params = BASE.replace(n_bellows=n, radius=0.09, area=2.1e-3)
        corners = np.array(list(itertools.product([params.p_min, params.p_max], repeat=n)))
        best = BellowsArm(params).evaluate(corners).alpha.max()
        got = problem().numeric({"n_bellows": n}, {"radius": 0.09, "area": 2.1e-3})["max_bending"]
        np.testing.assert_allclose(got, best, rtol=1e-12)


def test_stiffness_lengths_mass_and_fit_closed_forms():
    n, R, A = 6, 0.11, 2.8e-3
    m = problem().numeric({"n_bellows": n}, {"radius": R, "area": A})
    k = BASE.stiffness
    np.testing.assert_allclose(m["axial_stiffness"], n * k, rtol=1e-9)
    np.testing.assert_allclose(m["bending_stiffness"], n * k * R ** 2 / 2, rtol=1e-9)
    np.testing.assert_allclose(m["length_min"], BASE.rest_length + A * BASE.p_min / k, rtol=1e-12)
    np.testing.assert_allclose(m["length_max"], BASE.rest_length + A * BASE.p_max / k, rtol=1e-12)
    np.testing.assert_allclose(m["length_max_margin"], BASE.length_max - m["length_max"], rtol=1e-12)
    # Table I: the ExtenSA weighs 800 g; the default densities reproduce it within 2 %
    assert abs(m["mass"][0] - 0.8) < 0.016
    # six bellows on a hexagon: neighbours are R apart; d_out = sqrt(4A/pi)
    np.testing.assert_allclose(m["fit_margin"], R - math.sqrt(4 * A / math.pi), rtol=1e-12)
    touching = problem().numeric({"n_bellows": n}, {"radius": R, "diameter": R})
    assert abs(touching["fit_margin"][0]) < 1e-15


@pytest.mark.parametrize("n,R,A", [(6, 0.11, 2.8e-3), (5, 0.08, 1.5e-3), (3, 0.15, 3.5e-3)])
def test_payload_capacity_meets_the_loss_threshold_in_the_model(n, R, A):
    loss = 0.1
    cap = problem(payload_loss=loss).numeric({"n_bellows": n}, {"radius": R, "area": A})["payload_capacity"][0]
    arm = BellowsArm(BASE.replace(n_bellows=n, radius=R, area=A))
    worst = []
    for kk in sorted({n // 2, n - n // 2}):
        P = np.array([BASE.p_max if i < kk else BASE.p_min for i in range(n)])
        a0 = arm.evaluate(P).alpha
        # the model's own exact eq. 19 (hanging payload), root found independently
        root = brentq(lambda m: 1 - arm.evaluate(P, payload=m).alpha / a0 - loss, 1e-6, 1e3, xtol=1e-12)
        worst.append(root)
    np.testing.assert_allclose(cap, min(worst), rtol=1e-9)
    # wider stance carries more: capacity grows with the radius
    caps = problem().numeric({"n_bellows": n}, {"radius": np.array([R, 1.2 * R]), "area": A})
    assert caps["payload_capacity"][1] > caps["payload_capacity"][0]


def test_payload_capacity_against_full_force_balance(rng):
    """Random designs: at the capacity the model's general force balance (``equilibrium``,
    Newton on the per-bellows forces, an implementation independent of eq. 19's closed
    form) loses exactly ``payload_loss`` of the bending; designs past half a turn are
    flagged infeasible by ``curl_margin``."""
    from softctl.models.extensa import equilibrium

    pb = problem()
    for n in (3, 6, 8):
        R, A = rng.uniform(0.05, 0.2, 40), rng.uniform(1e-3, 4e-3, 40)
        m = pb.numeric({"n_bellows": n}, {"radius": R, "area": A})
        np.testing.assert_allclose(m["curl_margin"], math.pi - m["max_bending"], rtol=1e-15)
        for i in np.flatnonzero(m["curl_margin"] > 0):
            p = BASE.replace(n_bellows=n, radius=float(R[i]), area=float(A[i]))
            losses = []
            for kk in sorted({n // 2, n - n // 2}):
                P = np.array([p.p_max if j < kk else p.p_min for j in range(n)])
                a0 = equilibrium(p, P)["alpha"]
                losses.append(1 - equilibrium(p, P, payload=m["payload_capacity"][i])["alpha"] / a0)
            assert abs(max(losses) - 0.1) < 1e-9


# ----------------------------------------------------------------------------------
# CasADi gradients of the metrics against finite differences of the numeric metrics
# ----------------------------------------------------------------------------------

NLP_METRICS = ["max_bending", "reach", "lateral_reach", "length_min", "length_max", "axial_stiffness",
               "bending_stiffness", "mass", "fit_margin", "curl_margin", "length_min_margin",
               "length_max_margin"]


@pytest.mark.parametrize("n", [4, 6, 7])
def test_casadi_gradients_match_finite_differences(n, rng):
    pb = problem(bellows_gap=0.004, outer_diameter_ratio=1.1)
    names = ["radius", "area", "rest_length"]
    x = ca.SX.sym("x", 3)
    e = pb.symbolic({"n_bellows": n}, dict(zip(names, [x[0], x[1], x[2]])))
    jac = ca.Function("j", [x], [ca.jacobian(ca.vertcat(*[e[m] for m in NLP_METRICS]), x)])
    for _ in range(3):
        x0 = np.array([rng.uniform(0.06, 0.18), rng.uniform(1e-3, 4e-3), rng.uniform(0.15, 0.3)])
        J = np.array(jac(x0))
        h = 1e-6 * x0
        for j in range(3):
            up, dn = x0.copy(), x0.copy()
            up[j] += h[j]
            dn[j] -= h[j]
            fu = pb.numeric({"n_bellows": n}, dict(zip(names, up)))
            fd = pb.numeric({"n_bellows": n}, dict(zip(names, dn)))
            fdj = np.array([(fu[m][0] - fd[m][0]) / (2 * h[j]) for m in NLP_METRICS])
            scale = np.maximum(np.abs(fdj), np.abs(np.array([fu[m][0] for m in NLP_METRICS])) / x0[j])
            np.testing.assert_allclose(J[:, j], fdj, atol=1e-6 * scale.max(), rtol=1e-5)


def test_payload_capacity_gradient_by_implicit_function_matches_fd():
    """The NLP sees the capacity through the constraint c(m, x) = 0; its implicit
    derivative -c_x / c_m must be the derivative of the numeric capacity."""
    pb = problem()
    n = 6
    x = ca.SX.sym("x", 2)
    m = ca.SX.sym("m")
    e = pb.symbolic({"n_bellows": n}, {"radius": x[0], "area": x[1]}, payload=m)
    c = e["payload_constraints"][0]
    f = ca.Function("f", [x, m], [ca.jacobian(c, x), ca.jacobian(c, m)])
    x0 = np.array([0.12, 2.2e-3])
    cap = lambda v: pb.numeric({"n_bellows": n}, {"radius": v[0], "area": v[1]})["payload_capacity"][0]
    m0 = cap(x0)
    cx, cm = (np.array(v).ravel() for v in f(x0, m0))
    implicit = -cx / cm[0]
    for j in range(2):
        h = 1e-5 * x0[j]
        d = np.zeros(2)
        d[j] = h
        fd = (cap(x0 + d) - cap(x0 - d)) / (2 * h)
        np.testing.assert_allclose(implicit[j], fd, rtol=1e-5)


# ----------------------------------------------------------------------------------
# optimiser against brute-force enumeration
# ----------------------------------------------------------------------------------

SMALL = {
    "study": {"name": "small", "model": "extensa"},
    "variables": {"n_bellows": {"values": [3, 4]}, "radius": {"min": 0.08, "max": 0.16, "grid": 17},
                  "area": 2.0e-3},
    "objectives": {"max_bending": "max", "payload_capacity": "max"},
    "optimiser": {"epsilon_points": 8},
}


def brute_force(study):
    """Same grid, evaluated through the model's public API only (all 2**n corners, brentq)."""
    loss = 0.1
    out = []
    for n in study.variables["n_bellows"].values:
        v = study.variables["radius"]
        for R in np.linspace(v.lower, v.upper, v.grid):
            arm = BellowsArm(BASE.replace(n_bellows=n, radius=float(R), area=2.0e-3))
            corners = np.array(list(itertools.product([BASE.p_min, BASE.p_max], repeat=n)))
            alpha = arm.evaluate(corners).alpha
            top = np.flatnonzero(alpha >= alpha.max() * (1 - 1e-12))
            caps = []
            for i in top:
                P = corners[i]
                caps.append(brentq(lambda m: 1 - arm.evaluate(P, payload=m).alpha / alpha[i] - loss,
                                   1e-6, 1e3, xtol=1e-13))
            out.append((n, float(R), float(alpha.max()), min(caps)))
    return out


def naive_front(points):
    """Non-dominated (maximise both) by the definition, O(n^2) loops."""
    front = []
    for p in points:
        if not any(q[0] >= p[0] and q[1] >= p[1] and (q[0] > p[0] or q[1] > p[1]) for q in points):
            front.append(p)
    return front


def test_optimiser_front_matches_brute_force_enumeration():
    study = parse_study(SMALL)
    rows = [r for c in study.integer_combinations() for r in evaluate_combination(study, c)]
    brute = brute_force(study)
    bf = naive_front([(b[2], b[3]) for b in brute])
    # (a) the grid stage evaluates the same designs to the same numbers
    grid = [r for r in rows if r["source"] == "grid"]
    assert len(grid) == len(brute)
    g = sorted((r["n_bellows"], r["radius"], r["max_bending"], r["payload_capacity"]) for r in grid)
    np.testing.assert_allclose(np.array(g), np.array(sorted(brute)), rtol=1e-9)
    grid_res = finish(study, [dict(r) for r in grid])
    got = sorted((r["max_bending"], r["payload_capacity"]) for r in grid_res.pareto_rows())
    np.testing.assert_allclose(np.array(got), np.array(sorted(bf)), rtol=1e-9)
    # (b) the full optimiser: no brute-force design beats a Pareto design, and every
    # brute-force non-dominated design is matched or beaten by a Pareto design
    res = finish(study, rows)
    par = np.array([(r["max_bending"], r["payload_capacity"]) for r in res.pareto_rows()])
    B = np.array(bf)
    tol = 1e-7
    for p in par:
        beaten = np.all(B >= p * (1 + tol), axis=1)
        assert not beaten.any(), p
    for b in B:
        assert np.any(np.all(par >= b * (1 - tol), axis=1)), b
    # the NLP solutions lie on the continuous front between grid points: at each
    # epsilon level the best bending beats the best grid design meeting that level
    nlp = [r for r in res.pareto_rows() if r["source"] == "nlp"]
    assert len(nlp) >= 6
    for r in nlp:
        ok = B[B[:, 1] >= r["payload_capacity"] * (1 - 1e-9)]
        if len(ok):
            assert r["max_bending"] >= ok[:, 0].max() * (1 - tol)


def test_non_dominated_matches_definition(rng):
    F = rng.random((300, 2))
    F[::7] = F[3]   # duplicates: kept once
    mask = non_dominated(-F)
    got = {tuple(p) for p in F[mask]}
    want = {tuple(p) for p in naive_front([tuple(p) for p in F])}
    assert got == want and mask.sum() == len(want)


# ----------------------------------------------------------------------------------
# study files
# ----------------------------------------------------------------------------------

def write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


HEAD = '[study]\nname = "t"\nmodel = "extensa"\n[objectives]\nmax_bending = "max"\n'


@pytest.mark.parametrize("body,words", [
    ('[study]\nname = "t"\nmodel = "robot"\n', ["[study].model", "'robot'", "extensa"]),
    (HEAD + "[variables]\nradios = 0.1\n", ["[variables].radios", "radius", "n_bellows"]),
    (HEAD + "[variabels]\n", ["[top level].variabels", "variables", "objectives"]),
    ('[study]\nname = "t"\nmodel = "extensa"\n[objectives]\nmax_bending = "maximise"\n',
     ["[objectives].max_bending", "'maximise'", "max, min"]),
    ('[study]\nname = "t"\nmodel = "extensa"\n[objectives]\nbend = "max"\n',
     ["[objectives].bend", "max_bending", "payload_capacity"]),
    (HEAD + "[variables]\nn_bellows = { values = [2, 3] }\n", ["[variables].n_bellows", "2", "minimum 3"]),
    (HEAD + "[variables]\nn_bellows = { values = [3.5] }\n", ["[variables].n_bellows", "3.5", "integer"]),
    (HEAD + "[variables]\nradius = -0.1\n", ["[variables].radius", "-0.1", "> 0 m"]),
    (HEAD + "[variables]\nn_bellows = 2\n", ["[variables].n_bellows", "2", "minimum 3"]),
    (HEAD + "[variables]\nradius = { min = 0.2, max = 0.1 }\n", ["[variables].radius", "0.2", "0.1"]),
    (HEAD + "[variables]\nradius = { min = 0.1 }\n", ["[variables].radius", "min and max"]),
    (HEAD + "[variables]\nradius = { lo = 0.1, hi = 0.2 }\n", ["[variables.radius].lo", "min, max, grid"]),
    (HEAD + "[variables]\narea = 1e-3\ndiameter = 0.03\n", ["area", "diameter", "only one"]),
    (HEAD + "[constraints]\npayload_capacity = { max = 3 }\n", ["payload_capacity", "min"]),
    (HEAD + "[constraints]\nmass = 1.0\n", ["[constraints].mass", "min = ..., max = ..."]),
    (HEAD + "[params]\nradius = 0.1\n", ["[params].radius", "[variables]"]),
    (HEAD + "[params]\np_max = -200000.0\n", ["[params]", "p_min", "p_max"]),
    (HEAD + "[metrics]\npayload_loss = 1.5\n", ["[metrics].payload_loss", "0 < payload_loss < 1"]),
    (HEAD + "[optimiser]\nepsilon_points = 1\n", ["[optimiser].epsilon_points", ">= 2"]),
    ('[study]\nname = "t"\nmodel = "extensa"\n', ["[objectives]", "max_bending"]),
    (HEAD + "[variables\n", ["invalid TOML"]),
])
def test_bad_study_files_name_the_key_and_allowed_values(tmp_path, body, words):
    p = write(tmp_path, body)
    with pytest.raises(FileFormatError) as ei:
        load_study(p)
    msg = str(ei.value)
    assert str(p) in msg
    for w in words:
        assert w in msg, (w, msg)


def test_shipped_extensa_study_parses():
    from design import study_path

    s = load_study(study_path("extensa_bending_payload"))
    assert s.model == "extensa" and [m for m, _ in s.objectives] == ["max_bending", "payload_capacity"]
    assert s.variables["n_bellows"].values == (3, 4, 5, 6, 7, 8)
    assert s.free_names == ["radius", "area"]


# ----------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------

def small_file(tmp_path):
    lines = ['[study]', 'name = "small"', 'model = "extensa"', '[variables]',
             'n_bellows = { values = [3, 4] }', 'radius = { min = 0.08, max = 0.16, grid = 9 }',
             'area = 2.0e-3', '[objectives]', 'max_bending = "max"', 'payload_capacity = "max"',
             '[optimiser]', 'epsilon_points = 5']
    return write(tmp_path, "\n".join(lines) + "\n")


def test_cli_run_json_csv_plots(tmp_path, capsys):
    from softctl.cli.main import main

    study = small_file(tmp_path)
    out, plot = tmp_path / "r.csv", tmp_path / "p.png"
    with pytest.raises(SystemExit) as ei:
        main(["design", "run", str(study), "--out", str(out), "--plot", str(plot), "--json"])
    assert ei.value.code == 0
    cap = capsys.readouterr()
    assert cap.err == ""            # --json: no progress bar
    lines = cap.out.strip().splitlines()
    assert len(lines) == 1
    doc = json.loads(lines[0])
    assert doc["study"] == "small" and doc["pareto"] and doc["chosen"]["pareto"]
    import csv

    rows = list(csv.DictReader(out.open()))
    assert len(rows) == doc["evaluated"]
    assert sum(r["pareto"] == "true" for r in rows) == len(doc["pareto"])
    assert {r["source"] for r in rows} == {"grid", "nlp"}
    # the Pareto set printed is the non-dominated set of the CSV's feasible rows
    F = np.array([(float(r["max_bending"]), float(r["payload_capacity"])) for r in rows
                  if r["feasible"] == "true"])
    assert non_dominated(-F).sum() == len(doc["pareto"])
    assert plot.stat().st_size > 10000 and (tmp_path / "p_workspace.png").stat().st_size > 10000


def test_cli_progress_on_stderr_and_errors_exit_2(tmp_path, capsys):
    from softctl.cli.main import main

    study = small_file(tmp_path)
    with pytest.raises(SystemExit) as ei:
        main(["design", "run", str(study), "--workers", "1"])
    assert ei.value.code == 0
    cap = capsys.readouterr()
    assert "2/2 combinations" in cap.err and "Pareto front" in cap.out
    bad = write(tmp_path, HEAD + "[variables]\nradios = 0.1\n")
    for argv in (["design", "run", str(bad)],
                 ["design", "run", str(study), "--executor", "cloud"],
                 ["design", "run", str(tmp_path / "missing.toml")]):
        with pytest.raises(SystemExit) as ei:
            main(argv)
        assert ei.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("softctl: error: ") and err.count("\n") == 1


def test_local_process_pool_matches_in_process(tmp_path):
    study = load_study(small_file(tmp_path))
    a = run_study(study, workers=1)
    b = run_study(study, workers=2)
    assert "process pool" in b.executor
    assert [r["id"] for r in a.rows] == [r["id"] for r in b.rows]
    assert_same_rows(a.rows, b.rows)


def test_misspelt_names_are_not_silently_ignored():
    from softctl.errors import ParameterError

    with pytest.raises(ParameterError, match="payload_los.*payload_loss"):
        ExtensaDesign(BASE, {"payload_los": 0.2})
    with pytest.raises(ParameterError, match="radious.*radius"):
        problem().numeric({"n_bellows": 6}, {"radious": 0.1})
    with pytest.raises(ParameterError, match="n_belows.*n_bellows"):
        problem().numeric({"n_belows": 6}, {"radius": 0.1})


def test_approximate_capacity_is_the_eq20_closed_form():
    """With eq. 20 the scale alpha'/alpha = C1 / (C1 + m g l / (2 A R)) does not depend on
    the bending, so the capacity has a closed form; the root find must reproduce it."""
    t = 0.1
    for n, R, A in [(6, 0.11, 2.8e-3), (5, 0.08, 1.5e-3)]:
        m = problem(payload_loss=t).numeric({"n_bellows": n}, {"radius": R, "area": A})
        c1 = n * BASE.stiffness * R / (2 * A)
        caps = []
        for kk in sorted({n // 2, n - n // 2}):
            length = BASE.rest_length + A * (kk * BASE.p_max + (n - kk) * BASE.p_min) / (n * BASE.stiffness)
            caps.append(2 * A * R * c1 * t / ((1 - t) * G * length))
        np.testing.assert_allclose(m["payload_capacity_approx"], min(caps), rtol=1e-9)
        # at these large bends (> 90 deg) the exact eq. 19 carries more than eq. 20 says
        assert m["payload_capacity"][0] > m["payload_capacity_approx"][0]
