"""Design studies stay inside the models' validity: a chain whose weight crushes a foldable
slice (``L_i <= 0``) is infeasible with that reason and gets no sag; study bounds that leave no
room for a valid geometry (bellows that cannot fit, ``D > a^2`` at every radius) are refused
with the value and the limit; ``design.chain`` imports on its own.

References are independent of the code under test: the fit and validity limits by hand from
MODELS.md (``2 R sin(pi/n) >= d_out + gap``; one bellows at ``p_max``: ``D = 4/3 dL^2 <= a^2``),
the crushed slice from the chain model's own raising path (``Chain.evaluate``)."""
import math
import subprocess
import sys

import numpy as np
import pytest

from _cli import run
from design.metrics import problem_class
from design.optimiser import run_study
from design.study import parse_study
from softctl.errors import FileFormatError, GeometryError
from softctl.models.chain import Chain, ChainParams, Segment
from softctl.models.foldable import FoldableParams


def _chain_study(radius, arm=(0.10, 0.44)):
    return {
        "study": {"name": "crush", "model": "chain"},
        "variables": {"n_segments": {"values": [1, 2]},
                      "arm_length": {"min": arm[0], "max": arm[1], "grid": 3}, "radius": radius},
        "objectives": {"reach": "max", "tip_sag": "min"},
        "metrics": {"payload": 0.05},
        "optimiser": {"epsilon_points": 3, "refine": 0, "polish": False},
    }


def test_chain_design_with_an_80_m_radius_gets_no_sag_and_says_the_slices_are_crushed():
    cls = problem_class("chain")
    problem = cls(cls.default_params(), {"payload": 0.05})
    vals = {"radius": np.array([0.08, 80.0]), "arm_length": np.array([0.44, 0.44])}
    out = problem.numeric({"n_segments": 1}, vals)
    # the chain model itself refuses the 80 m module: it weighs 2.8e5 kg, above the 50 kg bound
    # of a module (and its slices would be crushed in the sag pose)
    with pytest.raises(GeometryError, match=r"mass of [0-9.e+]+ kg, above the limit 50 kg"):
        problem.model({"n_segments": 1}, {"radius": 80.0, "arm_length": 0.44})
    assert out["mass_margin"][1] < 0 < out["mass_margin"][0]
    fine = problem.model({"n_segments": 1}, {"radius": 0.08, "arm_length": 0.44})
    fine.evaluate(np.zeros(3))
    # the 80 m design: no sag, no deflection (was -0.00049 m), a negative slice margin
    assert np.isnan(out["tip_sag"][1]) and np.isnan(out["tip_deflection"][1])
    assert out["slice_length_margin"][1] < 0
    assert out["validity_margin"][1] > 0          # D <= a^2 holds: the slices are what fails
    # the 8 cm design: a positive sag, slices compressed by the weight but longer than zero
    p = cls.default_params()
    assert out["tip_sag"][0] > 1e-3
    assert 0 < out["slice_length_margin"][0] < p.rest_length


def test_chain_study_with_crushed_slices_has_no_feasible_design_and_names_them():
    """80 m is refused up front now (above the foldable radius limit); a 1 m module on soft
    1000 N/m slices is inside every bound and still crushed by the chain's weight."""
    with pytest.raises(FileFormatError, match=r"crush\.toml: \[variables\]\.radius = 80 m is above the limit 1 m "):
        parse_study(_chain_study(80.0), "crush.toml")
    data = _chain_study(1.0)
    data["variables"]["stiffness"] = 1000.0
    study = parse_study(data, "crush.toml")
    res = run_study(study, workers=1)
    assert res.chosen is None
    assert not any(r["feasible"] for r in res.rows)
    assert all(not math.isfinite(r["tip_sag"]) for r in res.rows)
    why = res.infeasibility()
    assert why[0]["limit"] == "slice_length_margin"
    assert why[0]["violated"] == len(res.rows) and why[0]["only_this"] == len(res.rows)
    assert why[0]["best"] < 0
    assert "crushed" in why[0]["text"]


def test_chain_study_over_a_wide_radius_range_keeps_the_valid_designs_only():
    data = _chain_study({"min": 0.05, "max": 1.0, "grid": 3}, arm=(0.10, 0.44))
    data["variables"]["stiffness"] = 1000.0
    study = parse_study(data, "wide.toml")
    res = run_study(study, workers=1)
    feasible = [r for r in res.rows if r["feasible"]]
    assert feasible
    for r in feasible:
        assert r["slice_length_margin"] > 0 and r["tip_sag"] > 0
    for r in res.rows:
        if r["slice_length_margin"] < 0:
            assert not r["feasible"] and not math.isfinite(r["tip_sag"])


def test_chain_workspace_leaves_out_poses_whose_slices_are_crushed():
    """Upright, a 45 kg payload on a soft module: low pressures crush the slices (the numeric
    model refuses them), high pressures carry it. The sampled workspace must hold only poses
    the model accepts."""
    seg = FoldableParams(n_slices=4, stiffness=5000.0, side=0.3, arm_length=0.0,
                         arm_length_full=0.2, arm_length_empty=0.1)
    chain = Chain(ChainParams(segments=(Segment("foldable", seg),), orientation="upright", payload=45.0))
    ws = chain.sample_workspace(100, seed=0)
    assert chain.workspace_dropped > 0
    assert len(ws.tips) + chain.workspace_dropped == 108          # 8 corners and 100 samples
    for p in ws.pressures:
        chain.evaluate(p)                                          # raises if the pose were crushed
    with pytest.raises(GeometryError, match=r"^chain segment 1 \(foldable\) under the weight it carries: "
                                            r"bellows \d slice length L\d = -"):
        chain.evaluate(np.zeros(3))
    raw = chain.raw(np.zeros((1, 3)), unconverged="nan")
    assert np.all(np.isnan(raw["tip"]))
    assert np.min(raw["s1.slice_lengths"]) < 0                    # kept: by how much


def _extensa(n, radius, area=2.0e-3, metrics=None):
    return {"study": {"name": "fit", "model": "extensa"},
            "variables": {"n_bellows": n, "radius": radius, "area": area},
            "objectives": {"max_bending": "max"}, "metrics": metrics or {}}


def test_extensa_bounds_where_the_bellows_never_fit_are_refused_with_value_and_limit():
    # 64 bellows of d = sqrt(4 A / pi) = 0.0505 m, ratio 1.1, gap 5 mm: R >= (1.1 d + 0.005) / (2 sin(pi/64))
    d = math.sqrt(4 * 2.0e-3 / math.pi)
    need = (1.1 * d + 0.005) / (2 * math.sin(math.pi / 64))
    data = _extensa(64, {"min": 0.05, "max": 0.2}, metrics={"outer_diameter_ratio": 1.1, "bellows_gap": 0.005})
    with pytest.raises(FileFormatError) as ei:
        parse_study(data, "fit.toml")
    msg = str(ei.value)
    assert msg.startswith("fit.toml: [variables].radius.max = 0.2 m is below the limit ")
    assert f"{need:.6g} m" in msg and "n_bellows = 64" in msg and "2 R sin(pi/64) >= d_out + gap" in msg
    # how many do fit at 0.2 m: the largest n with 2 R sin(pi/n) >= d_out + gap
    n_fit = max(n for n in range(3, 200) if 2 * 0.2 * math.sin(math.pi / n) >= 1.1 * d + 0.005)
    assert msg.endswith(f"; at radius 0.2 m at most {n_fit} fit")
    # a fixed radius is named as such; a list of bellows counts names the one that cannot fit
    with pytest.raises(FileFormatError, match=r"\[variables\]\.radius = 0\.08 m is below the limit .* n_bellows = 12"):
        parse_study(_extensa({"values": [6, 12]}, 0.08), "fit.toml")
    # a range that only starts below the limit is sampled (its small radii are infeasible)
    parse_study(_extensa(64, {"min": 0.05, "max": 0.6}), "fit.toml")


def _foldable(variables):
    return {"study": {"name": "fold", "model": "foldable"}, "variables": variables,
            "objectives": {"reach": "max"}}


def test_foldable_bounds_outside_the_fit_or_the_papers_validity_are_refused():
    # fit: a = sqrt(3) R >= d_out = (0.05 / 0.0488) d_in
    need_fit = 0.05 / math.sqrt(3)
    with pytest.raises(FileFormatError) as ei:
        parse_study(_foldable({"n_slices": 6, "radius": {"min": 0.001, "max": 0.002}}), "fold.toml")
    msg = str(ei.value)
    assert "[variables].radius.max = 0.002 m is below the limit" in msg and f"{need_fit:.6g} m" in msg
    # validity: one bellows at p_max elongates dL = p S / k; D = 4/3 dL^2 <= a^2 = 3 R^2
    k = 100.0
    dl = 0.1e6 * math.pi * 0.0488 ** 2 / 4 / k
    need = 2 * dl / math.sqrt(3) / math.sqrt(3)
    with pytest.raises(FileFormatError) as ei:
        parse_study(_foldable({"n_slices": 6, "radius": 0.5, "stiffness": k}), "fold.toml")
    msg = str(ei.value)
    assert "[variables].radius = 0.5 m is below the limit" in msg and f"{need:.6g} m" in msg
    assert "dL/a <= sqrt(3)/2" in msg
    # the most favourable bound counts: a stiffness range whose top keeps it valid is sampled
    parse_study(_foldable({"n_slices": 6, "radius": 0.5, "stiffness": {"min": 100.0, "max": 23000.0}}), "fold.toml")
    # a radius the study leaves to the model's default ([params].side) is named so
    data = _foldable({"n_slices": 6})
    data["params"] = {"side": 0.001}
    with pytest.raises(FileFormatError, match=r"radius = 0\.000577\d* m \(not set: the model's default\)"):
        parse_study(data, "fold.toml")


def test_the_cli_refuses_impossible_bounds_in_one_line_with_status_2(tmp_path, capsys):
    f = tmp_path / "tiny.toml"
    f.write_text('[study]\nname = "tiny"\nmodel = "chain"\n[variables]\nn_segments = 2\n'
                 'radius = { min = "1 mm", max = "2 mm" }\n[objectives]\nreach = "max"\n')
    code, out, err = run(capsys, "design", "run", str(f))
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"softctl: error: {f}: [variables].radius.max = 0.002 m is below the limit ")
    assert "Traceback" not in err


def test_design_chain_imports_on_its_own():
    code = ("from design.chain import ChainDesign; from design.metrics import PROBLEMS; "
            "assert PROBLEMS['chain'] is ChainDesign; print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


def test_a_single_value_range_says_how_to_fix_the_variable():
    data = _extensa(6, {"min": "10 cm", "max": "100 mm"})
    with pytest.raises(FileFormatError) as ei:
        parse_study(data, "one.toml")
    assert str(ei.value) == ("one.toml: [variables].radius: min = '10 cm' must be smaller than max = '100 mm' "
                             "(to fix radius at one value, write radius = '10 cm')")


def test_chain_sag_pose_outside_the_pressure_limits_is_refused():
    data = _chain_study(0.08)
    data["metrics"]["sag_pressure"] = "5 MPa"      # the module's limits are [0, 0.1] MPa
    with pytest.raises(FileFormatError) as ei:
        parse_study(data, "sag.toml")
    assert str(ei.value) == ("sag.toml: [metrics]: sag_pressure = 5e+06 Pa is outside the pressure limits "
                             "[p_min, p_max] = [0, 100000] Pa of the module")
    data["metrics"]["sag_pressure"] = "0.1 MPa"    # at the limit: a pose the module reaches
    assert parse_study(data, "sag.toml").metric_settings["sag_pressure"] == pytest.approx(1e5)


@pytest.mark.parametrize("model, setting, value, text", [
    ("foldable", "outer_diameter_ratio", 0.5, "outer_diameter_ratio = 0.5 is outside (1, inf)"),
    ("chain", "outer_diameter_ratio", 1.0, "outer_diameter_ratio = 1 is outside (1, inf)"),
    ("chain", "arm_fold_ratio", 2.0, "arm_fold_ratio = 2 is outside (0, 1]"),
    ("extensa", "outer_diameter_ratio", 0.9, "outer_diameter_ratio = 0.9 is outside [1, inf)"),
])
def test_geometry_settings_that_invert_the_bellows_or_the_arm_are_refused(model, setting, value, text):
    data = {"study": {"name": "s", "model": model}, "variables": {},
            "objectives": {"reach": "max"}, "metrics": {setting: value}}
    with pytest.raises(FileFormatError) as ei:
        parse_study(data, "s.toml")
    assert str(ei.value).startswith(f"s.toml: [metrics]: {text}: ")


def test_pareto_plot_labels_each_run_of_a_combination_once_and_the_chain_workspace_says_its_mount(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from design.plots import plot_design_workspace, plot_pareto

    res = run_study(parse_study(_chain_study(0.08), "plot.toml"), workers=1)
    par = res.pareto_rows()
    runs = [r["n_segments"] for i, r in enumerate(par) if i == 0 or r["n_segments"] != par[i - 1]["n_segments"]]
    assert len(par) > len(runs) >= 2               # several front designs share a combination
    fig = plot_pareto(res)
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert texts == [f"n_segments={n}" for n in runs]
    fig = plot_design_workspace(res, res.chosen)
    title = fig._suptitle.get_text()
    assert "mounted horizontal, gravity 9.81 m/s^2, payload 0.05 kg" in title
    assert "tips in the base frame" in title


def test_python_m_design_runs_the_design_commands_with_the_cli_errors(tmp_path):
    f = tmp_path / "tiny.toml"
    f.write_text('[study]\nname = "tiny"\nmodel = "foldable"\n[variables]\nn_slices = 6\n'
                 'radius = { min = "1 mm", max = "2 mm" }\n[objectives]\nreach = "max"\n')
    r = subprocess.run([sys.executable, "-m", "design", "run", str(f)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1
    assert r.stderr.startswith(f"softctl: error: {f}: [variables].radius.max = 0.002 m is below the limit ")


def test_plot_of_a_study_without_a_feasible_design_says_it_has_no_effect(tmp_path, capsys):
    f = tmp_path / "crush.toml"
    f.write_text('[study]\nname = "crush"\nmodel = "chain"\n[variables]\nn_segments = 1\nradius = 1.0\nstiffness = 1000.0\n'
                 'arm_length = { min = 0.1, max = 0.44, grid = 2 }\n[objectives]\nreach = "max"\n'
                 'tip_sag = "min"\n[optimiser]\nrefine = 0\nepsilon_points = 2\npolish = false\n')
    plot = tmp_path / "p.png"
    code, out, err = run(capsys, "design", "run", str(f), "--plot", str(plot), "--workers", "1")
    assert code == 1 and "no feasible design" in out and "slice_length_margin >= 0" in out
    assert not plot.exists() and not (tmp_path / "p_workspace.png").exists()
    assert err == ("softctl: warning: --plot has no effect: no design is feasible: there is no front and no "
                   "chosen design to plot (what rules the designs out is listed)\n")


def test_slice_length_margin_is_one_definition_in_numbers_and_casadi_with_exact_gradients():
    import casadi as ca

    cls = problem_class("chain")
    pb = cls(cls.default_params(), {"payload": 0.05})
    z = ca.SX.sym("z", 2)
    sym = pb.symbolic({"n_segments": 2}, {"arm_length": z[0], "radius": z[1]})["slice_length_margin"]
    f = ca.Function("f", [z], [sym, ca.gradient(sym, z)])

    def num(arm, radius):
        vals = {"arm_length": np.array([arm]), "radius": np.array([radius])}
        return pb.numeric({"n_segments": 2}, vals)["slice_length_margin"][0]

    h = 1e-6
    for arm, radius in ((0.3, 0.08), (0.44, 0.03)):
        value, grad = f([arm, radius])
        assert float(value) == pytest.approx(num(arm, radius), rel=1e-12)
        fd = [(num(arm + h, radius) - num(arm - h, radius)) / (2 * h),
              (num(arm, radius + h) - num(arm, radius - h)) / (2 * h)]
        np.testing.assert_allclose(np.asarray(grad).ravel(), fd, rtol=1e-5)


def test_a_slice_count_typo_is_refused_before_it_builds_a_huge_model():
    with pytest.raises(GeometryError, match=r"^n_slices = 2000 is above the limit 128 of the model"):
        FoldableParams(n_slices=2000)
    assert FoldableParams(n_slices=128).n_slices == 128
    with pytest.raises(FileFormatError, match=r"^fold\.toml: \[variables\]: n_slices = 1600 is above the limit 128"):
        parse_study(_foldable({"n_slices": {"values": [16, 1600]}}), "fold.toml")


def test_chain_modules_must_stay_valid_over_their_pressure_box():
    """A soft module (k = 1000 N/m) is valid straight (the sag and reach poses) but not with one
    bellows at p_max: D = 4/3 dL^2 > a^2 (MODELS.md). The chain model refuses that pose, so the
    design must not be feasible."""
    cls = problem_class("chain")
    pb = cls(cls.default_params(), {"payload": 0.05})
    p = cls.default_params()
    k = np.array([1000.0, 23000.0])
    out = pb.numeric({"n_segments": 1}, {"radius": np.array([0.08, 0.08]), "arm_length": np.array([0.3, 0.3]),
                                         "stiffness": k})
    dl = p.p_max * math.pi * p.d_in ** 2 / 4 / k
    np.testing.assert_allclose(out["validity_margin"], 3 * 0.08 ** 2 - 4 / 3 * dl ** 2, rtol=1e-12)
    assert out["validity_margin"][0] < 0 < out["validity_margin"][1]
    soft = pb.model({"n_segments": 1}, {"radius": 0.08, "arm_length": 0.3, "stiffness": 1000.0})
    with pytest.raises(GeometryError, match=r"D = [0-9.e-]+ m\^2 > a\^2"):
        soft.evaluate(np.array([p.p_max, 0.0, 0.0]))
    # and a study that fixes that stiffness with a radius too small for it is refused
    data = _chain_study(0.08)
    data["variables"]["stiffness"] = 1000.0
    with pytest.raises(FileFormatError, match=r"radius = 0\.08 m is below the limit .*dL/a <= sqrt\(3\)/2"):
        parse_study(data, "soft.toml")
