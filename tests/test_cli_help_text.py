"""``--help`` of every command a user can learn the tool from: placeholders say what to type
(``HZ``, ``FILE.toml``, ``NAME=VALUE``, the choices of a choice), never a Python type (typer's
``<float>``, ``<list[str]>``, click's ``TEXT``); every option and argument has a help text; the
options that several commands take are described with the same words everywhere; each command
starts with one sentence and shows examples that use only its own options.

The commands are discovered from the typer app (groups followed down), not listed by hand: a
command added later is checked too.
"""
from __future__ import annotations

import re

import pytest
import typer

from _cli import run
from softctl.cli.main import app

#: a type placeholder of typer (``<str>``, ``<float>``, ``<list[str]>``, ``<path>``, ``<int range>``)
#: or click (``TEXT``, ``FLOAT``, ``INTEGER``, ...): what to type is never a Python type; a choice
#: (``<Pa|kPa|MPa>``) is what to type
TYPE_PLACEHOLDER = re.compile(r"<(?:list\[|tuple\[|str>|int|float|bool|path|file|text|datetime|uuid)"
                              r"|\b(?:TEXT|FLOAT|INTEGER|BOOLEAN|PATH|FILENAME|UUID|DIRECTORY)\b", re.IGNORECASE)
#: an option taken by several commands -> how its help starts in every one of them
#: (the words of JSON_HELP, FORCE_HELP, ... in softctl/cli/common.py)
SHARED_HELP = {
    "--json": "print JSON on stdout instead of text",
    "--force": "replace existing output files",
    "--plot": "write a figure to FILE (.png, .pdf or .svg)",
    "--param": "model parameter NAME=VALUE in SI units (names as in softctl models), repeatable",
    "--params": "model parameter file (TOML",
    "--chain": "chain file (TOML) of the model 'chain'",
    "--seed": "random seed, a whole number >= 0",
    "--unit": "pressure unit of ",
    "--out": "write ",
}
#: options whose value means something else in different commands (a different metavar is right)
METAVAR_DIFFERS = {"--out", "--pressures"}


def _commands():
    """``(path, click command)`` of the app, its groups and every command in them."""
    found = []

    def walk(cmd, path):
        found.append((path, cmd))
        for name, sub in sorted(getattr(cmd, "commands", {}).items()):
            walk(sub, path + (name,))

    walk(typer.main.get_command(app), ())
    return found


COMMANDS = _commands()
IDS = [" ".join(path) or "softctl" for path, _ in COMMANDS]


def _rows(text: str):
    """The first column of every row of the Arguments and Options sections of a --help text:
    the option's spellings with its placeholder, or the argument's placeholder."""
    rows, inside = [], False
    for line in text.splitlines():
        if line in ("Arguments:", "Options:"):
            inside = True
        elif not line.strip() or not line.startswith(" "):
            inside = False
        elif inside and re.match(r"^  \S", line):
            rows.append(re.split(r"\s{2,}", line.strip())[0])
    return rows


def _options(cmd):
    """The options of a click command (its --help option included) and its arguments."""
    params = cmd.get_params(cmd.context_class(cmd))
    return [p for p in params if p.param_type_name == "option"], [p for p in params if p.param_type_name == "argument"]


def _resolve(words):
    """The click command an example invokes (``softctl calibrate extensa LOG`` is calibrate fit)."""
    cmd = typer.main.get_command(app)
    for w in words:
        subs = getattr(cmd, "commands", None)
        if not subs or w.startswith("-"):
            break
        cmd = subs.get(w) or (subs["fit"] if cmd.name == "calibrate" else cmd)
    return cmd


def test_every_registered_command_is_found():
    found = {" ".join(p) for p, _ in COMMANDS}
    # a sample of what main.py registers, so that the discovery itself cannot go empty
    assert {"", "models", "pose", "workspace", "track", "export c", "hw list", "hw check", "hw identify",
            "calibrate fit", "calibrate plan", "calibrate run", "design run"} <= found, found


@pytest.mark.parametrize("path, cmd", COMMANDS, ids=IDS)
def test_help_says_what_to_type(capsys, path, cmd):
    code, out, err = run(capsys, *path, "--help")
    assert code == 0 and not err, err
    usage = out.splitlines()[0]
    assert usage.startswith("Usage: softctl"), out
    assert "{" not in usage and not TYPE_PLACEHOLDER.search(usage), usage
    rows = _rows(out)
    options, arguments = _options(cmd)
    assert len(rows) == len(options) + len(arguments), (rows, out)
    for row in rows:
        assert not TYPE_PLACEHOLDER.search(row), f"softctl {' '.join(path)}: {row!r} shows a Python type\n{out}"
        for shown in re.findall(r"<[^<>]*>", row):
            assert "|" in shown, f"softctl {' '.join(path)}: {row!r}: {shown} is not a list of choices"
    for p in options + arguments:
        assert (p.help or "").strip(), f"softctl {' '.join(path)}: {p.opts[0]} has no help"
        assert "\n" not in p.help.strip(), f"softctl {' '.join(path)}: {p.opts[0]}: help of one line"
    for p in options:
        takes_value = not (p.is_flag or p.count)
        choices = getattr(getattr(p, "type_descriptor", None), "is_choice", False)
        if takes_value and not choices:
            # what to type, named by the command (HZ, S, KG, FILE.toml, NAME=VALUE, ...)
            assert p.metavar and p.metavar.strip(), f"softctl {' '.join(path)}: {p.opts[0]} has no metavar"


@pytest.mark.parametrize("path, cmd", COMMANDS, ids=IDS)
def test_help_starts_with_one_sentence_and_shows_examples(path, cmd):
    first = (cmd.help or "").strip().split("\n\n")[0]
    assert first.endswith(".") and first.count(". ") == 0 and "\n" not in first, first
    # short enough for the command lists of ``softctl --help`` and the groups, never cut off there
    assert len(first) <= 65, first
    epilog = re.sub(r"\\\n\s*", " ", cmd.epilog or "")          # a long example goes on after a backslash
    # an example's lines are not wrapped by click: each fits an 80-column terminal with the epilog's indent
    assert all(len(line) <= 76 for line in (cmd.epilog or "").splitlines() if line.startswith("  ")), cmd.epilog
    examples = [line.strip() for line in epilog.splitlines() if line.strip().startswith("softctl")]
    assert 1 <= len(examples) <= 2 or not path, (path, cmd.epilog)
    assert examples, (path, cmd.epilog)
    for example in examples:
        words = example.split()[1:]
        assert words[:len(path)] == list(path) or (path == ("calibrate", "fit") and words[0] == "calibrate"), \
            example
        target = _resolve(words)
        known = {o for p in target.params for o in [*getattr(p, "opts", []), *getattr(p, "secondary_opts", [])]}
        used = {w.split("=", 1)[0] for w in words if w.startswith("--")}
        assert used <= known, f"{example}: {sorted(used - known)} are not options of softctl {target.name}"


def test_shared_options_are_described_the_same_way_everywhere():
    seen: dict[str, dict[str, str]] = {}
    for path, cmd in COMMANDS:
        options, _ = _options(cmd)
        for p in options:
            seen.setdefault(p.opts[0], {})[" ".join(path)] = p
    assert {"--json", "--force", "--plot", "--out", "--param", "--params", "--unit", "--seed"} <= set(seen)
    for option, start in SHARED_HELP.items():
        for where, p in seen[option].items():
            assert p.help.startswith(start), f"softctl {where} {option}: {p.help!r} does not start {start!r}"
    for option, where in seen.items():
        if option in METAVAR_DIFFERS or len(where) < 2:
            continue
        shown = {w: p.metavar for w, p in where.items()}
        assert len(set(shown.values())) == 1, f"{option} is shown differently: {shown}"
    # the same unit for the same quantity: every rate is in Hz, every duration in s, every payload in kg
    for option, unit in (("--rate", "Hz"), ("--duration", " s"), ("--settle", " s"), ("--payload", "kg"),
                         ("--known-payload", "kg"), ("--loaded-duration", " s")):
        for where, p in seen[option].items():
            assert unit in p.help, f"softctl {where} {option}: {p.help!r} does not say its unit {unit.strip()}"


def test_checked_ranges_are_in_the_help():
    """The ranges the command line checks (``check_rate``, ``check_horizon``, the plan's limits) are
    the ones the help states."""
    from softctl.budget import MAX_HORIZON
    from softctl.calibration.plan import MAX_DURATION
    from softctl.hardware.plant import RATE_RANGE

    by = {" ".join(path): cmd for path, cmd in COMMANDS}

    def help_of(command, option):
        return next(p.help for p in by[command].params if option in getattr(p, "opts", ()))

    loop = f"{RATE_RANGE[0]:g}-{RATE_RANGE[1]:g}"
    for command in ("track", "hw check", "hw identify", "calibrate run"):
        assert f"({loop})" in help_of(command, "--rate"), (command, help_of(command, "--rate"))
    for command in ("track", "export c"):
        assert f"2-{MAX_HORIZON}" in help_of(command, "--horizon")
    for command, option in (("calibrate plan", "--duration"), ("calibrate plan", "--loaded-duration"),
                            ("calibrate run", "--duration"), ("calibrate run", "--loaded-duration")):
        assert f"2-{MAX_DURATION:g}" in help_of(command, option), (command, option)
    assert "1-256" in help_of("design run", "--workers")
