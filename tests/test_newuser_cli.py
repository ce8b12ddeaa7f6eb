"""A new user's first hour with the command line: scripting it, reading its listings and plots.

* ``softctl ... | head``: a reader that leaves early is no error (no ``softctl: error: Broken
  pipe``), the status is the one a shell gives a tool SIGPIPE ended (141).
* ``softctl models`` lines its parameters up in columns, long names included.
* Plots keep every title, axis label and legend inside the picture, and the figure title clear of
  the axes' titles (a long trajectory path in ``track --plot``, the workspace legend below the axes).
* A trajectory file written in degrees where rad are read is refused naming line, column and value.
* Every key ``pose --json`` and ``workspace --json`` print is named in the README.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _cli import run

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
PATH_CSV = ROOT / "examples" / "data" / "path.csv"


def _layout_spy(monkeypatch):
    """Record, for every figure saved, the titles, axis labels and legends that lie outside
    the saved picture and the axes' titles the figure title overlaps: ``[(problems), ...]``."""
    from matplotlib.figure import Figure
    from matplotlib.transforms import Bbox

    saved = []
    original = Figure.savefig

    def spy(fig, *args, **kwargs):
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        area = fig.bbox
        if kwargs.get("bbox_inches") == "tight":
            inches = fig.get_tightbbox(renderer).padded(kwargs.get("pad_inches", 0.1))
            area = Bbox(fig.dpi_scale_trans.transform(inches.get_points()))
        parts = []
        sup = fig._suptitle if fig._suptitle is not None and fig._suptitle.get_text() else None
        if sup is not None:
            parts.append(("figure title", sup))
        titles = []
        for k, ax in enumerate(fig.axes):
            for t in (ax.title, ax._left_title, ax._right_title):
                if t.get_text():
                    parts.append((f"axes {k} title {t.get_text()!r}", t))
                    titles.append(t)
            if ax.name != "3d":
                for lab in (ax.xaxis.label, ax.yaxis.label):
                    if lab.get_text():
                        parts.append((f"axes {k} label {lab.get_text()!r}", lab))
            if ax.get_legend() is not None:
                parts.append((f"axes {k} legend", ax.get_legend()))
        for leg in fig.legends:
            parts.append(("figure legend", leg))
        problems = []
        for name, artist in parts:
            e = artist.get_window_extent(renderer)
            if e.x0 < area.x0 - 1 or e.x1 > area.x1 + 1 or e.y0 < area.y0 - 1 or e.y1 > area.y1 + 1:
                problems.append(f"{name} is cut off: {e.bounds} outside the picture {area.bounds}")
        if sup is not None:
            s = sup.get_window_extent(renderer)
            for t in titles:
                if s.overlaps(t.get_window_extent(renderer)):
                    problems.append(f"the figure title overlaps the axes title {t.get_text()!r}")
        saved.append(problems)
        return original(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", spy)
    return saved


def test_a_reader_that_leaves_early_is_no_error(capsys, monkeypatch):
    """``softctl models --json | head -1``: the pipe's reader is gone before softctl writes."""
    r, w = os.pipe()
    os.close(r)                              # the reader has left: the first write breaks the pipe
    try:
        p = subprocess.run([sys.executable, "-m", "softctl.cli.main", "models", "--json"], stdout=w,
                           stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(w)
    assert p.stderr == ""
    assert p.returncode == 141
    # a broken pipe that is not stdout (a driver's socket) is still a fault: one line, exit 2
    import softctl.cli.models as models

    def boom(*a, **k):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(models, "emit_json", boom)
    code, out, err = run(capsys, "models", "--json")
    assert code == 2
    assert err == "softctl: error: Broken pipe\n"


def test_models_lists_its_parameters_in_columns(capsys):
    code, out, err = run(capsys, "models")
    assert code == 0 and err == ""
    blocks = re.split(r"\n(?=\w+: )", out)
    checked = 0
    for block in blocks:
        rows = [r for r in block.splitlines()[1:] if re.match(r"    \w+ +=", r)]
        if not rows:
            continue                            # the chain: a file format, no parameters
        assert len({r.index(" = ") for r in rows}) == 1, block
        # the unit starts in one column too, and the description after it
        assert len({re.search(r" = \S+ +", r).end() for r in rows}) == 1, block
        assert len({re.search(r" = \S+ +\S+ +", r).end() for r in rows}) == 1, block
        checked += 1
    assert checked == 4                         # extensa, foldable, manipulator, module


def test_track_plot_title_fits_a_long_trajectory_path(tmp_path, capsys, monkeypatch):
    folder = tmp_path / "a_long_folder_name_for_the_experiments" / "session_2026_12_15_afternoon_bench_b"
    folder.mkdir(parents=True)
    path = folder / "figure_path_recorded_on_the_bench.csv"
    path.write_text(PATH_CSV.read_text())
    saved = _layout_spy(monkeypatch)
    code, out, err = run(capsys, "track", "extensa", "--trajectory", str(path), "--duration", "1",
                         "--plot", str(tmp_path / "run.png"))
    assert code == 0, err
    assert len(saved) == 1
    assert saved[0] == []
    assert (tmp_path / "run.png").stat().st_size > 10_000
    assert "figure_path_recorded_on_the_bench.csv" in out       # the summary still names the file


def test_workspace_plot_keeps_its_legend(tmp_path, capsys, monkeypatch):
    saved = _layout_spy(monkeypatch)
    code, out, err = run(capsys, "workspace", "foldable", "--samples", "200", "--plot", str(tmp_path / "ws.png"))
    assert code == 0, err
    assert len(saved) == 1
    assert saved[0] == []
    from matplotlib.image import imread

    img = imread(tmp_path / "ws.png")
    # the legend below the axes is drawn: the picture is taller than the bare 11 x 5 in canvas
    assert img.shape[0] > 5 * 110


def test_trajectory_in_degrees_is_refused_naming_the_cell(tmp_path, capsys):
    from softctl.control.trajectory import from_csv
    from softctl.errors import FileFormatError

    good = tmp_path / "rad.csv"
    good.write_text("t,alpha,beta,length\n0,0,0,0.25\n2,0.5,3.1416,0.3\n")
    traj = from_csv(good)
    np.testing.assert_allclose(traj.pose[-1], [0.5 * np.cos(3.1416), 0.5 * np.sin(3.1416), 0.3])
    deg = tmp_path / "deg.csv"
    deg.write_text("t,alpha,beta,length\n0,0,0,0.25\n2,30,0,0.3\n")
    with pytest.raises(FileFormatError, match=r"line 3, column 2: alpha = 30 rad is more than a full turn"):
        from_csv(deg)
    beta = tmp_path / "beta.csv"
    beta.write_text("t,length,beta,alpha\n0,0.25,0,0\n2,0.3,180,0.5\n")
    code, out, err = run(capsys, "track", "extensa", "--trajectory", str(beta))
    assert code == 2 and out == ""
    assert err.count("\n") == 1
    assert err.startswith(f"softctl: error: {beta} line 3, column 3: beta = 180 rad is more than a full turn")
    assert "180 deg = 3.142 rad" in err


def _keys(obj, into: set) -> set:
    """Every dict key in ``obj``, nested ones included."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            into.add(k)
            _keys(v, into)
    elif isinstance(obj, list):
        for v in obj:
            _keys(v, into)
    return into


def _documented(text: str, key: str) -> bool:
    return f'"{key}"' in text or f"`{key}`" in text


@pytest.mark.parametrize("args, marker", [
    (["extensa", "--pressures", "150,0,0,0,0,0", "--unit", "kPa"], "JSON per line, in SI units"),
    (["foldable", "--pressures", "0.05,0,0", "--unit", "MPa"], "JSON per line, in SI units"),
    (["module", "--pressures", "5,0,0,0", "--unit", "kPa"], "JSON per line, in SI units"),
    (["manipulator", "--pressures", "5,0,0,0,0,0,0,8", "--unit", "kPa"], "JSON per line, in SI units"),
    (["chain", "--chain", str(ROOT / "examples/chains/extensa_two_horizontal.toml"), "--pressures",
      "0,0,0,150,150,0,0,0,0,0,0,0", "--unit", "kPa"], "- JSON per line: `tip`"),
    (["chain", "--chain", str(ROOT / "examples/chains/foldable_three.toml"), "--pressures",
      "0.1,0,0,0,0,0,0,0,0", "--unit", "MPa"], "- JSON per line: `tip`"),
])
def test_every_pose_json_key_is_in_the_readme(capsys, args, marker):
    import json

    code, out, err = run(capsys, "pose", *args, "--json")
    assert code == 0, err
    keys = _keys(json.loads(out), set())
    start = README.index(marker)
    paragraph = README[start: README.index("\n\n", start)]
    missing = sorted(k for k in keys if not _documented(paragraph, k))
    assert missing == []


@pytest.mark.parametrize("args", [
    ["extensa"],
    ["foldable", "--plot", "PLOT"],
    ["chain", "--chain", str(ROOT / "examples/chains/manipulator_001.toml")],
])
def test_every_workspace_json_key_is_in_the_readme(tmp_path, capsys, args):
    import json

    args = [str(tmp_path / "ws.png") if a == "PLOT" else a for a in args]
    code, out, err = run(capsys, "workspace", *args, "--samples", "300", "--json")
    assert code == 0, err
    keys = _keys(json.loads(out), set())
    start = README.index("`--json` prints one object: `{\"model\", \"samples\"")
    paragraph = README[start: README.index("\n\n", start)]
    missing = sorted(k for k in keys if not _documented(paragraph, k))
    assert missing == []


def test_a_one_sample_trajectory_file_needs_a_duration(tmp_path, capsys):
    """One row is a set-point, not a run: without --duration it would be a single step."""
    one = tmp_path / "one.csv"
    one.write_text("t,x,y,z\n0,0.01,0,0.3\n")
    code, out, err = run(capsys, "track", "extensa", "--trajectory", str(one))
    assert code == 2 and out == ""
    assert err == (f"softctl: error: --trajectory {one}: one sample (t = 0 s) spans no time, so the run would be "
                   "a single step; give --duration S to hold that point for S seconds\n")
    code, out, err = run(capsys, "track", "extensa", "--trajectory", str(one), "--duration", "1", "--json")
    assert code == 0, err
    import json

    assert json.loads(out)["steps"] == 50
