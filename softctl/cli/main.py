"""``softctl`` command line.

Every command takes ``--json`` for scripting. Errors a user can cause (bad input,
bad files, unreachable targets, hardware faults) print one line on stderr,
``softctl: error: ...``, and exit with status 2; no traceback.

Stops and faults of a command that drives hardware (``track``, ``hw check``,
``hw identify``), each one line on stderr:

* a stop signal (SIGINT/Ctrl-C, SIGTERM, SIGHUP; :mod:`softctl.stopping`):
  ``softctl: stopped by SIGTERM ...``, exit status 128 + the signal number (130, 143, 129);
* a fault during the run (any exception, a plug-in's included):
  ``softctl: error: ...``, exit status 2;
* a vent that failed on shutdown after its retries:
  ``softctl: error: VENT FAILED, the device may still be pressurised: ...``, exit status 3,
  whatever else ended the run.

The command still writes the summary, ``--json`` and ``--plot`` of what ran before it
exits (see the commands).
"""
from __future__ import annotations

import sys

import typer

from ..errors import SoftctlError
from .common import examples, help_commands

app = typer.Typer(
    name="softctl", add_completion=False, no_args_is_help=True,
    pretty_exceptions_enable=False, rich_markup_mode=None,
    help="Model-based control and design of soft pneumatic arms.",
    epilog="Every command takes --json for scripting and --help for its options; units are SI unless "
           "an option says otherwise. Bad input: one line on stderr, exit status 2. A request is refused "
           "before it starts when it needs more than 2 GiB of memory (environment variable "
           "SOFTCTL_MEMORY_LIMIT), 1e9 model evaluations or 1e5 NLP solves (README, section 'Limits and "
           "bad input').\n\n"
           + examples("softctl models", "softctl pose extensa --pressures 150,0,0,0,0,0 --unit kPa --json"),
)


def _version(value: bool) -> None:
    if value:
        from .. import __version__

        typer.echo(f"softctl {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", is_eager=True, callback=_version,
                                 help="print the version and exit"),
    verbose: int = typer.Option(0, "--verbose", "-v", count=True,
                                help="log on stderr what the drivers and the safety layer do (reconnects, "
                                     "retries, vents); -vv for more (default: warnings only)"),
) -> None:
    """Model-based control and design of soft pneumatic arms."""
    configure_logging(verbose)


def configure_logging(verbosity: int) -> None:
    """Operator messages of the ``softctl`` loggers on stderr: quiet by default (warnings
    only), ``-v`` info (reconnects, retries, vents), ``-vv`` debug."""
    import logging

    class Handler(logging.Handler):
        def emit(self, record):
            try:
                sys.stderr.write(self.format(record) + "\n")
                sys.stderr.flush()
            except Exception:  # noqa: BLE001 - logging must never end a run
                self.handleError(record)

    logger = logging.getLogger("softctl")
    for h in [h for h in logger.handlers if getattr(h, "_softctl_cli", False)]:
        logger.removeHandler(h)
    handler = Handler()
    handler._softctl_cli = True
    handler.setFormatter(logging.Formatter("softctl: %(levelname)s: %(message)s"))
    logger.addHandler(handler)
    logger.setLevel(logging.WARNING if verbosity <= 0 else logging.INFO if verbosity == 1 else logging.DEBUG)


def _register() -> None:
    from . import models as _models

    _models.register(app)
    from . import hw as _hw; _hw.register(app)
    from design.cli import register as _design; _design(app)
    from . import track as _track; _track.register(app)
    from . import calibrate as _calibrate; _calibrate.register(app)
    from . import export as _export; _export.register(app)
    help_commands(app)              # --help shows what to type for the arguments (MODEL, LOG...)


_register()


#: exit status of a run whose vent failed on shutdown (the device may still be pressurised)
EXIT_VENT_FAILED = 3
#: exit status when the reader of stdout has gone (128 + SIGPIPE, as a shell reports a tool it killed)
EXIT_BROKEN_PIPE = 141


def stdout_closed() -> bool:
    """True when stdout is a pipe whose reading end is closed (``| head`` has exited): a
    ``BrokenPipeError`` from a driver's own socket or pipe is a fault, this one is not."""
    import select

    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        return False
    try:
        p = select.poll()
        p.register(fd, select.POLLOUT)
        return any(ev & select.POLLERR for _, ev in p.poll(0))
    except (AttributeError, OSError, ValueError):   # no poll() on this platform
        return False


def _silence_stdout() -> None:
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (AttributeError, OSError, ValueError):
        pass


def main(argv: list[str] | None = None) -> None:
    """Console entry point: run the app, turn expected errors into one line + exit 2, stops into
    one line + 128 + signal, a failed vent into one line + exit 3."""
    try:
        from typer._click import exceptions as ce  # typer >= 0.20 vendors click
    except ImportError:  # pragma: no cover
        from click import exceptions as ce
    from .. import stopping

    undo = stopping.install()
    try:
        rv = _invoke(argv)
    except BaseException as e:  # noqa: BLE001 - every way out becomes one line and a status
        if isinstance(e, SystemExit):
            raise
        if isinstance(e, BrokenPipeError) and stdout_closed():
            # the reader of stdout went away (``softctl models --json | head -1``): what a Unix
            # tool does, no message, the status of SIGPIPE; stdout is pointed at /dev/null so
            # that the interpreter's final flush does not report the pipe once more
            _silence_stdout()
            sys.exit(EXIT_BROKEN_PIPE)
        if isinstance(e, getattr(ce, "NoArgsIsHelpError", ())):
            sys.stdout.write(e.format_message() + "\n")
            sys.exit(0)
        if isinstance(e, typer.Exit):
            sys.exit(e.exit_code)
        status, line = describe_failure(e, ce)
        if line is None:
            raise
        sys.stderr.write(" ".join(line.split()) + "\n")
        sys.stderr.flush()
        sys.exit(status)
    finally:
        undo()
    sys.exit(rv if isinstance(rv, int) else 0)


def _invoke(argv):
    """The app's command, invoked without click's own handling of Ctrl-C (which would turn it
    into a silent exit 130) and of errors (standalone mode off)."""
    import numpy as np

    cmd = typer.main.get_command(app)
    args = list(sys.argv[1:] if argv is None else argv)
    refuse_repeated_options(cmd, args)
    # numpy's floating-point warnings (overflow, invalid value) would be lines of their own on
    # stderr; what they warn of is a non-finite result, which the commands refuse in one line
    # (emit_json, the models' checks)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"), cmd.make_context("softctl", args) as ctx:
        return cmd.invoke(ctx)


def refuse_repeated_options(cmd, args) -> None:
    """An option that takes one value given twice (``--out a --out b``) is an error, never "the
    last one wins" (click's default): the command and its subcommands are followed through
    ``args``, and each single-valued option's spellings counted."""
    from ..errors import ParameterError

    counts: dict[str, int] = {}
    spell: dict[str, object] = {}
    current = cmd
    i = 0
    while i < len(args):
        a = args[i]
        if a == "--":
            break
        name = a.split("=", 1)[0] if a.startswith("--") else a
        for p in getattr(current, "params", []):
            if a.startswith("-") and name in getattr(p, "opts", []) + getattr(p, "secondary_opts", []):
                spell[p.name] = p
                if not (getattr(p, "multiple", False) or getattr(p, "count", False)):
                    counts[p.name] = counts.get(p.name, 0) + 1
                    if counts[p.name] > 1:
                        raise ParameterError(f"{p.opts[0]} is given twice; give it once")
                if not getattr(p, "is_flag", False) and "=" not in a:
                    i += 1                          # its value: never a subcommand or an option
                break
        else:
            sub = getattr(current, "commands", {}).get(a) if not a.startswith("-") else None
            if sub is not None:
                current = sub
                counts = {}
            elif getattr(current, "commands", None) and not a.startswith("-"):
                sub = current.commands.get("fit") if current.name == "calibrate" else None
                if sub is not None:
                    current = sub
                    counts = {}
        i += 1


def describe_failure(e: BaseException, ce=None) -> tuple[int, str | None]:
    """``(exit status, the one stderr line)`` for an exception that ends a command; the line is
    None for an exception that is a bug of softctl (left to show its traceback)."""
    from ..errors import VentError
    from ..stopping import signal_name, signum_of

    run = getattr(e, "run_result", None)
    vent = isinstance(e, VentError) or getattr(run, "vent_failure", None)
    where = _run_note(run)
    if vent:
        msg = str(e) if isinstance(e, VentError) else f"{run.vent_failure}; the run had stopped on {e}"
        first = e.__context__ if isinstance(e, VentError) else None
        while isinstance(first, VentError):          # the safety layer's own vent error, retried
            first = first.__context__
        if first is not None and "stopped on" not in msg and "stopping because of" not in msg:
            msg += f"; stopping because of {type(first).__name__}: {first}"
        return EXIT_VENT_FAILED, f"softctl: error: {msg}{where}"
    if isinstance(e, (KeyboardInterrupt, typer.Abort)):
        signum = signum_of(e)
        text = str(e) if str(e).startswith("SIG") else signal_name(signum)
        return 128 + signum, f"softctl: stopped by {text}{where}"
    if isinstance(e, SoftctlError):
        return 2, f"softctl: error: {e}{where}"
    if ce is not None and isinstance(e, ce.ClickException):
        # typer's validation (pydantic) prefixes its messages with "Value error, "
        return 2, f"softctl: error: {e.format_message().replace('Value error, ', '')}"
    if isinstance(e, OSError):
        name = f"{e.filename}: " if getattr(e, "filename", None) else ""
        return 2, f"softctl: error: {name}{e.strerror or e}{where}"
    if isinstance(e, UnicodeDecodeError):
        # a reader that does not name its file (the ones that do raise FileFormatError)
        return 2, (f"softctl: error: an input file is not UTF-8 text (byte 0x{e.object[e.start]:02x} at "
                   f"offset {e.start}){where}")
    if run is not None:
        # anything else raised during a hardware run (a plug-in's own exception): the plant
        # vented and closed; one line, not a traceback
        return 2, f"softctl: error: {type(e).__name__}: {e}{where}"
    return 1, None


def _run_note(run) -> str:
    """What a stopped run left: steps, vent, log (a tail for the one stderr line)."""
    if run is None:
        return ""
    parts = [f"{run.steps} steps ran"]
    if not getattr(run, "opened", True):
        parts.append("the controller never opened: nothing sent, nothing vented")
    elif run.vent_failure is None:
        parts.append("vented and closed")
    if run.log_path is not None:
        rows = run.log_rows if run.log_rows is not None else run.rows
        tail = ("; its final fault row could not be written (disk full?)" if run.fault_row_lost
                else (", the last one the fault" if run.fault else ""))
        parts.append(f"log {run.log_path}: {rows} rows{tail}")
    return " (" + "; ".join(parts) + ")"


def _fail(msg: str) -> None:
    sys.stderr.write(f"softctl: error: {' '.join(msg.split())}\n")
    sys.stderr.flush()
    sys.exit(2)


if __name__ == "__main__":  # pragma: no cover
    main()
