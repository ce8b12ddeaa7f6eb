"""Model commands: ``softctl models``, ``softctl pose``, ``softctl workspace``."""
from __future__ import annotations

from typing import List, Optional

import numpy as np
import typer

from ..io import PLOT_SUFFIXES
from ..models import MODELS
from ..units import PRESSURE_UNITS
from .common import (FORCE_HELP, MODEL_HELP, PLOT_HELP, SEED_HELP, UNIT_HELP,
                     chain_option, check_outputs, choice, emit_json, examples, load_arm, no_effect, number,
                     json_option, param_option, params_option, parse_floats)

#: model names of the commands that take any model
ModelName = choice(MODELS)
Unit = choice(PRESSURE_UNITS)
PayloadModel = choice(("exact", "approx"))
#: points a workspace plot shows at most (a random subset of the samples beyond it: a 3-D
#: scatter of a million points takes minutes and gigabytes to draw)
PLOT_POINTS = 50_000


def register(app: typer.Typer) -> None:
    app.command("models", epilog=examples("softctl models", "softctl models --json"))(models_cmd)
    app.command("pose", epilog=examples(
        "softctl pose extensa --pressures 150,0,0,0,0,0 --unit kPa",
        "softctl pose extensa --input examples/data/pressures.csv --unit kPa --json"))(pose_cmd)
    app.command("workspace", epilog=examples(
        "softctl workspace foldable --samples 5000 --plot foldable.png",
        "softctl workspace extensa --json"))(workspace_cmd)


def models_cmd(json: bool = json_option("one object per model, one a line")):
    """List the models and their default parameters with units.

    A chain (the model 'chain') has no defaults of its own: its entry shows the chain file's
    format instead.
    """
    from ..models import MODELS, model_class

    for name in MODELS:
        cls = model_class(name)
        doc = (cls.__doc__ or "").strip().splitlines()[0]
        if name == "chain":
            _chain_format(doc, json)
            continue
        p = cls.default_params()
        note = cls(p).defaults_note() if hasattr(cls, "defaults_note") else None
        if json:
            emit_json({"model": name, "description": doc, "params": p.describe(), **({"note": note} if note else {})})
        else:
            typer.echo(f"{name}: {doc}")
            rows = p.describe()
            # columns as wide as the longest name, value and unit (``bellows_areal_density``)
            wn, wv, wu = (max(len(str(r[k])) for r in rows) for k in ("name", "value", "unit"))
            for row in rows:
                typer.echo(f"    {row['name']:<{wn}} = {row['value']!s:<{wv}} {row['unit']:<{wu}} {row['doc']}")
            if note:
                typer.echo(f"    note: {note}")


def _chain_format(doc: str, json: bool) -> None:
    """``softctl models`` entry of the chain: its file format (parameters are per segment)."""
    from ..models.chain import FILE_FORMAT, KINDS

    usage = "softctl pose chain --chain arm.toml --pressures ... (every segment's pressures, base first)"
    if json:
        emit_json({"model": "chain", "description": doc, "params": [], "segment_models": list(KINDS),
                   "file_format": FILE_FORMAT.splitlines(), "usage": usage})
        return
    typer.echo(f"chain: {doc}")
    typer.echo(f"    {usage}; a chain file (TOML):")
    for line in FILE_FORMAT.splitlines():
        typer.echo(f"      {line}")
    typer.echo(f"    segment models: {', '.join(KINDS)} (their parameters as listed here)")
    typer.echo("    --chain FILE also in: workspace, track, export c (the MPC step over every pressure; with --ekf "
               "also the payload EKF step in C, every segment's length encoder), "
               "calibrate plan, fit and run; design studies: model = \"chain\" (identical foldable modules)")
    typer.echo("    parameter names (--param, calibrate --fit), segment k from 1 at the base: gravity, "
               "s<k>.<parameter> (e.g. s2.stiffness), s<k>.mass, s<k>.rigid.mass")


def pose_cmd(
    model: ModelName = typer.Argument(..., help=f"{MODEL_HELP}; chain needs --chain"),
    pressures: Optional[str] = typer.Option(None, "--pressures", metavar="P1,P2,..",
                                            help="one pressure per channel, comma-separated, in --unit, within the "
                                                 "model's p_min..p_max; this or --input"),
    input: Optional[str] = typer.Option(None, "--input", metavar="FILE.csv",
                                        help="CSV file, one row of pressures (in --unit) per line; a header names "
                                             "the columns (P1..Pn, any order), else they are P1..Pn in order; this "
                                             "or --pressures"),
    unit: Unit = typer.Option("Pa", "--unit", help=f"{UNIT_HELP} --pressures and --input (the output is SI)"),
    payload: Optional[float] = typer.Option(None, "--payload", metavar="KG",
                                            help="payload at the end plate / chain tip, kg, >= 0 (extensa, chain; "
                                                 "default: 0, a chain's the file's payload)"),
    payload_model: Optional[PayloadModel] = typer.Option(
        None, "--payload-model", help="payload equations: exact (eq. 19, the default) or approx (eqs. 20-21); "
                                      "extensa with --payload"),
    param: Optional[List[str]] = param_option(),
    params: Optional[str] = params_option(),
    chain: Optional[str] = chain_option(),
    json: bool = json_option("one object per pressure row, one a line"),
):
    """Print the pose and tip for given channel pressures.

    The output is SI. Give the pressures on the command line (--pressures) or one set per CSV row (--input).
    """
    from ..budget import check_file
    from ..errors import InputError, ParameterError
    from ..units import pressure_scale

    if (pressures is None) == (input is None):
        raise InputError("give exactly one of --pressures or --input")
    if payload is not None:
        payload = number("--payload", payload, lo=0.0, unit="kg")
    if input is not None:
        check_file(input, "--input")
    m = load_arm(model, param, params, chain)
    scale = pressure_scale(unit)
    if pressures is not None:
        P = parse_floats(pressures, "--pressures")[None, :]
        if P.shape[1] != m.n_inputs:
            raise InputError(f"--pressures has {P.shape[1]} values; {model} has {m.n_inputs} channels "
                             f"({', '.join(m.input_names)})")
        P = P * scale
    else:
        P = _read_pressure_csv(input, m, model, unit, scale)
    kw = {}
    if not m.supports_payload:
        if payload:
            raise ParameterError(f"--payload is modelled only for extensa and chains, not {model}")
        if payload is not None:
            no_effect("--payload", f"{model} has no payload term")
        if payload_model is not None:
            no_effect("--payload-model", f"{model} has no payload term")
    else:
        if payload_model is not None and not payload and model != "chain":
            no_effect("--payload-model", "without a payload the exact and approximate models agree")
        kw["payload_model"] = payload_model or "exact"
        if payload is not None or model != "chain":     # a chain file's payload is the default
            kw["payload"] = 0.0 if payload is None else payload
    for rec in m.pose_records(P, **kw):
        if json:
            emit_json(rec)
        else:
            typer.echo(_human_chain(rec) if model == "chain" else _human(rec))


def _read_pressure_csv(path, m, model: str, unit: str, scale: float) -> np.ndarray:
    """The pressures of ``pose --input``: array (rows, n_inputs), Pa, channels in the model's order.

    A header, if the file has one, must name every channel of the model once
    (``m.input_names``: P1..Pn for extensa and foldable) in any order; the columns are
    taken by name. Without a header the columns are the channels in order. Errors name
    the file, its line (1-based) and column: a header name that is unknown, missing or
    repeated (:class:`FileFormatError`), a bad cell (:func:`softctl.io.read_numeric_csv`),
    a pressure outside the model's limits (:class:`LimitError`, the same limits and
    tolerance the model checks).
    """
    import csv

    from ..errors import FileFormatError, LimitError
    from ..io import read_numeric_csv, read_text

    names = list(m.input_names)
    n = len(names)
    expected = f"expected the {model} pressure labels {', '.join(names)} (in any order)"
    data, header = read_numeric_csv(path, n_cols=None)
    # the file line of every non-blank row, as read_numeric_csv counts them
    lines = [i + 1 for i, r in enumerate(csv.reader(read_text(path).splitlines())) if any(c.strip() for c in r)]
    if header is not None:
        hline, lines = lines[0], lines[1:]
        seen: dict[str, int] = {}
        for c, name in enumerate(header):
            if name not in names:
                raise FileFormatError(f"{path} line {hline}, column {c + 1}: header {name!r} is not a pressure "
                                      f"of {model}; {expected}")
            if name in seen:
                raise FileFormatError(f"{path} line {hline}: header {name!r} appears twice (columns "
                                      f"{seen[name] + 1} and {c + 1}); {expected}")
            seen[name] = c
        missing = [x for x in names if x not in seen]
        if missing:
            raise FileFormatError(f"{path} line {hline}: header has no column {missing[0]!r}; {expected}")
        cols = [seen[x] for x in names]
        data = data[:, cols]
    else:
        cols = list(range(n))
        if data.shape[1] != n:
            raise FileFormatError(f"{path} line {lines[0]}: {data.shape[1]} values, expected {n} "
                                  f"({', '.join(names)}; or a header naming the columns)")
    P = data * scale
    lo, hi = (np.broadcast_to(np.asarray(x, float), (n,)) for x in m.pressure_limits())
    bad = (P < lo - 1e-9) | (P > hi + 1e-9)          # the models' check (softctl.models.base)
    if bad.any():
        r, c = (int(i) for i in np.argwhere(bad)[0])
        shown = "" if unit == "Pa" else f" {unit} ({P[r, c]:.6g} Pa)"
        raise LimitError(f"{path} line {lines[r]}, column {cols[c] + 1}: pressure {names[c]} = "
                         f"{data[r, c]:.6g}{shown or ' Pa'} is outside the limits [{lo[c]:.6g}, {hi[c]:.6g}] Pa")
    return P


def _num(v: float, digits: int = 4) -> str:
    """``v`` to ``digits`` decimals, never "-0.0000"."""
    return f"{round(float(v), digits) + 0.0:.{digits}f}"


def _vec(v, digits: int = 4) -> str:
    return "[" + ", ".join(_num(x, digits) for x in v) + "]"


def _human_chain(rec: dict) -> str:
    lines = [f"tip={_vec(rec['tip'])} m  payload={rec['payload']:.4g} kg  "
             f"within_limits={rec['within_limits']}"]
    for s in rec["segments"]:
        if s["model"] == "extensa":
            pose = (f"alpha={_num(np.degrees(s['alpha']), 2)} deg beta={_num(np.degrees(s['beta']), 2)} deg "
                    f"length={_num(s['length'])} m")
        elif s["model"] == "foldable":
            pose = (f"tilt={_num(np.degrees(s['tilt']), 2)} deg "
                    f"bend_direction={_num(np.degrees(s['bend_direction']), 2)} deg")
        else:
            pose = f"l={_num(s['length'])} m kappa={_num(s['kappa'], 3)} 1/m phi={_num(np.degrees(s['phi']), 1)} deg"
        load = s["load"]
        lines.append(f"  segment {s['segment']} ({s['model']}): {pose}  end={_vec(s['tip'])} m"
                     f"  load {_num(load['force'], 3)} N, {_vec(load['moment'][:2], 3)} N m")
    for v in rec["violations"]:
        lines.append(f"  outside limits: {v}")
    return "\n".join(lines)


#: units of the pose fields in human output (angles also in deg); JSON stays SI
_ANGLES = ("alpha", "beta", "bend_direction", "phi", "theta", "tilt")
_UNITS = {"length": "m", "tip": "m", "tip_world": "m", "grasp_point": "m", "channel_lengths": "m",
          "bellows_lengths": "m", "bend": "rad", "kappa": "1/m", "gripper_pressure": "Pa",
          "gripper_closure": "(1 = closed)", "payload": "kg", "margin": "m^2"}


def _human(rec: dict) -> str:
    parts = []
    for k, v in rec.items():
        unit = _UNITS.get(k, "")
        tail = f" {unit}" if unit else ""
        if k == "violations":
            if v:
                parts.append("breaks " + "; ".join(v))
        elif k == "backbone":
            parts.append(f"backbone={len(v)} points")
        elif k == "segments":
            parts.append("segments=[" + "; ".join(
                f"l={_num(s['length'])} m kappa={_num(s['kappa'], 3)} 1/m phi={_num(np.degrees(s['phi']), 1)} deg"
                for s in v) + "]")
        elif isinstance(v, list):
            parts.append(f"{k}={_vec(v)}{tail}")
        elif isinstance(v, bool):
            parts.append(f"{k}={v}")
        elif k in _ANGLES:
            parts.append(f"{k}={_num(v)} rad ({_num(np.degrees(v), 2)} deg)")
        elif isinstance(v, (int, float)):
            parts.append(f"{k}={_num(v)}{tail}")
        else:
            parts.append(f"{k}={v}")
    return "  ".join(parts)


def workspace_cmd(
    model: ModelName = typer.Argument(..., help=f"{MODEL_HELP}; chain needs --chain"),
    samples: int = typer.Option(2000, "--samples", metavar="N",
                                help="pressure samples in all, >= 1 (the corners of the pressure box among them "
                                     "when they are at most half); up to the memory limit"),
    seed: int = typer.Option(0, "--seed", metavar="N", help=f"{SEED_HELP}: the random pressure samples"),
    plot: Optional[str] = typer.Option(None, "--plot", metavar="FILE", help=f"{PLOT_HELP}: 3-D view and x-y "
                                       "projection (default: none)"),
    force: bool = typer.Option(False, "--force", help=f"{FORCE_HELP} (--plot); without it an existing file is "
                               "an error"),
    param: Optional[List[str]] = param_option(),
    params: Optional[str] = params_option(),
    chain: Optional[str] = chain_option(),
    json: bool = json_option("the summary as one object"),
):
    """Sample the tip workspace: bounding box, reach, and a plot.

    --samples N gives N samples: the 2^n corners of the pressure box (n channels, n <= 10,
    when they are at most half of N) and uniform random pressures. A chain leaves out the
    samples in which it has no equilibrium, and says how many.
    """
    from ..budget import check_workspace
    from ..errors import InputError

    if samples < 1:
        raise InputError(f"--samples {samples} must be >= 1")
    if seed < 0:
        raise InputError(f"--seed {seed} must be >= 0")
    outputs = check_outputs([("--plot", plot, PLOT_SUFFIXES)], [params, chain], force)
    m = load_arm(model, param, params, chain)
    n = m.n_inputs
    samples = check_workspace(n, samples)
    corners = 2 ** n if n <= 10 and 2 ** n <= samples // 2 else 0
    ws = m.sample_workspace(samples - corners, seed=seed, include_corners=corners > 0)
    if plot:
        import matplotlib

        matplotlib.use("Agg")
        shown = ws
        if ws.tips.shape[0] > PLOT_POINTS:
            from ..workspace import Workspace

            pick = np.random.default_rng(seed).choice(ws.tips.shape[0], PLOT_POINTS, replace=False)
            shown = Workspace(ws.model, ws.pressures[pick], ws.tips[pick])
        title = (f"{model}: {ws.tips.shape[0]} samples" if shown is ws
                 else f"{model}: {PLOT_POINTS} of {ws.tips.shape[0]} samples shown")
        overlay = getattr(m, "workspace_overlay", None)
        if overlay is not None:
            xy, label = overlay()
            fig = shown.plot(None, overlay_xy=xy, overlay_label=label, title=title)
        else:
            fig = shown.plot(None, title=title)
        import io

        import matplotlib.pyplot as plt

        from ..io import write_bytes_atomic

        # the whole drawing, legend below the axes included (a fixed canvas cut it off), written
        # atomically as every output is
        path = outputs["--plot"]
        buf = io.BytesIO()
        fig.savefig(buf, format=path.suffix.lstrip(".").lower(), dpi=110, bbox_inches="tight")
        write_bytes_atomic(path, buf.getvalue())
        plt.close(fig)
    s = ws.summary()
    s["requested"] = samples
    s["corner_samples"] = corners
    if model == "chain":
        p = m.params
        s["base"] = {"orientation": p.orientation if isinstance(p.orientation, str) else p.rotation.tolist(),
                     "gravity": p.gravity, "payload": p.payload}
        s["no_equilibrium"] = m.workspace_dropped
    if plot:
        s["plot"] = plot
    if json:
        emit_json(s)
        return
    lo, hi = s["bbox"]["min"], s["bbox"]["max"]
    kind = f" ({corners} corners of the pressure box, {samples - corners} random)" if corners else " (random)"
    typer.echo(f"{model}: {s['samples']} samples{kind}")
    if s["samples"] != samples:
        typer.echo(f"  {samples} asked for; {samples - s['samples']} left out: no equilibrium (the chain "
                   "buckles under its weight there)")
    for i, ax in enumerate("xyz"):
        typer.echo(f"  {ax}: [{round(lo[i], 4) + 0.0:+.4f}, {round(hi[i], 4) + 0.0:+.4f}] m")
    typer.echo(f"  max reach {s['max_reach_m']:.4f} m, max lateral {s['max_lateral_m']:.4f} m")
    if model == "chain":
        b = s["base"]
        typer.echo(f"  base {b['orientation']}, gravity {b['gravity']:g} m/s^2, payload {b['payload']:g} kg "
                   "(tips in the base frame)")
    if plot:
        typer.echo(f"  plot written to {plot}")
