"""``design run --json`` names every file it wrote (``written``), as the text output does
(README: "every file written is named in the output")."""
import json

from _cli import run


def test_json_output_names_every_file_written(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text('[study]\nname = "s"\nmodel = "foldable"\n[variables]\nn_slices = 8\n'
                 'radius = { min = 0.03, max = 0.05, grid = 3 }\n'
                 '[objectives]\nlateral_reach = "max"\nmass = "min"\n'
                 '[optimiser]\nepsilon_points = 2\nrefine = 0\n')
    csv, png = tmp_path / "r.csv", tmp_path / "p.png"
    code, out, err = run(capsys, "design", "run", str(f), "--json", "--workers", "1",
                         "--out", str(csv), "--plot", str(png))
    assert code == 0, err
    d = json.loads(out)
    assert d["written"] == [str(csv), str(png), str(tmp_path / "p_workspace.png")]
    assert all(p.exists() for p in (csv, png))
