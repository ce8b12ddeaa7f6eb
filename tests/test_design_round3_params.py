"""A ``[params]`` value the foldable design problem replaces by one of its own (the outer
bellows diameter from ``outer_diameter_ratio``, the folded arm from ``arm_fold_ratio``, the
side ``a = sqrt(3) R`` from a study's radius, ...) is refused in one line (exit 2) naming
the key, the value and what sets it, instead of being silently ignored. A parameter that
is only a variable's default (``side`` with no radius in the study) still counts."""
import math

import pytest

from _cli import run
from design.optimiser import run_study
from design.study import parse_study
from softctl.errors import FileFormatError


def _study(model, variables, params):
    return {"study": {"name": "p", "model": model}, "variables": variables,
            "objectives": {"stowed_length": "min"}, "params": params,
            "optimiser": {"refine": 0, "epsilon_points": 2}}


CASES = [
    ({"n_slices": 8}, {"d_out": 0.07}, "d_out", "outer_diameter_ratio"),
    ({"n_slices": 8}, {"arm_length_empty": 0.1}, "arm_length_empty", "arm_fold_ratio"),
    ({"n_slices": 8, "radius": 0.05}, {"side": 0.2}, "side", "[variables].radius"),
    ({"n_slices": 8, "diameter": 0.04}, {"d_in": 0.03}, "d_in", "[variables].diameter"),
    ({"n_slices": 8, "area": 1.0e-3}, {"d_in": 0.03}, "d_in", "[variables].area"),
    ({"n_slices": 8, "arm_length": 0.3}, {"arm_length_full": 0.5}, "arm_length_full", "[variables].arm_length"),
]


@pytest.mark.parametrize("model", ["foldable", "chain"])
@pytest.mark.parametrize("variables,params,key,by", CASES)
def test_a_parameter_the_problem_replaces_is_refused(model, variables, params, key, by):
    if model == "chain":
        variables = {"n_segments": 2, **variables}
    with pytest.raises(FileFormatError) as ei:
        parse_study(_study(model, variables, params), "s.toml")
    msg = str(ei.value)
    assert f"[params].{key} = {params[key]!r} would be ignored" in msg and by in msg


@pytest.mark.parametrize("key", ["bellows_areal_density", "plate_areal_density", "arm_linear_density"])
def test_a_foldable_density_in_params_is_refused_for_the_metrics_setting(key):
    # the foldable mass metric takes its densities from [metrics]; [params] would be ignored
    with pytest.raises(FileFormatError, match=rf"\[params\]\.{key} = 5\.0 would be ignored.*\[metrics\]\.{key}"):
        parse_study(_study("foldable", {"n_slices": 8}, {key: 5.0}), "s.toml")


def test_a_chain_takes_its_densities_from_params_and_they_count():
    # the chain's masses are the chain model's estimate from the module's densities
    plain = run_study(parse_study(_study("chain", {"n_segments": 1}, {}), "s.toml"), workers=1)
    heavy = run_study(parse_study(_study("chain", {"n_segments": 1}, {"plate_areal_density": 5.0}), "s.toml"),
                      workers=1)
    # 17 plates (N + 1, N = 16) of (sqrt(3)/4)(a + d_out)^2, a = 0.1 m, d_out = 0.05 m, 3 kg/m^2 more
    extra = 17 * 3.0 * math.sqrt(3) / 4 * (0.1 + 0.05) ** 2
    assert heavy.rows[0]["mass"] - plain.rows[0]["mass"] == pytest.approx(extra, rel=1e-9)


def test_an_extensa_arm_mass_in_params_is_refused():
    data = {"study": {"name": "p", "model": "extensa"}, "variables": {"n_bellows": 6},
            "objectives": {"mass": "min"}, "params": {"arm_mass": 3.0}}
    with pytest.raises(FileFormatError, match=r"\[params\]\.arm_mass = 3\.0 would be ignored.*metric mass"):
        parse_study(data, "s.toml")


def test_the_cli_says_so_in_one_line_with_status_2(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text('[study]\nname = "s"\nmodel = "foldable"\n[variables]\nn_slices = 8\n'
                 '[objectives]\nmass = "min"\n[params]\nd_out = "6 cm"\n')
    code, out, err = run(capsys, "design", "run", str(f))
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "[params].d_out = '6 cm' would be ignored" in lines[0]


def test_a_parameter_that_is_only_a_default_still_sets_the_design():
    # no radius in the study: [params].side is the radius' default, R = a / sqrt(3)
    res = run_study(parse_study(_study("foldable", {"n_slices": 8}, {"side": 0.2}), "s.toml"), workers=1)
    row = res.rows[res.pareto[0]]
    assert row["radius"] == pytest.approx(0.2 / math.sqrt(3))
    # fit: a - d_out with Table 1's bellows (d_out = 0.05 m)
    assert row["fit_margin"] == pytest.approx(0.2 - 0.05)

