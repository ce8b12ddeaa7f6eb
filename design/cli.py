"""``softctl design run STUDY.toml``: run a design study from the command line.

Registered on the ``softctl`` app by :func:`register` (one line in
``softctl/cli/main.py``). Expected errors (bad study file, unknown executor,
unreachable scheduler) are project exceptions: one line on stderr, exit 2. A study
in which no design is feasible prints what rules the designs out and exits 1.
Human output shows angles in deg and volumes in L (flows in L/min); ``--json`` and
the CSV stay in SI units.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import typer

from softctl.cli.common import choice

design_app = typer.Typer(name="design", no_args_is_help=True, rich_markup_mode=None,
                         help="Design optimisation: Pareto studies over arm geometries.",
                         epilog="Example:\n\n\b\n  softctl design run design/studies/extensa_bending_payload.toml \\\n"
                                "      --out results.csv --plot pareto.png")

#: executors of ``--executor`` (``design.executors``)
EXECUTORS = ("local", "dask")
#: most ``--workers``
MAX_WORKERS = 256
#: bytes a study keeps per evaluated design (its row of metrics and margins, the parent's copy
#: of what a worker returns; measured 1.6-1.8 kB a row on the shipped studies)
BYTES_PER_DESIGN = 4096
#: working memory per design while a combination's sampled designs are evaluated at once
#: (vectorised metrics, box maxima; measured up to 27 kB a design)
BYTES_PER_SAMPLE = 32768


def register(app: typer.Typer) -> None:
    app.add_typer(design_app, name="design")


def study_size(s) -> dict:
    """What study ``s`` implies before it runs: integer combinations, sampled designs per
    combination, robust evaluations per design, NLP solves and closed-loop steps (an upper
    estimate of the optimiser's stages, ``design.optimiser``)."""
    combos = math.prod(len(s.variables[n].values) for n in s.integer_names)
    free = [s.variables[n] for n in s.free_names]
    opt = s.optimiser
    if not free:
        per = 1
    elif opt.get("sampling", "grid") == "grid":
        per = math.prod(int(v.grid) for v in free)
    else:
        per = int(opt["samples"])
    robust = 1
    r = s.robustness
    if r is not None:
        robust += (2 ** len(r.tolerances)) if r.method == "corners" else int(r.samples)
    n_obj = len(s.objectives)
    levels = int(opt.get("epsilon_points", 10)) ** max(0, n_obj - 1)
    rounds = 1 + bool(opt.get("polish", True)) + int(opt.get("refine", 0))
    nlps = combos * (n_obj + levels * rounds)
    steps = 0
    t = s.closed_loop
    if t is not None:
        scored = combos * (int(t.candidates) or 1) * 2
        steps = scored * math.ceil(float(t.duration) * float(t.rate)) * (2 if t.payload > 0 else 1)
    return {"combinations": combos, "samples_per_combination": per, "robust_evaluations": robust,
            "nlp_solves": nlps, "closed_loop_steps": steps}


def check_study_size(s) -> dict:
    """Refuse a study whose designs, NLP solves or closed-loop runs exceed the limits
    (:mod:`softctl.budget`) before anything is sampled; returns :func:`study_size`."""
    from softctl.budget import MAX_EVALUATIONS, MAX_NLP_SOLVES, memory_limit, refuse_over

    z = study_size(s)
    c, per, rob = z["combinations"], z["samples_per_combination"], z["robust_evaluations"]
    refuse_over(f"study {s.name!r}: {c} integer combination(s) x {len(s.objectives)} objective(s) with "
                f"epsilon_points = {s.optimiser.get('epsilon_points')}", work=z["nlp_solves"],
                work_unit="NLP solves", work_limit=MAX_NLP_SOLVES,
                most="fewer [optimiser].epsilon_points or refine rounds, or fewer integer values")
    what = (f"study {s.name!r}: {c} integer combination(s) x {per} sampled designs"
            + (f" x {rob} robust evaluations" if rob > 1 else ""))
    limit = memory_limit()
    designs = c * per + z["nlp_solves"]
    refuse_over(what, memory=designs * BYTES_PER_DESIGN + per * rob * BYTES_PER_SAMPLE,
                most=f"at most {int(limit / (BYTES_PER_DESIGN * c + BYTES_PER_SAMPLE * rob))} sampled designs "
                     "per combination (a coarser grid, or fewer [optimiser].samples)")
    refuse_over(what, work=float(c) * per * rob, work_unit="design evaluations", work_limit=MAX_EVALUATIONS)
    if z["closed_loop_steps"]:
        refuse_over(f"study {s.name!r}: the [closed_loop] scores", work=z["closed_loop_steps"] * 20.0,
                    most="a shorter [closed_loop].duration or fewer candidates")
    return z


def _workspace_path(plot: str) -> Path:
    p = Path(plot)
    return p.with_name(f"{p.stem}_workspace{p.suffix or '.png'}")


def _table(result, rows, cols, unit_of, mark=None):
    """Fixed-width table lines: header with display units, one line per row."""
    from .report import display

    heads = []
    for c in cols:
        f, u = display(unit_of(c))
        heads.append(f"{c} [{u}]" if u not in ("-", "") else c)
    widths = [max(10, len(h)) for h in heads]
    lines = ["  " + "  ".join(f"{h:>{w}}" for h, w in zip(heads, widths))]
    for r in rows:
        cells = []
        for c, w in zip(cols, widths):
            f, _ = display(unit_of(c))
            v = r[c]
            cells.append(f"{v:>{w}d}" if isinstance(v, int) else f"{v * f:>{w}.6g}")
        lines.append("  " + "  ".join(cells) + (mark(r) if mark else ""))
    return lines


@design_app.command("run", epilog="Examples:\n\n\b\n"
                    "  softctl design run design/studies/extensa_bending_payload.toml \\\n"
                    "      --out results.csv --plot pareto.png\n"
                    "  softctl design run design/studies/foldable_reach_stowed.toml \\\n      --workers 2 --json")
def run_cmd(
    study: str = typer.Argument(..., help="study file (TOML), e.g. design/studies/extensa_bending_payload.toml"),
    out: Optional[str] = typer.Option(None, "--out", metavar="FILE.csv",
                                      help="write every evaluated design to this CSV file (default: none)"),
    plot: Optional[str] = typer.Option(None, "--plot", metavar="FILE",
                                       help="write a figure to FILE (.png, .pdf or .svg): the Pareto front (two "
                                            "or more objectives), and the chosen design's workspace to "
                                            "<stem>_workspace<ext> beside it (default: none)"),
    executor: choice(EXECUTORS) = typer.Option("local", "--executor", help="where the designs are evaluated: "
                                               "local (a process pool) or dask"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", metavar="tcp://HOST:PORT",
                                            help="address of a running Dask scheduler, e.g. tcp://127.0.0.1:8786 "
                                                 "(with --executor dask; default: a LocalCluster)"),
    workers: int = typer.Option(2, "--workers", metavar="N", help="processes (local) or LocalCluster workers "
                                f"(dask), 1-{MAX_WORKERS}"),
    force: bool = typer.Option(False, "--force", help="replace existing output files (--out, --plot); without it "
                               "an existing file is an error"),
    json: bool = typer.Option(False, "--json", help="print JSON on stdout instead of text: the result as one "
                              "object"),
):
    """Run a design study and report its best designs.

    Sampling, common-level epsilon-constraint NLPs, polish, Pareto set, CSV, plots. The study's size (designs, NLP
    solves, closed-loop runs) is checked against the limits before anything runs (README,
    section Limits); a progress bar goes to stderr when it is a terminal. Exit status 1 when
    no design is feasible (what rules the designs out is listed).
    """
    from softctl.cli.common import check_outputs, emit_json, no_effect, number
    from softctl.errors import InputError, SoftctlError
    from softctl.io import PLOT_SUFFIXES
    from softctl.progress import Progress

    from .optimiser import run_study
    from .study import load_study

    workers = int(number("--workers", workers, lo=1, hi=MAX_WORKERS))
    if scheduler is not None and executor != "dask":
        raise InputError(f"--scheduler is the Dask scheduler's address; give --executor dask with it "
                         f"(the {executor} executor has none)")
    wpath = str(_workspace_path(plot)) if plot else None
    outputs = check_outputs([("--out", out, (".csv",)), ("--plot", plot, PLOT_SUFFIXES),
                             ("--plot (workspace)", wpath, PLOT_SUFFIXES)], [study], force)
    s = load_study(study)
    if scheduler is not None and workers != 2:
        no_effect("--workers", "the Dask cluster at --scheduler has its own workers")
    check_study_size(s)
    if plot and len(s.objectives) < 2:
        no_effect("--plot", f"study {s.name!r} has one objective, so there is no Pareto front to plot "
                            "(the chosen design's workspace is still written)")
    with Progress(f"design {s.name}", None, "tasks") as bar:
        result = run_study(s, executor=executor, workers=workers, scheduler=scheduler, progress=bar)
    written, failed = [], []

    def write(option, path, fn):
        # an output that fails now (a full disk) must not cost the study its summary: that is
        # printed first, the failure after it (one line, exit 2)
        try:
            fn(outputs[option])
            written.append(path)
        except OSError as e:
            Path(outputs[option]).unlink(missing_ok=True)        # no half-written file left behind
            failed.append(f"{option.split(' ')[0]} {path}: could not be written ({e.strerror or e}); the study "
                          "ran and its summary is above")
        except SoftctlError as e:
            # the model refuses to build the chosen design for its workspace (e.g. a chain
            # module above the chain model's mass limit): the study's answer still stands
            Path(outputs[option]).unlink(missing_ok=True)
            failed.append(f"{option.split(' ')[0]} {path}: not written: the model refuses the chosen design "
                          f"({e}); the study ran and its summary is above")

    if out:
        write("--out", out, result.to_csv)
    if plot:
        if len(s.objectives) >= 2 and result.pareto:
            write("--plot", plot, result.plot)
        if result.chosen is not None:
            write("--plot (workspace)", wpath, result.plot_workspace)
        elif len(s.objectives) >= 2:
            no_effect("--plot", "no design is feasible: there is no front and no chosen design to plot "
                                "(what rules the designs out is listed)")
    feasible = sum(r["feasible"] for r in result.rows)
    if json:
        # every file written is named in the output, in JSON as in text
        emit_json({**result.summary(), "written": [str(p) for p in written]})
        if failed:
            raise InputError(failed[0])
        if not feasible:
            raise typer.Exit(1)
        return
    typer.echo(f"{s.name}: {len(result.rows)} designs evaluated, {feasible} feasible, "
               f"{len(result.pareto)} on the Pareto front ({result.elapsed:.1f} s, {result.executor})")
    if not feasible:
        _no_feasible(result)
    else:
        _front(result)
    if s.closed_loop is not None and feasible:
        _closed_loop(result)
    for path in written:
        typer.echo(f"written: {path}")
    if failed:
        raise InputError(failed[0])
    if not feasible:
        raise typer.Exit(1)


def _front(result):
    s = result.study
    names = [m for m, _ in s.objectives]
    ints = [n for n in s.integer_names if s.variables[n].free]
    var = ints + s.free_names
    unit = s.unit_of
    vunit = lambda c: s.problem().variables[c].unit if c in s.variables else unit(c)   # noqa: E731
    cols = var + [m for m in names + list(s.constraints) if m not in var]
    cols = list(dict.fromkeys(cols))
    title = "Pareto front" if len(names) > 1 else "optimum"
    typer.echo(f"{title} ({', '.join(f'{m} {sn}' for m, sn in s.objectives)}):")
    for line in _table(result, result.pareto_rows(), cols, vunit,
                       mark=lambda r: " *" if r["id"] == result.chosen else ""):
        typer.echo(line)
    if len(names) > 1:
        typer.echo("  (* chosen design: nearest to the ideal point)")
    if result.chosen is not None:
        act = result.active(result.chosen)
        typer.echo("active limits of the chosen design: " + ("; ".join(a["text"] for a in act) or "none"))
    if ints:
        typer.echo(f"best design per {', '.join(ints)} (by {names[0]}):")
        per = result.best_per_combination()
        for e in per:
            key = ", ".join(f"{k} = {v}" for k, v in e["combination"].items())
            if e["id"] is None:
                typer.echo(f"  {key}: no feasible design ({e['evaluated']} evaluated; most ruled out "
                           f"by {e['ruled_out_by']})")
                continue
            r = result.rows[e["id"]]
            vals = ", ".join(_fmt_value(c, r[c], vunit(c)) for c in s.free_names + cols[len(var):])
            typer.echo(f"  {key}: {vals}; {e['front_designs']} on the front")
            typer.echo(f"      active: {'; '.join(e['active']) or 'none'}")


def _closed_loop(result):
    """Closed-loop scores of the scored designs: one line per score, one column per design."""
    from .closed_loop import CLOSED_LOOP_METRICS, PAYLOAD_METRICS
    from .optimiser import _design_key
    from .report import display

    s = result.study
    t = s.closed_loop
    seen, rows = set(), []
    for r in result.rows:
        if r.get("scored") and _design_key(s, r) not in seen:
            seen.add(_design_key(s, r))
            rows.append(r)
    if not rows:
        return
    ints = [n for n in s.integer_names if s.variables[n].free]
    labels = [", ".join(f"{n} = {r[n]}" for n in ints) or f"design {r['id']}" for r in rows]
    if len(set(labels)) < len(labels):
        labels = [f"{lab} (#{r['id']})" for lab, r in zip(labels, rows)]
    names = s.free_names + [m for m in CLOSED_LOOP_METRICS if m not in PAYLOAD_METRICS or t.payload > 0]
    load = f", unknown payload {t.payload:g} kg" if t.payload > 0 else ""
    typer.echo(f"closed-loop scores ({t.trajectory}, {t.duration:g} s at {t.rate:g} Hz, errors after "
               f"{t.settle:g} s{load}):")
    unit = lambda c: s.problem().variables[c].unit if c in s.variables else s.unit_of(c)   # noqa: E731
    heads = []
    for m in names:
        _, u = display(unit(m))
        heads.append(f"{m} [{u}]" if u not in ("-", "") else m)
    w0 = max(len(h) for h in heads)
    w = max(14, *(len(lab) for lab in labels))
    typer.echo("  " + " " * w0 + "".join(f"  {lab:>{w}}" for lab in labels))
    for m, h in zip(names, heads):
        f, _ = display(unit(m))
        typer.echo(f"  {h:<{w0}}" + "".join(f"  {r[m] * f:>{w}.4g}" for r in rows))


def _fmt_value(name, v, unit):
    from .report import display

    f, u = display(unit)
    return f"{name} {v * f:.4g}{'' if u in ('-', '') else ' ' + u}"


def _no_feasible(result):
    s = result.study
    typer.echo("no feasible design. Limits that rule designs out (of "
               f"{len(result.rows)} evaluated; the best value any design reached):")
    for e in result.infeasibility():
        if not e["violated"]:
            continue
        metric = e["limit"].split(" ")[0]
        best = (_fmt_value("best", e["best"], s.unit_of(metric)) if e["best"] == e["best"] else
                "no design could be evaluated on it (no equilibrium: NaN)")
        typer.echo(f"  {e['text']}: rules out {e['violated']} ({e['only_this']} by it alone); {best}")
