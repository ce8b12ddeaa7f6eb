"""Helpers shared by the CLI commands: the rules every command follows.

* **Inputs are checked before work starts**: numbers by :func:`number` (finite, in range,
  the option named), repeated names by :func:`no_duplicates` and :func:`parse_kv` (an
  option given twice is an error, never "the last one wins"), sizes by
  :mod:`softctl.budget` (memory and work a request implies, refused before allocating).
* **Outputs are checked before the run** (:func:`check_outputs`): every file a command
  will write, by the one check :func:`softctl.io.check_output_path` (extension, folder,
  never an input or another output, never through a symbolic link, an existing file only
  with ``--force``).
* **Nothing is silently ignored**: an option that is legitimate but has no effect in this
  request is named on stderr (:func:`no_effect`, one ``softctl: warning:`` line); one that
  contradicts the request is an error.

Also JSON output (:func:`emit_json`) and model set-up (:func:`load_model`, :func:`load_arm`).
"""
from __future__ import annotations

import json
import math
import os
import sys
from typing import Any, Literal

import numpy as np
from typer.core import TyperCommand as _TyperCommand

from ..errors import InputError, LimitError, ParameterError


def choice(names) -> Any:
    """A ``Literal`` of ``names``, as an option's annotation: typer shows the choices in
    ``--help`` and refuses any other value (exit 2, the choices named)."""
    return Literal[tuple(names)]


# ---- --help: what to type (metavars) and the descriptions every command shares ------------------
#: metavars of the options that several commands take
FILE_TOML = "FILE.toml"
NAME_VALUE = "NAME=VALUE"
KEY_VALUE = "KEY=VALUE"
#: the start of the help of an option several commands take: the same words in every command
#: (tests/test_cli_help_text.py checks it); a command adds what is particular to it after them
JSON_HELP = "print JSON on stdout instead of text"
FORCE_HELP = "replace existing output files"
PLOT_HELP = "write a figure to FILE (.png, .pdf or .svg)"
PARAM_HELP = "model parameter NAME=VALUE in SI units (names as in softctl models), repeatable"
PARAMS_HELP = "model parameter file (TOML, a [params] table; default: the model's defaults)"
CHAIN_HELP = "chain file (TOML) of the model 'chain' (softctl models shows its format)"
SEED_HELP = "random seed, a whole number >= 0"
UNIT_HELP = "pressure unit of"
MODEL_HELP = "the arm's model (softctl models lists them)"


def param_option():
    """``--param NAME=VALUE``, repeatable, as every command that builds a model has it."""
    import typer

    return typer.Option(None, "--param", metavar=NAME_VALUE, help=PARAM_HELP)


def params_option(detail: str | None = None, help: str | None = None):
    """``--params FILE.toml``: the model parameter file; ``detail`` follows the common help
    (:data:`PARAMS_HELP`), ``help`` replaces it (a command that reads only part of the file)."""
    import typer

    text = help if help is not None else (PARAMS_HELP + (detail or ""))
    return typer.Option(None, "--params", metavar=FILE_TOML, help=text)


def json_option(what: str):
    """``--json``: the command's output as JSON on stdout; ``what`` says what it is."""
    import typer

    return typer.Option(False, "--json", help=f"{JSON_HELP}: {what}")


def chain_option():
    """``--chain FILE.toml``: the chain file of the model ``chain``."""
    import typer

    return typer.Option(None, "--chain", metavar=FILE_TOML, help=CHAIN_HELP)


#: what a command's non-option arguments are shown as in --help (default: the name in capitals)
ARGUMENT_METAVARS = {"logs": "LOG", "study": "STUDY.toml"}


def examples(*commands: str) -> str:
    """A command's epilog: its example invocations, each on lines of its own (click's ``\\b``
    keeps them unwrapped), a long one continued with a backslash as a shell takes it, an option
    and its value kept on one line."""
    lines = []
    for command in commands:
        groups = []
        for word in command.split():
            if groups and groups[-1].startswith("-") and " " not in groups[-1] and not word.startswith("-"):
                groups[-1] += f" {word}"
            else:
                groups.append(word)
        line = ""
        for word in groups:
            if line and len(line) + 1 + len(word) > 70:
                lines.append(f"{line} \\")
                line = f"    {word}"
            else:
                line = f"{line} {word}" if line else word
        lines.append(line)
    title = "Example:" if len(commands) == 1 else "Examples:"
    return f"{title}\n\n\b\n" + "\n".join(f"  {line}" for line in lines)


def argument_metavar(param) -> str:
    """What to type for the argument ``param`` in --help: ``MODEL``, ``LOG...`` (never the
    Python type typer would show)."""
    name = ARGUMENT_METAVARS.get(param.name, str(param.name).upper())
    return name + ("..." if param.nargs != 1 else "")


class HelpCommand(_TyperCommand):
    """A command whose --help shows its arguments as what to type (``MODEL``, ``LOG...``,
    ``STUDY.toml``, with the choices of a choice), where typer shows the Python type (``<str>``,
    ``<list[str]>``) or the parameter's name in braces. Only --help changes: parsing and the
    error messages (which name an argument by its parameter name) are typer's.
    ``softctl.cli.main`` gives it to every registered command."""

    def collect_usage_pieces(self, ctx) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        for p in self.get_params(ctx):
            if p.param_type_name == "argument":
                shown = argument_metavar(p)
                pieces.append(shown if p.required else f"[{shown}]")
            else:
                pieces.extend(p.get_usage_pieces(ctx))
        return pieces

    def format_options(self, ctx, formatter) -> None:
        args, opts = [], []
        for p in self.get_params(ctx):
            record = p.get_help_record(ctx)
            if record is None:
                continue
            if p.param_type_name == "argument":
                shown = argument_metavar(p)
                desc = getattr(p, "type_descriptor", None)
                if desc is not None and desc.is_choice:
                    shown += f" {p.display_type(ctx)}"
                args.append((shown, record[1]))
            elif p.param_type_name == "option":
                opts.append(record)
        if args:
            with formatter.section("Arguments"):
                formatter.write_dl(args)
        if opts:
            with formatter.section("Options"):
                formatter.write_dl(opts)


def help_commands(app) -> None:
    """Give :class:`HelpCommand` to every command of the typer ``app`` and of its groups that
    has typer's own command class."""
    for info in app.registered_commands:
        if info.cls in (None, _TyperCommand):
            info.cls = HelpCommand
    for group in app.registered_groups:
        if group.typer_instance is not None:
            help_commands(group.typer_instance)


def warn(msg: str) -> None:
    """One ``softctl: warning: ...`` line on stderr."""
    sys.stderr.write(f"softctl: warning: {' '.join(str(msg).split())}\n")
    sys.stderr.flush()


def no_effect(option: str, reason: str) -> None:
    """Say on stderr that ``option`` was given but changes nothing in this request."""
    warn(f"{option} has no effect: {reason}")


def number(option: str, value, *, lo: float | None = None, hi: float | None = None,
           lo_open: bool = False, hi_open: bool = False, unit: str = "") -> float:
    """``value`` of ``option`` as a finite float within ``[lo, hi]`` (open ends with
    ``lo_open``/``hi_open``); :class:`~softctl.errors.InputError` or
    :class:`~softctl.errors.LimitError` naming the option, the value and the range."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{option} {value!r} is not a number") from None
    u = f" {unit}" if unit else ""
    if not math.isfinite(v):
        raise InputError(f"{option} {value!r}{u} is not finite")
    below = lo is not None and (v <= lo if lo_open else v < lo)
    above = hi is not None and (v >= hi if hi_open else v > hi)
    if below or above:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        rng = (f"{left}{lo:g}, {hi:g}{right}" if lo is not None and hi is not None
               else (f"{'>' if lo_open else '>='} {lo:g}" if lo is not None else f"{'<' if hi_open else '<='} {hi:g}"))
        raise LimitError(f"{option} {v:g}{u} must be {'in ' if lo is not None and hi is not None else ''}{rng}{u}")
    return v


def no_duplicates(option: str, values) -> list:
    """``values`` of a repeatable option, refused when one is given twice."""
    seen = set()
    for v in values or []:
        if v in seen:
            raise ParameterError(f"{option} {v} is given twice")
        seen.add(v)
    return list(values or [])


def parse_kv(items: list[str] | None, what: str = "--opt") -> dict[str, str]:
    """``["a=1", "b=x"]`` -> ``{"a": "1", "b": "x"}``; a malformed item or a key given twice
    raises ParameterError."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ParameterError(f"{what} {item!r} is not of the form KEY=VALUE")
        k, v = item.split("=", 1)
        k = k.strip()
        if not k:
            raise ParameterError(f"{what} {item!r} has no KEY before '='")
        if k in out:
            raise ParameterError(f"{what} {k} is given twice ({out[k]!r} and {v.strip()!r}); give it once")
        out[k] = v.strip()
    return out


def option_files(*groups) -> list[str]:
    """Values of ``KEY=VALUE`` option items that name existing files (a command's inputs:
    never to be written)."""
    from pathlib import Path

    files = []
    for group in groups:
        for item in group or []:
            v = str(item).split("=", 1)[-1].strip()
            if v and Path(v).is_file():
                files.append(v)
    return files


def check_outputs(outputs, inputs=(), force: bool = False, exists_hint: str | None = None) -> dict:
    """Every file a command will write, checked before any work (one rule for all commands).

    Parameters
    ----------
    outputs : ``[(option, path or None, suffixes), ...]``; ``suffixes`` the allowed
        extensions (lower case with the dot) or None for any
    inputs : paths the command reads (never written; None entries skipped)
    force : replace existing files (``--force``); given without any output it has no effect,
        which is said on stderr
    exists_hint : what to tell about an existing file (default: use --force)

    Returns
    -------
    dict
        option -> :class:`pathlib.Path` (None where no path was given)
    """
    from ..io import check_output_path

    out = {}
    for j, (option, path, suffixes) in enumerate(outputs):
        if not path:
            out[option] = None
            continue
        kw = {"exists_hint": exists_hint} if exists_hint else {}
        others = [p for i, (_, p, _) in enumerate(outputs) if p and i != j]
        out[option] = check_output_path(path, [i for i in inputs if i], force, what=option,
                                        suffixes=suffixes, others=others, **kw)
    if force and not any(p for _, p, _ in outputs):
        no_effect("--force", f"no output file is written ({', '.join(o for o, _, _ in outputs)} not given)")
    return out


def parse_floats(text: str, what: str) -> np.ndarray:
    """Comma-separated numbers -> array; names the bad item."""
    vals = []
    for i, s in enumerate(text.split(",")):
        try:
            v = float(s)
        except ValueError:
            raise InputError(f"{what} item {i + 1}: {s.strip()!r} is not a number") from None
        if not math.isfinite(v):
            raise InputError(f"{what} item {i + 1}: {s.strip()!r} is not finite")
        vals.append(v)
    return np.array(vals)


def _default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _first_non_finite(obj, where: str = "") -> str | None:
    """The key path (``tip[2]``) of the first NaN/inf float in a JSON-ready object, or None."""
    if isinstance(obj, (float, np.floating)):
        return None if math.isfinite(float(obj)) else where or "the result"
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fc" and not np.all(np.isfinite(obj)):
            bad = np.argwhere(~np.isfinite(obj))[0]
            return f"{where}[{']['.join(map(str, bad))}]"
        return None if obj.dtype != object else _first_non_finite(obj.tolist(), where)
    if isinstance(obj, dict):
        for k, v in obj.items():
            found = _first_non_finite(v, f"{where}.{k}" if where else str(k))
            if found:
                return found
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            found = _first_non_finite(v, f"{where}[{i}]")
            if found:
                return found
    return None


def emit_json(obj) -> None:
    """One JSON object on one line of stdout, flushed.

    Never invalid JSON: a NaN or inf in ``obj`` (a model driven out of its numerical range by
    extreme parameters) is :class:`~softctl.errors.NumericalError` naming its key, and nothing
    is written (commands that report a missing value write ``null`` themselves)."""
    from ..errors import NumericalError

    bad = _first_non_finite(obj)
    if bad is not None:
        raise NumericalError(f"the result is not finite ({bad}): the model is outside its numerical range "
                             "for these values; check the parameters and inputs")
    sys.stdout.write(json.dumps(obj, default=_default, allow_nan=False) + "\n")
    sys.stdout.flush()


def load_model(name: str, params: list[str] | None = None, params_file: str | None = None,
               with_correction: bool = True):
    """Model ``name`` with ``--params FILE.toml`` then ``--param NAME=VALUE`` applied.

    A parameter file with a ``[correction]`` table (``softctl calibrate --correction``)
    gives the :class:`~softctl.calibration.CalibratedBellowsArm` (bellows arms), so every
    command uses the calibrated model; ``with_correction=False`` ignores the table (the
    calibration itself starts from the plain model).
    """
    from ..models import get_model, model_class

    cls = model_class(name)
    p = cls.default_params()
    if params_file:
        from ..params import load_params

        p = load_params(params_file, p, name)
    if params:
        no_duplicates("--param", [str(q).split("=", 1)[0].strip() for q in params])
        p = p.with_strings(params)
    m = get_model(name, p)
    if params_file and with_correction and getattr(m, "supports_payload", False):
        from ..calibration import CalibratedBellowsArm, load_correction

        corr = load_correction(params_file, m.n_inputs)
        if corr is not None:
            m = CalibratedBellowsArm(m.params, corr)
    return m


def load_arm(model: str, param=None, params=None, chain=None, with_correction: bool = True):
    """The model of a command: ``--chain FILE`` for the model ``chain``, else
    ``--params FILE`` then ``--param NAME=VALUE`` (:func:`load_model`).

    A ``--param`` the chain refuses (an unknown name, a value that is not a number or out of
    its bounds) is an error naming the chain file it applies to and the assignment."""
    if model != "chain":
        if chain is not None:
            raise ParameterError(f"--chain is for the model name 'chain', not {model!r}")
        return load_model(model, param, params, with_correction=with_correction)
    if chain is None:
        raise ParameterError("model 'chain' needs --chain FILE.toml (the chain file; see softctl models)")
    if params is not None:
        raise ParameterError("--params is for single models; a chain's parameters are in its --chain file")
    from ..models.chain import Chain

    m = Chain.from_file(chain)
    if param:
        no_duplicates("--param", [str(p).split("=", 1)[0].strip() for p in param])
        try:
            m = Chain(m.params.with_strings(param))
        except InputError as e:
            raise type(e)(f"--param for the chain file {chain}: {e}") from None
    return m


class ExampleParser:
    """The command line of an example script (``examples/*.py``) under the CLI's rules: a bad
    argument is one line ``<script>: error: ...`` on stderr and exit status 2 (argparse's own
    error prints its usage first), numbers checked by :func:`number` before any work.

    ``ExampleParser(description).parse(argv, {"--phase": dict(lo=6, hi=3600, unit="s"), ...})``
    wraps :class:`argparse.ArgumentParser` (``.add_argument`` as usual) and checks the named
    options' values after parsing.
    """

    def __init__(self, description: str, prog: str | None = None):
        import argparse

        outer = self

        class _Parser(argparse.ArgumentParser):
            def error(self, message):               # one line, no usage block
                outer.fail(message)

        self.parser = _Parser(description=description, prog=prog)
        self.add_argument = self.parser.add_argument

    def fail(self, message: str) -> None:
        sys.stderr.write(f"{self.parser.prog}: error: {' '.join(str(message).split())}\n")
        sys.stderr.flush()
        sys.exit(2)

    def out_dir(self, value, option: str = "--out-dir"):
        """The output folder ``value`` as a Path: created when missing (its parent must exist:
        a mistyped path never grows a tree of folders), and checked writable by creating a file
        in it; else one error line naming ``option`` (exit 2)."""
        import tempfile
        from pathlib import Path

        out = Path(value)
        try:
            out.mkdir(exist_ok=True)
            fd, probe = tempfile.mkstemp(dir=out, prefix=".softctl-probe-")
            os.close(fd)
            os.unlink(probe)
        except OSError as e:
            hint = " (its parent folder must exist)" if isinstance(e, FileNotFoundError) else ""
            self.fail(f"{option} {value}: cannot write there: {e.strerror or e}{hint}")
        return out

    def plot_path(self, value, option: str = "OUT"):
        """The plot file ``value`` (``.png``, ``.pdf`` or ``.svg``) as a Path, checked before any
        work by the CLI's rule (:func:`softctl.io.check_output_path`: extension, writable folder,
        never a symbolic link), except that an existing file is replaced (an example writes the
        same file on every run) and its folder is created when missing (its parent must exist, as
        for :meth:`out_dir`); else one error line naming ``option`` (exit 2)."""
        from pathlib import Path

        from ..io import PLOT_SUFFIXES, check_output_path

        p = Path(value)
        folder = p.parent
        if p.suffix.lower() in PLOT_SUFFIXES and not folder.exists():
            if not folder.parent.is_dir():
                self.fail(f"{option} {value}: folder {folder} does not exist, nor does its parent "
                          f"{folder.parent} (only a missing last folder, such as out/, is created)")
            try:
                folder.mkdir()
            except OSError as e:
                self.fail(f"{option} {value}: cannot create its folder {folder}: {e.strerror or e}")
        try:
            return check_output_path(p, (), True, what=option, suffixes=PLOT_SUFFIXES)
        except InputError as e:
            self.fail(str(e))

    def parse(self, argv=None, ranges: dict | None = None):
        """Parsed arguments; every option in ``ranges`` (``{"--seed": dict(lo=0)}``, the
        keywords of :func:`number`) checked, and a whole-number one kept an int."""
        a = self.parser.parse_args(argv)
        for option, rng in (ranges or {}).items():
            attr = option.lstrip("-").replace("-", "_")
            try:
                number(option, getattr(a, attr), **rng)
            except (InputError, LimitError) as e:
                self.fail(str(e))
        return a
