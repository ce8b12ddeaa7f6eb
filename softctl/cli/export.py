"""``softctl export c``: the MPC step (and the payload EKF step) as a self-contained C library."""
from __future__ import annotations

from typing import List, Optional

import typer

from .common import (FORCE_HELP, MODEL_HELP, chain_option, choice, emit_json, examples, json_option, load_arm,
                     no_effect, number, param_option, params_option)

export_app = typer.Typer(help="Export the controller as code for an embedded target.",
                         epilog=examples("softctl export c extensa --out c_extensa"),
                         no_args_is_help=True, rich_markup_mode=None)
#: models the C export takes (the single models; a chain with --chain)
EXPORT_MODELS = ("extensa", "foldable", "manipulator", "module", "chain")


def register(app: typer.Typer) -> None:
    app.add_typer(export_app, name="export")


def _knots(text: str, horizon: int):
    from ..errors import InputError

    t = text.strip().lower()
    if t == "default":
        return "default"
    if t == "all":
        return None
    try:
        k = [int(v) for v in t.split(",")]
    except ValueError:
        raise InputError(f"--knots {text!r}: give step indices like 0,1,2,4,7,12,19 "
                         f"(first 0, last horizon - 1 = {horizon - 1}), 'default' or 'all'") from None
    # the knots are taken as given: a list out of order or with a repeat is refused, not sorted
    for i in range(1, len(k)):
        if k[i] <= k[i - 1]:
            raise InputError(f"--knots {text}: knots must be strictly increasing step indices "
                             f"(0, .., horizon - 1 = {horizon - 1}), but {k[i]} follows {k[i - 1]}")
    return k


def _check_dead_time(dead_time: float, rate: float, horizon: int) -> int:
    """The whole steps ``d`` of ``--dead-time`` at ``--rate``, checked against ``--horizon``.

    The prediction (:func:`softctl.control.prediction.discretise_lag`) takes ``d =
    floor(dead_time / dt)`` whole steps plus a fraction: the first command of the plan reaches
    the predicted pressures at step ``d + 1`` at the earliest, and the horizon predicts steps
    1 .. horizon, so the model needs ``d < horizon`` (``dead_time < horizon / rate``); beyond,
    no command the controller chooses changes anything it predicts (and the C tree's command
    history and EKF queue grow with ``d``)."""
    from ..control.prediction import discretise_lag
    from ..errors import LimitError

    d = discretise_lag(1.0, 1.0 / rate, dead_time).delay_steps       # the prediction's own count
    if d >= horizon:
        raise LimitError(f"--dead-time {dead_time:g} s is {d} steps at {rate:g} Hz, not below --horizon "
                         f"{horizon}: the prediction needs dead steps < horizon (a command reaches the predicted "
                         f"pressures {d + 1} steps later, after the horizon), so --dead-time must be below "
                         f"horizon / rate = {horizon / rate:g} s")
    return d


@export_app.command("c", epilog=examples(
    "softctl export c extensa --out c_extensa",
    "softctl export c extensa --horizon 20 --knots 0,1,2,4,7,12,19 --rate 1000 --out c_extensa --force --json"))
def export_c_cmd(
    model: choice(EXPORT_MODELS) = typer.Argument(..., help=f"{MODEL_HELP}; chain needs --chain"),
    out: str = typer.Option(..., "--out", metavar="DIR",
                            help="write the C tree to this directory (created; an existing one that is not "
                                 "empty only with --force)"),
    force: bool = typer.Option(False, "--force", help=f"{FORCE_HELP} (--out: write into a directory that is not "
                               "empty; the tree's files are replaced, others left alone); without it that is an "
                               "error"),
    horizon: int = typer.Option(20, "--horizon", metavar="N", help="MPC horizon, steps (2-2000)"),
    knots: str = typer.Option("default", "--knots", metavar="0,..,N-1|default|all",
                              help="input knots: strictly increasing step indices 0,..,N-1 of --horizon N "
                                   "(e.g. 0,1,2,4,7,12,19), 'default' (Fibonacci-spaced) or 'all'"),
    rate: float = typer.Option(1000.0, "--rate", metavar="HZ",
                               help="controller rate, Hz, above 0 and at most 100 kHz (dt = 1/rate)"),
    rate_limit: float = typer.Option(1000.0, "--rate-limit", metavar="KPA_PER_S",
                                     help="bound on the command's rate of change, kPa/s, above 0"),
    tau: float = typer.Option(0.1, "--tau", metavar="S", help="pressure time constant of the prediction, s, "
                              "above 0"),
    dead_time: float = typer.Option(0.01, "--dead-time", metavar="S",
                                    help="valve dead time of the prediction, s, >= 0 and below horizon / rate"),
    ekf: Optional[bool] = typer.Option(None, "--ekf/--no-ekf", help="include the payload EKF step (default: "
                                       "yes for extensa, for a chain only with --ekf: every segment's length "
                                       "encoder; the other models have no payload)"),
    param: Optional[List[str]] = param_option(),
    params: Optional[str] = params_option(", e.g. a calibrated one"),
    chain: Optional[str] = chain_option(),
    json: bool = json_option("what was written, as one object"),
):
    """Write the MPC step as a C library with a Makefile.

    The library is the RTI MPC step (DAQP vendored), with a 1 kHz loop example.

    A chain (--chain FILE) exports the MPC step over all its pressures and, with --ekf, the
    payload EKF step over every segment's length encoder (the C EKF's general layout:
    per-segment arrays in softctl_ekf_meas, the index of each sensor key, e.g. s2.length,
    written in softctl_ekf.h). The exported EKF measures what PayloadEKF's default
    EKFConfig does (pressures and lengths); IMUs, a tip tracker and parameter states are
    exported from Python (softctl.export.export_c with ekf_config).
    """
    import math

    from ..budget import check_horizon, check_mpc
    from ..control.mpc import MPCSettings
    from ..control.prediction import default_knots, knot_matrix
    from ..export import export_c

    rate = number("--rate", rate, lo=0.0, hi=1e5, lo_open=True, unit="Hz")
    horizon = check_horizon(horizon, "--horizon")
    rate_limit = number("--rate-limit", rate_limit, lo=0.0, lo_open=True, unit="kPa/s")
    tau = number("--tau", tau, lo=0.0, lo_open=True, unit="s")
    dead_time = number("--dead-time", dead_time, lo=0.0, unit="s")
    _check_dead_time(dead_time, rate, horizon)
    out_dir = _check_out_dir(out, force)
    kn = _knots(knots, horizon)
    if isinstance(kn, list):
        knot_matrix(horizon, kn)            # names the problem before any work
    m = load_arm(model, param, params, chain)
    n_knots = horizon if kn is None else len(default_knots(horizon) if kn == "default" else set(kn))
    check_mpc(m.n_inputs, horizon, n_knots, int(math.ceil(dead_time * rate)) + 1, what="the C controller")
    with_ekf = getattr(m, "supports_payload", False)
    if ekf and not with_ekf:
        no_effect("--ekf", f"{model} has no payload, so there is no payload EKF to export")
    dt = 1.0 / rate
    s = MPCSettings(dt=dt, horizon=horizon, tau=tau, dead_time=dead_time, rate_max=rate_limit * 1e3 * dt,
                    knots=kn)
    # a chain's EKF on request: its measurement model (every segment's equilibrium) is a larger compile
    tree = export_c(m, out_dir, s, ekf=with_ekf and (bool(ekf) if model == "chain" else ekf is not False),
                    description=f"`softctl export c {model}{f' --chain {chain}' if chain else ''} --horizon {horizon} "
                                f"--knots {knots} --rate {rate:g}`")
    cfg = (tree.path / "softctl_mpc_config.h").read_text()
    k_used = [int(v) for v in (s.knot_list() or range(horizon))]
    info = {"out": str(tree.path), "model": model, "horizon": horizon, "knots": sorted(set(k_used)),
            "dt_s": dt, "channels": m.n_inputs, "ekf": tree.has_ekf,
            "qp_variables": int(cfg.split("#define SOFTCTL_NU ")[1].split()[0]),
            "files": sorted(p.name for p in tree.path.iterdir())}
    if json:
        emit_json(info)
        return
    typer.echo(f"{model}: C controller written to {tree.path} ({m.n_inputs} channels, horizon {horizon}, "
               f"knots {info['knots']}, dt {dt:g} s{', with the payload EKF' if tree.has_ekf else ''})")
    typer.echo(f"  build: make -C {tree.path}   (PRECISION=single for float); "
               f"run: {tree.path}/loop_example 5")


def _check_out_dir(out: str, force: bool):
    """``--out`` of the C export, checked before any work: not a symbolic link or a file; an
    existing directory that is not empty only with ``--force``; a new one where it can be
    created (its first existing ancestor writable)."""
    import os
    from pathlib import Path

    from ..errors import InputError

    p = Path(out)
    if p.is_symlink():
        raise InputError(f"--out {out} is a symbolic link; refusing to write through it")
    if p.exists():
        if not p.is_dir():
            raise InputError(f"--out {out} exists and is not a directory")
        if any(p.iterdir()) and not force:
            raise InputError(f"--out {out} exists and is not empty; use --force to replace the tree's files in it")
        if not os.access(p, os.W_OK | os.X_OK):
            raise InputError(f"--out {out}: directory is not writable")
        return p
    if force:
        no_effect("--force", f"--out {out} does not exist yet")
    parent = p.parent if str(p.parent) else Path(".")
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"--out {out}: {parent} is not a writable folder")
    return p
