"""The command line's common rules (issue 12): --version, choices in --help, -v logging, progress
only on a terminal (never ``\\r`` frames in a redirected stream)."""
from __future__ import annotations

import importlib.metadata
import io
import logging
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from _cli import run
import softctl
from softctl.cli.main import configure_logging
from softctl.progress import Progress

ROOT = Path(__file__).resolve().parents[1]


def test_version_is_written_once_and_printed(capsys):
    code, out, err = run(capsys, "--version")
    assert code == 0 and out.strip() == f"softctl {softctl.__version__}" and not err
    assert importlib.metadata.version("softctl") == softctl.__version__        # pyproject reads it
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert "version" not in project and "version" in project["dynamic"]
    assert re.fullmatch(r"\d+\.\d+\.\d+\S*", softctl.__version__)


@pytest.mark.parametrize("command, shown", [
    (["track"], ["<rti|ipopt>", "<python|c>"]),
    (["pose"], ["<Pa|kPa|MPa|bar|mbar>", "<exact|approx>"]),
    (["hw", "check"], ["<Pa|kPa|MPa|bar|mbar>"]),
    (["design", "run"], ["<local|dask>"]),
    (["calibrate", "fit"], ["<auto|measured|commanded>", "<Pa|kPa|MPa|bar|mbar>"]),
    (["hw", "identify"], ["module"]),
    (["export", "c"], ["module"]),
])
def test_help_shows_the_choices(capsys, command, shown):
    code, out, _ = run(capsys, *command, "--help")
    assert code == 0
    flat = " ".join(out.split())
    for s in shown:
        assert s in flat, (s, out)


def test_help_keeps_text_in_square_brackets(capsys):
    """typer's rich markup is off: '[wiring]' in a help text is shown, not eaten as a style tag."""
    code, out, _ = run(capsys, "calibrate", "fit", "--help")
    assert code == 0 and "wiring" in out
    code, out, _ = run(capsys, "track", "--help")
    assert code == 0 and "[wiring]" in " ".join(out.split())


def test_verbose_logs_operator_messages_on_stderr(capsys):
    log = logging.getLogger("softctl.hardware.modbus")
    try:
        configure_logging(0)
        log.info("modbus 127.0.0.1:5020: timeout; reconnecting (retry 1 of 3)")
        assert capsys.readouterr().err == ""                          # quiet by default
        configure_logging(1)
        log.info("modbus 127.0.0.1:5020: timeout; reconnecting (retry 1 of 3)")
        log.debug("frame 01 03 00 00")
        err = capsys.readouterr().err
        assert err == "softctl: INFO: modbus 127.0.0.1:5020: timeout; reconnecting (retry 1 of 3)\n"
        configure_logging(2)
        log.debug("frame 01 03 00 00")
        assert capsys.readouterr().err == "softctl: DEBUG: frame 01 03 00 00\n"
    finally:
        configure_logging(0)


def test_progress_draws_nothing_on_a_redirected_stream():
    stream = io.StringIO()
    with Progress("tracking", 100, "steps", stream=stream) as bar:
        for k in range(101):
            bar(k)
    assert stream.getvalue() == ""
    shown = io.StringIO()
    with Progress("tracking", 10, "steps", stream=shown, enabled=True, min_interval=0.0) as bar:
        for k in range(11):
            bar(k)
    assert "tracking" in shown.getvalue()                             # a terminal gets the bar


def test_a_redirected_track_run_has_no_carriage_returns(tmp_path):
    err = tmp_path / "err.txt"
    with open(err, "w") as f:
        r = subprocess.run([sys.executable, "-m", "softctl.cli.main", "track", "extensa", "--duration", "1"],
                           stdout=subprocess.PIPE, stderr=f, text=True, timeout=300)
    assert r.returncode == 0
    assert "\r" not in err.read_text() and "\r" not in r.stdout and "tip error" in r.stdout


@pytest.mark.parametrize("given, expected", [(None, "1"), ("3", "3")])
def test_the_command_line_runs_one_blas_thread_unless_told_otherwise(given, expected):
    """softctl/cli/__init__.py sets OPENBLAS_NUM_THREADS before numpy loads (when OpenBLAS reads
    it); a value the user set is kept. Checked in a fresh interpreter, as the console script runs."""
    import os

    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if given is not None:
        env["OPENBLAS_NUM_THREADS"] = given
    code = ("import os, sys; import softctl.cli.main; "
            "print(os.environ.get('OPENBLAS_NUM_THREADS'))")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    value = r.stdout.split()[0]
    assert value == expected
    # numpy may be loaded by the CLI's imports, but only after the variable is set: the package
    # root must not load it first (otherwise the setting would come too late)
    r = subprocess.run([sys.executable, "-c", "import sys, softctl; print('numpy' in sys.modules)"],
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "False", r.stdout
