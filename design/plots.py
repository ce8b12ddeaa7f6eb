"""Plots of a study: the Pareto front and the chosen design's workspace (matplotlib, Agg)."""
from __future__ import annotations

import numpy as np

from softctl.errors import InputError

#: display factor and unit per SI unit (plots only; data stay SI)
_DISPLAY = {"rad": (180 / np.pi, "deg"), "m": (1e3, "mm"), "m^3": (1e6, "cm^3"),
            "m^3/s": (6e4, "L/min")}


def _axis(study, metric):
    unit = study.unit_of(metric)
    f, u = _DISPLAY.get(unit, (1.0, unit))
    return f, f"{metric} [{u}]"


def plot_pareto(result, path=None):
    """Evaluated designs (infeasible grey, feasible by integer combination), the Pareto
    front (line, each design labelled with its integer combination) and the chosen design
    (star, labelled with its variables), in the first two objectives. With three or more
    objectives the Pareto designs are circles, not a line (their projection is no curve),
    and the legend and the title name the objectives not shown.

    Returns the figure; writes it to ``path`` if given.
    """
    import matplotlib

    if path is not None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    study = result.study
    if len(study.objectives) < 2:
        raise InputError("a Pareto plot needs at least two objectives")
    (mx, _), (my, _) = study.objectives[:2]
    fx, lx = _axis(study, mx)
    fy, ly = _axis(study, my)
    rows = result.rows
    fig, ax = plt.subplots(figsize=(8, 7.5))
    bad = [r for r in rows if not r["feasible"]]
    if bad:
        ax.scatter([r[mx] * fx for r in bad], [r[my] * fy for r in bad], s=6, c="0.8",
                   label=f"infeasible ({len(bad)})")
    names = [n for n in study.integer_names if study.variables[n].free]
    combos = sorted({tuple(r[n] for n in names) for r in rows if r["feasible"]})
    cmap = plt.get_cmap("viridis", max(len(combos), 2))
    for c, combo in enumerate(combos):
        sel = [r for r in rows if r["feasible"] and tuple(r[n] for n in names) == combo]
        grid = [r for r in sel if r["source"] == "sample"]
        nlp = [r for r in sel if r["source"] == "nlp"]
        label = ", ".join(f"{n}={v}" for n, v in zip(names, combo)) or "designs"
        ax.scatter([r[mx] * fx for r in grid], [r[my] * fy for r in grid], s=10, color=cmap(c),
                   alpha=0.45, label=label)
        ax.scatter([r[mx] * fx for r in nlp], [r[my] * fy for r in nlp], s=26, color=cmap(c),
                   marker="^", edgecolors="k", linewidths=0.4)
    ax.scatter([], [], s=10, c="0.5", label=f"sampled designs, {study.optimiser.get('sampling', 'grid')} (dots)")
    ax.scatter([], [], s=26, c="0.5", marker="^", edgecolors="k", label="NLP solutions (triangles)")
    par = result.pareto_rows()
    rest = study.objectives[2:]
    if par and not rest:
        ax.plot([r[mx] * fx for r in par], [r[my] * fy for r in par], "r-", lw=1.5, zorder=5,
                label=f"Pareto front ({len(par)})")
    elif par:
        # three or more objectives: the Pareto set is a surface, and its designs in the first
        # two objectives are no curve (a line through them zigzags as the others trade off)
        others = ", ".join(f"{m} {s}" for m, s in rest)
        ax.plot([r[mx] * fx for r in par], [r[my] * fy for r in par], "o", ls="none", ms=8,
                mfc="none", mec="r", mew=1.5, zorder=5,
                label=f"Pareto set ({len(par)}; also {others}, not shown)")
    if par:
        # label each run of the front that shares an integer combination once, at its first
        # design: the same text at every design piles up where front designs are close
        last = None
        for r in par:
            combo = tuple(r[n] for n in names)
            if not names or combo == last:
                continue
            last = combo
            ax.annotate(", ".join(f"{n}={v}" for n, v in zip(names, combo)), (r[mx] * fx, r[my] * fy),
                        textcoords="offset points", xytext=(4, 4), fontsize=7, color="darkred")
    if result.chosen is not None:
        ch = rows[result.chosen]
        desc = ", ".join([f"{n}={ch[n]}" for n in names] + [f"{n}={ch[n]:.4g}" for n in study.free_names])
        ax.plot([ch[mx] * fx], [ch[my] * fy], "r*", ms=16, mec="k", zorder=6,
                label="chosen design" + (f" ({desc})" if desc else ""))   # nothing free: no "()"
    ok = [r for r in rows if r["feasible"]]
    if ok:   # frame the feasible designs; infeasible ones may lie far outside
        for setlim, key, f in ((ax.set_xlim, mx, fx), (ax.set_ylim, my, fy)):
            v = np.array([r[key] * f for r in ok])
            pad = 0.08 * (np.ptp(v) or abs(v[0]) or 1.0)
            setlim(v.min() - pad, v.max() + pad)
    ax.set_xlabel(lx)
    ax.set_ylabel(ly)
    ax.grid(True, alpha=0.3)
    # below the axes: inside, "best" still hides front designs and their labels where the
    # evaluated designs fill the plot
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)
    title = f"{study.name}: {len(rows)} designs evaluated"
    if rest:
        title += f"\nfirst two of {len(study.objectives)} objectives"
    ax.set_title(title)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
    return fig


def plot_design_workspace(result, index, path=None):
    """Tip workspace of design ``rows[index]`` (the model's own sampler and plot)."""
    if index is None:
        raise InputError("no feasible design: nothing to plot a workspace of")
    study = result.study
    problem = study.problem()
    ints, cont = result.design_values(index)
    ws = problem.workspace(ints, cont, samples=3000)
    desc = ", ".join([f"{k}={v}" for k, v in ints.items() if study.variables[k].free]
                     + [f"{k}={cont[k]:.4g}" for k in study.free_names])
    model = problem.model(ints, cont)
    overlay, label = None, ""
    if hasattr(model, "workspace_overlay"):     # foldable: the hexagon's vertex poses
        overlay, _ = model.workspace_overlay()
        label = "tips at the Table 2 vertex pressure sets (p_min / p_max)"
    title = f"{study.name}: chosen design" + (f" ({desc})" if desc else "")
    cp = getattr(model, "params", None)
    if getattr(cp, "segments", None) is not None:     # a chain: say under which load the tips are
        orient = cp.orientation if isinstance(cp.orientation, str) else "rotated"
        title += (f"\nmounted {orient}, gravity {cp.gravity:.4g} m/s^2, payload {cp.payload:.4g} kg; "
                  "tips in the base frame (z along the first module)")
    return ws.plot(path, overlay_xy=overlay, overlay_label=label, title=title)
