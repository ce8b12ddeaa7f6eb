"""The README runs as printed (issue 12): every shell command and Python snippet in its fenced
blocks is executed, in the README's order, in one scratch folder, and must exit 0.

* Blocks: ```` ```sh ```` / ```` ```bash ```` (one command per line; a trailing ``\\`` continues
  it; ``#`` starts a comment), ```` ```python ```` (each block one program), and unlabelled
  blocks whose every line is a ``softctl`` command (the design-study commands; other
  unlabelled blocks are printed output). ```` ```toml ```` blocks (file formats: a chain file, a
  ``[wiring]`` table, a design study, a plug-in's entry points) are read by what reads such a
  file (:func:`test_readme_toml_block_is_what_it_describes`); the ```` ```c ```` block outlines
  the C API, whose block ``tests/test_readme_c.py`` compiles and runs as printed.
* The scratch folder is the repository as a user has it after ``make demo``: ``examples/``,
  ``design/`` and ``.venv`` (this interpreter's environment) linked in, and ``out/`` (which
  ``make demo`` creates) present. Commands write their outputs there, and later commands read
  them (``calibrate run`` writes the logs the offline ``calibrate`` commands fit).
* Not run, each for a stated reason (:data:`NOT_RUN`): ``make demo`` / ``make test`` (they
  build the environment this test runs in) and the commands that address hardware that is not
  here (a Modbus terminal at 192.168.0.10, a PneuDrive board, a VTEM at 192.168.4.2: tests
  never leave the loopback interface). Every entry must still match a README command, so the
  list cannot go stale.
"""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TIMEOUT_S = 900

#: README commands (their start, after joining continuations) that are not run, and why
NOT_RUN = {
    "make demo": "builds the environment this test runs in",
    "make test": "runs this test suite",
    "softctl track extensa --controller modbus --opt host=192.168.0.10": "a Modbus terminal on the lab network",
    "softctl hw check --controller NAME --opt host=192.168.0.10": "a placeholder driver NAME on the lab network",
    "softctl hw check --controller pneudrive": "a PneuDrive board on this machine's SPI bus",
    "softctl track extensa --controller pneudrive": "a PneuDrive board on this machine's SPI bus",
    "from softctl.hardware.vtem import VtemController": "a Festo VTEM at 192.168.4.2 on the lab network",
}


def _blocks(text: str):
    """``(line number, kind, body)`` of every fenced block, in order."""
    out, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        m = re.match(r"^```(\w*)\s*$", lines[i])
        if not m:
            i += 1
            continue
        j = i + 1
        while j < len(lines) and not lines[j].startswith("```"):
            j += 1
        out.append((i + 1, m.group(1), lines[i + 1:j]))
        i = j + 1
    return out


def readme_items():
    """``(id, kind, text)``: ``kind`` ``"sh"`` (one command) or ``"python"`` (one program)."""
    items = []
    for line, kind, body in _blocks(README.read_text()):
        if kind == "python":
            items.append((f"L{line}-python", "python", "\n".join(body) + "\n"))
            continue
        if kind not in ("sh", "bash", ""):
            continue
        if kind == "" and not (body and all(b.startswith("softctl ") for b in body if b.strip())):
            continue                                  # printed output, not commands
        joined, k = [], 0
        while k < len(body):
            cmd, start = body[k], k
            while cmd.rstrip().endswith("\\") and k + 1 < len(body):
                k += 1
                cmd = cmd.rstrip()[:-1] + " " + body[k].strip()
            k += 1
            words = shlex.split(cmd, comments=True)
            if words:
                joined.append((line + 1 + start, shlex.join(words)))
        items += [(f"L{n}-{c[:60]}", "sh", c) for n, c in joined]
    return items


ITEMS = readme_items()


def _why_not(kind, text):
    for start, why in NOT_RUN.items():
        if text.startswith(start):
            return why
    return None


def test_every_not_run_entry_is_a_readme_command():
    texts = [t for _, _, t in ITEMS]
    for start in NOT_RUN:
        assert any(t.startswith(start) for t in texts), f"NOT_RUN entry {start!r} is not in the README"
    assert sum(k == "python" for _, k, _ in ITEMS) >= 8 and sum(k == "sh" for _, k, _ in ITEMS) >= 40


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    d = tmp_path_factory.mktemp("readme")
    for name in ("examples", "design"):
        (d / name).symlink_to(ROOT / name)
    (d / ".venv").symlink_to(Path(sys.prefix))
    (d / "out").mkdir()
    return d


def _env():
    env = dict(os.environ)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env["MPLBACKEND"] = "Agg"
    return env


@pytest.mark.parametrize("kind, text", [i[1:] for i in ITEMS], ids=[i[0] for i in ITEMS])
def test_readme_item_runs_as_printed(scratch, kind, text):
    why = _why_not(kind, text)
    if why is not None:
        pytest.skip(f"not run: {why}")
    if kind == "python":
        argv = [sys.executable, "-c", text]
    else:
        argv = ["bash", "-c", text]
    r = subprocess.run(argv, cwd=scratch, env=_env(), capture_output=True, text=True, timeout=TIMEOUT_S)
    assert r.returncode == 0, f"{text}\nexit {r.returncode}\n{r.stdout[-1500:]}\n{r.stderr[-3000:]}"
    assert "Traceback" not in r.stderr


def _table_after(text: str, marker: str) -> str:
    """The markdown table that follows the first line containing ``marker``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if marker in line)
    rows, i = [], start + 1
    while i < len(lines) and not lines[i].startswith("|"):
        i += 1
    while i < len(lines) and lines[i].startswith("|"):
        rows.append(lines[i])
        i += 1
    return "\n".join(rows)


def test_tables_are_the_output_of_the_script_named_beside_them():
    """A README table of figures is what its script prints (here the quick ones; the loaded
    experiments' table is printed by ``examples/loaded_experiments.py`` under the same name)."""
    text = README.read_text()
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "foldable_gravity_error.py")], cwd=ROOT,
                       env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert _table_after(text, "examples/foldable_gravity_error.py") == r.stdout.strip()
    assert "examples/loaded_experiments.py" in text.split("| controller | experiment | payload |")[0][-600:]


def _toml_blocks():
    """``(id, text)`` of every ```` ```toml ```` block: file formats a user copies."""
    return [(f"L{line}-toml", "\n".join(body) + "\n") for line, kind, body in _blocks(README.read_text())
            if kind == "toml"]


TOML_BLOCKS = _toml_blocks()


@pytest.mark.parametrize("text", [t for _, t in TOML_BLOCKS], ids=[i for i, _ in TOML_BLOCKS])
def test_readme_toml_block_is_what_it_describes(tmp_path, text):
    """Each TOML block is read by what reads such a file: a chain file by ``Chain.from_file``
    (and posed), a ``[wiring]`` table by ``--params``'s reader and bound to its driver, a study
    by the design study loader, an entry-point table under softctl's own plug-in groups."""
    import tomllib

    data = tomllib.loads(text)
    path = tmp_path / "snippet.toml"
    path.write_text(text)
    if "segment" in data:
        import numpy as np

        from softctl.models.chain import Chain

        chain = Chain.from_file(path)
        pose = chain.evaluate(np.zeros(chain.n_inputs))
        assert np.all(np.isfinite(pose.tip))
        assert len(chain.params.segments) == len(data["segment"])
    elif "wiring" in data:
        from softctl.hardware.wiring import load_wiring

        table = load_wiring(path)
        cmap = table.bind(data["wiring"].get("driver_channels", len(data["wiring"]["channel_map"])))
        assert [c + 1 for c in cmap.channels] == data["wiring"]["channel_map"]
    elif "study" in data:
        from design.study import load_study

        study = load_study(path)
        assert study.name == data["study"]["name"]
        assert [o for o, _ in study.objectives] == list(data["objectives"])
    elif "project" in data:
        from softctl.hardware.plugins import GROUPS

        groups = set(data["project"]["entry-points"])
        assert groups and groups <= set(GROUPS.values())
    else:
        pytest.fail(f"a TOML block of no known kind (keys {sorted(data)}): teach this test to read it")
