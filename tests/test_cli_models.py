"""CLI: models / pose / workspace, JSON output and one-line errors with exit status 2."""
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from softctl.cli.main import main
from softctl.models.extensa import BellowsArm


def run(capsys, *args):
    with pytest.raises(SystemExit) as e:
        main(list(args))
    out, err = capsys.readouterr()
    return e.value.code, out, err


def test_models_json_lists_every_default_with_its_unit(capsys):
    from softctl.models import get_model, model_names

    code, out, err = run(capsys, "models", "--json")
    assert code == 0
    recs = {r["model"]: r for r in map(json.loads, out.splitlines())}
    assert list(recs) == model_names()
    for name in ("extensa", "foldable", "manipulator", "module"):       # the single-module models
        rec = recs[name]
        p = get_model(name).params
        assert [row["name"] for row in rec["params"]] == [f.name for f in dataclasses.fields(p)]
        for row in rec["params"]:
            value = getattr(p, row["name"])
            assert row["value"] == (list(value) if isinstance(value, tuple) else value), (name, row)
            assert row["unit"] == dataclasses.fields(p)[[f.name for f in dataclasses.fields(p)].index(
                row["name"])].metadata["unit"]
    ext = {row["name"]: row for row in recs["extensa"]["params"]}
    assert (ext["radius"]["value"], ext["radius"]["unit"]) == (0.11, "m")
    assert (ext["area"]["value"], ext["area"]["unit"]) == (2.8e-3, "m^2")
    assert (ext["stiffness"]["value"], ext["stiffness"]["unit"]) == (1900.0, "N/m")


def test_models_text_says_how_the_defaults_relate_to_table1(capsys):
    """The note under extensa: pressure limits give 0.103-0.545 m and up to 153.5 deg, the
    mechanical limits 0.10-0.50 m and 100 deg bound the poses (reported, not clipped)."""
    code, out, _ = run(capsys, "models")
    assert code == 0
    block = out.split("extensa:")[1].split("\nfoldable:")[0]
    note = [ln for ln in block.splitlines() if "Table I" in ln]
    assert len(note) == 1
    for figure in ("0.103-0.545 m", "153.5 deg", "0.10-0.50 m", "100 deg", "within_limits: false"):
        assert figure in note[0], figure
    # the figures the note quotes are what the model gives at the pressure limits
    arm = BellowsArm()
    assert f"{arm.evaluate(np.full(6, -100e3)).length:.3f}-{arm.evaluate(np.full(6, 200e3)).length:.3f} m" \
        in note[0]
    assert f"{np.degrees(arm.evaluate([200e3, 200e3, 200e3, -100e3, -100e3, -100e3]).alpha):.1f} deg" in note[0]


def test_pose_json_matches_model(capsys):
    code, out, _ = run(capsys, "pose", "extensa", "--pressures", "100,0,0,0,0,50", "--unit", "kPa", "--json")
    assert code == 0
    rec = json.loads(out)
    ref = BellowsArm().evaluate(np.array([100e3, 0, 0, 0, 0, 50e3]))
    assert set(rec) == {"alpha", "beta", "length", "tip", "within_limits", "violations"}
    assert rec["alpha"] == pytest.approx(ref.alpha, rel=1e-12)
    assert rec["tip"] == pytest.approx(list(ref.tip), rel=1e-12)
    assert rec["within_limits"] is True and rec["violations"] == []
    # beyond a mechanical limit: reported, never clipped, and the broken limit named
    code, out, _ = run(capsys, "pose", "extensa", "--pressures", "200,200,200,200,200,200", "--unit", "kPa", "--json")
    rec = json.loads(out)
    assert code == 0 and rec["within_limits"] is False and rec["length"] == pytest.approx(0.5447368421052632)
    assert rec["violations"] == ["length 0.5447 m > length_max 0.5 m"]


def test_pose_payload_and_param(capsys):
    code, out, _ = run(capsys, "pose", "extensa", "--pressures", "1,0,0,0,0,0", "--unit", "bar",
                       "--payload", "0.9", "--param", "radius=0.09", "--json")
    assert code == 0
    arm = BellowsArm(BellowsArm.default_params().replace(radius=0.09))
    ref = arm.evaluate(np.array([1e5, 0, 0, 0, 0, 0]), payload=0.9)
    assert json.loads(out)["length"] == pytest.approx(float(ref.length), rel=1e-12)


def test_pose_csv_with_and_without_header(capsys, tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("P1,P2,P3,P4,P5,P6\n0,0,0,0,0,0\n50,0,0,0,0,0\n")
    code, out, _ = run(capsys, "pose", "extensa", "--input", str(f), "--unit", "kPa", "--json")
    assert code == 0 and len(out.splitlines()) == 2
    g = tmp_path / "q.csv"
    g.write_text("0,0,0,0,0,0\n50,0,0,0,0,0\n\n10,10,10,10,10,10\n")
    code, out, _ = run(capsys, "pose", "extensa", "--input", str(g), "--unit", "kPa", "--json")
    lines = [json.loads(x) for x in out.splitlines()]
    assert code == 0 and len(lines) == 3
    assert lines[2]["length"] == pytest.approx(0.25 + 2.8e-3 * 60e3 / (6 * 1900), rel=1e-12)


@pytest.mark.parametrize("args, message", [
    (["pose", "extensa", "--pressures", "1,2,3"], "has 3 values; extensa has 6 channels"),
    (["pose", "extensa", "--pressures", "0,0,nan,0,0,0"], "item 3: 'nan' is not finite"),
    (["pose", "extensa", "--pressures", "0,0,x,0,0,0"], "item 3: 'x' is not a number"),
    (["pose", "extensa", "--pressures", "300,0,0,0,0,0", "--unit", "kPa"], "outside the limits"),
    (["pose", "extensa", "--pressures", "0,0,0,0,0,0", "--param", "radiuss=1"], "unknown parameter 'radiuss'"),
    (["pose", "extensa", "--pressures", "0,0", "--param", "n_bellows=2"], "n_bellows = 2 is below 3"),
    (["pose", "nosuch", "--pressures", "0"], "'nosuch' is not one of 'extensa', 'foldable'"),
    (["pose", "extensa", "--pressures", "0,0,0,0,0,0", "--unit", "psi"], "'psi' is not one of 'Pa', 'kPa'"),
    (["pose", "extensa"], "exactly one of --pressures or --input"),
    (["pose", "extensa", "--input", "/nonexistent.csv"], "cannot read /nonexistent.csv"),
    (["workspace", "extensa", "--samples", "0"], "--samples 0 must be >= 1"),
    (["pose", "extensa", "--nosuchoption"], "No such option"),
])
def test_bad_input_one_line_exit_2(capsys, args, message):
    code, out, err = run(capsys, *args)
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("softctl: error: ")
    assert message in err


def test_bad_csv_cell_names_line_and_column(capsys, tmp_path):
    f = tmp_path / "bad.csv"
    f.write_text("P1,P2,P3,P4,P5,P6\n0,0,0,0,0,0\n0,0,0,abc,0,0\n")
    code, _, err = run(capsys, "pose", "extensa", "--input", str(f))
    assert code == 2 and "line 3, column 4: 'abc' is not a number" in err


def test_workspace_json_and_plot(capsys, tmp_path, monkeypatch):
    from softctl.workspace import Workspace

    figures = []
    plot = Workspace.plot
    monkeypatch.setattr(Workspace, "plot", lambda self, *a, **k: figures.append(plot(self, *a, **k)) or figures[-1])
    png = tmp_path / "ws.png"
    code, out, _ = run(capsys, "workspace", "extensa", "--samples", "300", "--plot", str(png), "--json")
    assert code == 0
    s = json.loads(out)
    # --samples 300: the 2^6 corners of the pressure box and 236 random pressures
    assert s["samples"] == s["requested"] == 300 and s["corner_samples"] == 2 ** 6
    # the longest reach is the straight arm at full pressure: A 6 p_max / (6 k) + l0
    assert s["bbox"]["max"][2] == pytest.approx(2.8e-3 * 200e3 / 1900 + 0.25, rel=1e-12)
    tips = BellowsArm().sample_workspace(300 - 2 ** 6, seed=0).tips
    np.testing.assert_allclose(s["bbox"]["min"], tips.min(axis=0), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(s["bbox"]["max"], tips.max(axis=0), rtol=1e-12, atol=1e-15)
    assert s["max_reach_m"] == pytest.approx(np.linalg.norm(tips, axis=1).max(), rel=1e-12)
    assert s["max_lateral_m"] == pytest.approx(np.hypot(tips[:, 0], tips[:, 1]).max(), rel=1e-12)
    assert s["plot"] == str(png) and png.read_bytes()[:4] == b"\x89PNG"
    # what the plot shows: the x-y projection scatters exactly those tips, in mm
    (fig,) = figures
    xy = fig.axes[1].collections[0].get_offsets()
    np.testing.assert_allclose(np.asarray(xy), tips[:, :2] * 1e3, rtol=1e-12, atol=1e-12)
    assert fig.axes[1].get_xlabel() == "x [mm]" and fig.axes[1].get_ylabel() == "y [mm]"


def test_console_script_prints_no_traceback():
    r = subprocess.run([sys.executable, "-m", "softctl.cli.main", "pose", "extensa", "--pressures", "1"],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and r.stderr.startswith("softctl: error:")


def test_pose_uses_the_calibration_correction_of_a_params_file(capsys, tmp_path):
    """A [correction] table (softctl calibrate --correction) changes what `pose` reports."""
    f = tmp_path / "arm.toml"
    f.write_text('model = "extensa"\n[params]\narea = 2.8e-3\n'
                 '[correction]\nlength = [0.001, 0, 0, 0, 0, 0, 0]\n')
    args = ["pose", "extensa", "--pressures", "50,0,0,0,0,0", "--unit", "kPa", "--json"]
    _, plain, _ = run(capsys, *args)
    code, corrected, _ = run(capsys, *args, "--params", str(f))
    assert code == 0
    assert json.loads(corrected)["length"] == pytest.approx(json.loads(plain)["length"] + 0.001, abs=1e-12)
