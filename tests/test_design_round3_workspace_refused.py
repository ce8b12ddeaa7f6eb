"""When the model refuses to build the chosen design for its workspace plot (a chain module
above the chain model's mass limit, a design the design problem's metrics accept), the
study's answer is still printed and every file written named; the refusal is one line
after it, exit 2 (as a file that cannot be written), not a bare error that hides the run."""
from _cli import run
import design.plots
from softctl.errors import GeometryError

STUDY = ('[study]\nname = "w"\nmodel = "foldable"\n[variables]\nn_slices = 8\n'
         'radius = { min = 0.03, max = 0.05, grid = 3 }\n'
         '[objectives]\nlateral_reach = "max"\nmass = "min"\n'
         '[optimiser]\nepsilon_points = 2\nrefine = 0\n')


def _refuse(result, index, path=None):
    raise GeometryError("a mass of 56.31 kg, above the limit 50 kg of a chain")


def test_a_refused_workspace_keeps_the_summary_and_names_the_files(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(design.plots, "plot_design_workspace", _refuse)
    f = tmp_path / "w.toml"
    f.write_text(STUDY)
    csv, png = tmp_path / "r.csv", tmp_path / "p.png"
    code, out, err = run(capsys, "design", "run", str(f), "--workers", "1", "--out", str(csv),
                         "--plot", str(png))
    assert code == 2
    assert out.startswith("w: ") and "Pareto front" in out
    assert f"written: {csv}" in out and f"written: {png}" in out
    lines = err.strip().splitlines()
    assert len(lines) == 1
    assert "p_workspace.png" in lines[0] and "model refuses the chosen design" in lines[0]
    assert "above the limit 50 kg" in lines[0]
    assert csv.exists() and png.exists() and not (tmp_path / "p_workspace.png").exists()
