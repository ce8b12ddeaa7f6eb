"""The example scripts as a new user runs them: a mistyped argument, ``--help``, an output file
they cannot write.

Each script reads its command line by the CLI's rules (``softctl.cli.common.ExampleParser``):
an unknown argument is one line ``<script>: error: ...`` and exit status 2 before any work,
never ignored (``wiring_check.py --help`` used to track a figure-eight and write its plot to a
file named ``--help``); the optional plot file ``OUT`` is checked before the work (extension,
folder: a missing last folder such as ``out/`` is created, a missing tree is not).
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
#: the scripts that take no argument, and those that take the plot file OUT
NO_ARGS = ("extensa_pose.py", "foldable_gravity_error.py", "python_control_interop.py")
PLOT_ARG = ("foldable_workspace.py", "manipulator_pose.py", "sim_rig_open_loop.py", "wiring_check.py",
            "track_figure8.py", "pick_and_place.py", "chain_horizontal_tool.py", "foldable_three_planar.py")


def _run(script, *args, cwd):
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, str(EXAMPLES / script), *args], cwd=cwd, capture_output=True,
                       text=True, timeout=300)
    return r, time.monotonic() - t0


@pytest.mark.parametrize("script", NO_ARGS + PLOT_ARG)
def test_an_unknown_argument_is_refused_before_any_work(tmp_path, script):
    # every script is here (the other two have their own options, tests/test_bad_inputs.py)
    shipped = {p.name for p in EXAMPLES.glob("*.py")}
    assert shipped == set(NO_ARGS) | set(PLOT_ARG) | {"loaded_experiments.py", "calibrate_log.py"}
    r, took = _run(script, "--bogus", cwd=tmp_path)
    assert r.returncode == 2, r.stdout[-500:]
    assert r.stdout == ""
    assert r.stderr == f"{script}: error: unrecognized arguments: --bogus\n"
    assert took < 30.0
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("script", ["wiring_check.py", "extensa_pose.py"])
def test_help_prints_the_usage_and_writes_nothing(tmp_path, script):
    r, took = _run(script, "--help", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"usage: {script} [-h]")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("script", PLOT_ARG)
def test_a_plot_file_it_cannot_write_is_refused_before_any_work(tmp_path, script):
    r, took = _run(script, "run.txt", cwd=tmp_path)
    assert r.returncode == 2 and r.stdout == "", r.stdout[-500:]
    assert r.stderr == f"{script}: error: OUT run.txt: unsupported extension '.txt'; use .png, .pdf, .svg\n"
    deep = tmp_path / "no" / "such" / "run.png"
    r, took = _run(script, str(deep), cwd=tmp_path)
    assert r.returncode == 2 and r.stdout == "", r.stdout[-500:]
    assert r.stderr.startswith(f"{script}: error: OUT {deep}: folder {deep.parent} does not exist")
    assert r.stderr.count("\n") == 1
    assert took < 30.0
    assert list(tmp_path.iterdir()) == []          # no folder tree grown for a mistyped path


def test_loaded_experiments_refuses_its_output_folder_before_calibrating(tmp_path):
    r, took = _run("loaded_experiments.py", "--out-dir", str(tmp_path / "no" / "such"), cwd=tmp_path)
    assert r.returncode == 2
    assert r.stdout == ""                            # the calibration has not run
    assert r.stderr.startswith(f"loaded_experiments.py: error: --out-dir {tmp_path / 'no' / 'such'}: cannot write")
    assert took < 30.0


def test_foldable_workspace_plot_shows_its_legend_and_titles_apart(tmp_path, monkeypatch):
    """The legend that says which cloud is which lies inside the picture, the figure title clear
    of the axes' titles."""
    import importlib.util

    from test_newuser_cli import _layout_spy

    saved = _layout_spy(monkeypatch)
    spec = importlib.util.spec_from_file_location("foldable_workspace", EXAMPLES / "foldable_workspace.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    path = mod.main(out=str(tmp_path / "ws.png"), samples=200)
    assert path.stat().st_size > 10_000
    assert len(saved) == 1
    assert saved[0] == []
    # run as the README says, it writes out/ (created: the folder make demo would have made)
    r, took = _run("foldable_workspace.py", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "foldable_workspace.png").stat().st_size > 10_000
    assert r.stdout.endswith("plot written to out/foldable_workspace.png\n")


def test_a_second_plot_takes_the_format_of_out(tmp_path):
    """``foldable_three_planar.py run.svg`` writes ``run.svg`` and ``run_xz.svg`` (not a PNG
    beside the SVG asked for)."""
    r, took = _run("foldable_three_planar.py", str(tmp_path / "run.svg"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.svg", "run_xz.svg"]
    assert (tmp_path / "run_xz.svg").read_text().lstrip().startswith("<?xml")
    assert r.stdout.endswith(f"plots written to {tmp_path / 'run.svg'} and {tmp_path / 'run_xz.svg'}\n")
