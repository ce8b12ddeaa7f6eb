"""``softctl design run STUDY.toml``: run a design study from the command line.

Registered on the ``softctl`` app by :func:`register` (one line in
``softctl/cli/main.py``). Expected errors (bad study file, unknown executor,
unreachable scheduler) are project exceptions: one line on stderr, exit 2.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

design_app = typer.Typer(name="design", no_args_is_help=True,
                         help="Design optimisation: Pareto studies over arm geometries.")


def register(app: typer.Typer) -> None:
    app.add_typer(design_app, name="design")


class _Bar:
    """A one-line progress bar on stderr (tasks = integer combinations)."""

    def __init__(self, enabled: bool, width: int = 30):
        self.enabled = enabled
        self.width = width

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total == 0:
            return
        n = int(self.width * done / total)
        sys.stderr.write(f"\r[{'#' * n}{'.' * (self.width - n)}] {done}/{total} combinations")
        if done == total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _workspace_path(plot: str) -> Path:
    p = Path(plot)
    return p.with_name(f"{p.stem}_workspace{p.suffix or '.png'}")


@design_app.command("run")
def run_cmd(
    study: str = typer.Argument(..., help="study file (TOML), e.g. design/studies/extensa_bending_payload.toml"),
    out: Optional[str] = typer.Option(None, "--out", help="CSV of every evaluated design"),
    plot: Optional[str] = typer.Option(None, "--plot",
                                       help="Pareto-front PNG; the chosen design's workspace goes "
                                            "to <stem>_workspace.png beside it"),
    executor: str = typer.Option("local", "--executor", help="local (process pool) or dask"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler",
                                            help="Dask scheduler address, e.g. tcp://127.0.0.1:8786"),
    workers: int = typer.Option(2, "--workers", help="processes (local) or LocalCluster workers (dask)"),
    json: bool = typer.Option(False, "--json", help="print the Pareto set as one JSON object"),
):
    """Run a study: grid stage, epsilon-constraint NLPs, Pareto set, CSV and plots."""
    from softctl.cli.common import emit_json

    from .optimiser import run_study
    from .study import load_study

    s = load_study(study)
    result = run_study(s, executor=executor, workers=workers, scheduler=scheduler,
                       progress=_Bar(enabled=not json))
    if out:
        result.to_csv(out)
    if plot:
        p = Path(plot)
        if len(s.objectives) >= 2:
            result.plot(p)
        if result.chosen is not None:
            result.plot_workspace(_workspace_path(plot))
    if json:
        emit_json(result.summary())
        return
    typer.echo(f"{s.name}: {len(result.rows)} designs evaluated, "
               f"{sum(r['feasible'] for r in result.rows)} feasible, "
               f"{len(result.pareto)} on the Pareto front ({result.elapsed:.1f} s, {result.executor})")
    names = [m for m, _ in s.objectives]
    var = [n for n in s.integer_names if s.variables[n].free] + s.free_names
    typer.echo("  " + "  ".join(f"{c:>16}" for c in var + names))
    for r in result.pareto_rows():
        mark = " *" if result.rows.index(r) == result.chosen else ""
        typer.echo("  " + "  ".join(f"{r[c]:>16.6g}" for c in var + names) + mark)
    typer.echo("  (* chosen design: nearest to the ideal point)")
    if out:
        typer.echo(f"designs written to {out}")
    if plot:
        typer.echo(f"plots written to {plot} and {_workspace_path(plot)}")
