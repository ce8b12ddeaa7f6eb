"""Every design variable has a physically meaningful range, checked at the study's bounds:
a value above it is refused up front (one line, exit 2) naming the value and the limit.

References are written from the papers and MODELS.md, not from the code: eq. 2 of the
ExtenSA paper (``l_i = l_m - alpha R cos(theta_i - beta)``) bounds the bend of any design
whose bellows stay within the length limits, the paper's bending and length errors (10 deg,
15 mm std, section IV), the bellows fit ``2 R sin(pi/n) >= d_out + gap``, the foldable paper's
repeatability (8 mm) and Table 1's slice height."""
import math

import numpy as np
import pytest

from _cli import run
from design.metrics import problem_class
from design.study import parse_study
from softctl.errors import FileFormatError

BEND_ERROR = math.radians(10.0)      # paper 003, section IV: bending error std
LENGTH_ERROR = 0.015                 # paper 003, section IV: length error std, m


def _extensa(variables, metrics=None, params=None):
    data = {"study": {"name": "r", "model": "extensa"}, "variables": variables,
            "objectives": {"payload_capacity": "max"}, "metrics": metrics or {}}
    if params:
        data["params"] = params
    return data


def _spread(n):
    # smallest difference of the longest and the shortest bellows per unit alpha R over the
    # bending direction: the bellows nearest beta and nearest beta + pi
    betas = np.linspace(0, 2 * math.pi, 20001)
    c = np.cos(2 * math.pi * np.arange(1, n + 1)[:, None] / n - betas[None, :])
    return float(np.min(c.max(axis=0) - c.min(axis=0)))


def test_an_extensa_radius_up_to_1e30_m_is_refused_in_one_line_with_the_limit(tmp_path, capsys):
    f = tmp_path / "huge.toml"
    f.write_text('[study]\nname = "huge"\nmodel = "extensa"\n[variables]\nn_bellows = { values = [6] }\n'
                 'radius = { min = 0.05, max = 1e30 }\narea = 0.002\nrest_length = 0.25\n'
                 '[objectives]\npayload_capacity = "max"\n')
    code, out, err = run(capsys, "design", "run", str(f))
    limit = (0.5 - 0.1) / (_spread(6) * BEND_ERROR)          # Table I length limits 0.1-0.5 m
    lines = err.strip().splitlines()
    assert code == 2 and out == "" and len(lines) == 1 and "Traceback" not in err
    assert lines[0].startswith(f"softctl: error: {f}: [variables].radius.max = 1e+30 m is above the limit "
                               f"{limit:.6g} m of a meaningful design")
    assert "10 deg" in lines[0]


def test_the_radius_limit_is_where_no_feasible_design_bends_more_than_the_models_error():
    cls = problem_class("extensa")
    pb = cls(cls.default_params())
    rng = np.random.default_rng(3)
    for n in (3, 6):
        limit = (0.5 - 0.1) / (_spread(n) * BEND_ERROR)
        study = parse_study(_extensa({"n_bellows": n, "radius": {"min": 0.05, "max": limit * 0.999}}), "r.toml")
        assert study.variables["radius"].upper == pytest.approx(limit * 0.999)
        with pytest.raises(FileFormatError, match=rf"radius\.max = {limit * 1.01:.6g} m is above the limit "
                                                  rf"{limit:.6g} m"):
            parse_study(_extensa({"n_bellows": n, "radius": {"min": 0.05, "max": limit * 1.01}}), "r.toml")
        # every design at the limit whose bellows stay within the length limits bends at most
        # the model's error (random areas, rest lengths and stiffnesses, some of them feasible)
        k = 20000
        vals = {"radius": np.full(k, limit), "area": rng.uniform(1e-4, 5e-2, k),
                "rest_length": rng.uniform(0.1, 0.5, k), "stiffness": rng.uniform(10.0, 1e5, k)}
        m = pb.numeric({"n_bellows": n}, vals, box=False)
        ok = (m["bellows_length_min_margin"] >= 0) & (m["bellows_length_max_margin"] >= 0)
        assert ok.sum() > 100
        assert np.max(m["max_bending"][ok]) <= BEND_ERROR * (1 + 1e-9)
        assert np.max(m["max_bending"][ok]) > 0.5 * BEND_ERROR      # the bound is nearly reached


def test_a_list_of_bellows_counts_takes_the_most_permissive_radius_limit():
    three = (0.5 - 0.1) / (_spread(3) * BEND_ERROR)
    six = (0.5 - 0.1) / (_spread(6) * BEND_ERROR)
    assert three > six
    parse_study(_extensa({"n_bellows": {"values": [3, 6]}, "radius": {"min": 0.05, "max": 0.5 * (three + six)}}),
                "r.toml")
    with pytest.raises(FileFormatError) as ei:
        parse_study(_extensa({"n_bellows": {"values": [3, 6]}, "radius": {"min": 0.05, "max": 2 * three}}), "r.toml")
    assert f"is above the limit {three:.6g} m of a meaningful design (with n_bellows = 3" in str(ei.value)


def test_extensa_area_rest_length_and_stiffness_ranges_are_bounded():
    n = 6
    r_max = (0.5 - 0.1) / (_spread(n) * BEND_ERROR)
    # a bellows wider than fits round the largest meaningful circle (ratio 1.1, gap 5 mm)
    d = (2 * r_max * math.sin(math.pi / n) - 0.005) / 1.1
    with pytest.raises(FileFormatError) as ei:
        parse_study(_extensa({"n_bellows": n, "radius": 0.11, "area": {"min": 1e-3, "max": 10.0}},
                             metrics={"outer_diameter_ratio": 1.1, "bellows_gap": 0.005}), "r.toml")
    assert str(ei.value).startswith(f"r.toml: [variables].area.max = 10 m^2 is above the limit "
                                    f"{math.pi * d * d / 4:.6g} m^2")
    with pytest.raises(FileFormatError, match=rf"diameter\.max = 3 m is above the limit {d:.6g} m"):
        parse_study(_extensa({"n_bellows": n, "radius": 0.11, "diameter": {"min": 0.03, "max": 3.0}},
                             metrics={"outer_diameter_ratio": 1.1, "bellows_gap": 0.005}), "r.toml")
    # a rest length above the length limit (set in [params] or Table I's 0.5 m)
    with pytest.raises(FileFormatError, match=r"rest_length\.max = 0\.6 m is above the limit 0\.55 m"):
        parse_study(_extensa({"n_bellows": n, "radius": 0.11, "rest_length": {"min": 0.2, "max": 0.6}},
                             params={"length_max": 0.55}), "r.toml")
    # a stiffness whose full stroke A dP / k with the largest area is below the length error
    a_hi = 3e-3
    k_lim = a_hi * (200e3 + 100e3) / LENGTH_ERROR
    with pytest.raises(FileFormatError, match=rf"stiffness\.max = 1e\+09 N/m is above the limit {k_lim:.6g} N/m"):
        parse_study(_extensa({"n_bellows": n, "radius": 0.11, "area": {"min": 1e-3, "max": a_hi},
                              "stiffness": {"min": 1000.0, "max": 1e9}}), "r.toml")
    parse_study(_extensa({"n_bellows": n, "radius": 0.11, "area": {"min": 1e-3, "max": a_hi},
                          "stiffness": {"min": 1000.0, "max": 0.99 * k_lim}}), "r.toml")


def _foldable(model, variables, params=None):
    data = {"study": {"name": "f", "model": model}, "variables": variables, "objectives": {"reach": "max"}}
    if params:
        data["params"] = params
    return data


@pytest.mark.parametrize("model", ["foldable", "chain"])
def test_foldable_and_chain_module_ranges_are_bounded(model):
    from softctl.models.foldable import FoldableParams

    base = FoldableParams()
    with pytest.raises(FileFormatError, match=r"\[variables\]\.radius = 80 m is above the limit 1 m"):
        parse_study(_foldable(model, {"radius": 80.0}), "f.toml")
    with pytest.raises(FileFormatError, match=r"arm_length\.max = 5 m is above the limit 2 m"):
        parse_study(_foldable(model, {"arm_length": {"min": 0.1, "max": 5.0}}), "f.toml")
    # a slice longer than its bending unit (Table 1: T = 20 mm)
    with pytest.raises(FileFormatError) as ei:
        parse_study(_foldable(model, {"rest_length": {"min": 0.01, "max": 0.05}}), "f.toml")
    assert f"rest_length.max = 0.05 m is above the limit {base.slice_height:.6g} m" in str(ei.value)
    assert "slice_height" in str(ei.value)
    parse_study(_foldable(model, {"rest_length": {"min": 0.01, "max": 0.04}}, params={"slice_height": 0.04}),
                "f.toml")
    # a bellows that fits in no triangle of the largest radius: d_out = (0.05 / 0.0488) d <= sqrt(3) 1 m
    d = math.sqrt(3) * 1.0 / (0.05 / 0.0488)
    with pytest.raises(FileFormatError, match=rf"diameter\.max = 2 m is above the limit {d:.6g} m"):
        parse_study(_foldable(model, {"radius": 0.5, "diameter": {"min": 0.04, "max": 2.0}}), "f.toml")
    # a stiffness whose full stroke N S dP / k is below the repeatability (8 mm)
    s = math.pi * base.d_in ** 2 / 4
    k_lim = base.n_slices * s * (base.p_max - base.p_min) / 0.008
    with pytest.raises(FileFormatError, match=rf"stiffness\.max = 1e\+08 N/m is above the limit {k_lim:.6g} N/m"):
        parse_study(_foldable(model, {"stiffness": {"min": 1e4, "max": 1e8}}), "f.toml")
    parse_study(_foldable(model, {"radius": {"min": 0.05, "max": 1.0}, "arm_length": {"min": 0.1, "max": 2.0},
                                  "stiffness": {"min": 1e4, "max": 0.99 * k_lim}}), "f.toml")
