"""Workspace of the foldable pneumatic module (paper 000, section 3.3, Figure 5).

Samples the three bellows pressures uniformly in [0.01, 0.1] MPa, with the straight arm
deployed (L_S = L_full) and without it (the actuator alone), and draws the 3-D tip
clouds and their x-y projection with the Table 2 hexagon (tips at the six vertex
pressure sets). Usage::

    python examples/foldable_workspace.py [OUT]      # OUT .png, .pdf or .svg; default out/foldable_workspace.png
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from softctl.cli.common import ExampleParser  # noqa: E402
from softctl.models.foldable import FoldableModule, FoldableParams  # noqa: E402


def main(out: str = "out/foldable_workspace.png", samples: int = 4000) -> Path:
    with_arm = FoldableModule(FoldableParams().deployed())
    alone = FoldableModule(FoldableParams(arm_length=0.0))
    ws_arm = with_arm.sample_workspace(samples, seed=0)
    ws_alone = alone.sample_workspace(samples, seed=0)
    hexagon, label = with_arm.workspace_overlay()

    fig = plt.figure(figsize=(13, 6.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax = fig.add_subplot(1, 2, 2)
    for ws, style, name in ((ws_arm, dict(c="tab:blue", marker="*"), "with straight arm"),
                            (ws_alone, dict(c="tab:red", marker="o"), "actuator alone")):
        t = ws.tips * 1e3
        ax3.scatter(t[:, 0], t[:, 1], t[:, 2], s=2, alpha=0.3, **style)
        ax.scatter(t[:, 0], t[:, 1], s=2, alpha=0.3, label=name, **style)
    h = np.vstack([hexagon, hexagon[:1]]) * 1e3
    ax.plot(h[:, 0], h[:, 1], "k-", lw=1.5, label=label)
    for i, (x, y) in enumerate(hexagon * 1e3):
        ax.annotate(f"V-{i + 1}", (x, y), textcoords="offset points", xytext=(6, 6))
    ax3.set_xlabel("x [mm]"); ax3.set_ylabel("y [mm]"); ax3.set_zlabel("z [mm]")
    ax3.set_title("tip workspace, 3-D")
    ax.set_xlabel("x [mm]"); ax.set_ylabel("y [mm]"); ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize=8,
              markerscale=4)
    ax.set_title("x-y projection (base centroid at the origin)")
    fig.suptitle(f"foldable module, pressures in [0.01, 0.1] MPa, {samples} samples each")
    fig.tight_layout(rect=(0, 0, 1, 0.95))          # the suptitle above the axes' titles
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")  # the legend below the axes is in the picture
    plt.close(fig)

    s = ws_arm.summary()
    print(f"with arm: max lateral reach {s['max_lateral_m']:.3f} m, "
          f"z in [{s['bbox']['min'][2]:.3f}, {s['bbox']['max'][2]:.3f}] m")
    s = ws_alone.summary()
    print(f"actuator alone: max lateral reach {s['max_lateral_m']:.3f} m")
    for i, (x, y) in enumerate(hexagon):
        print(f"V-{i + 1}: tip x-y = ({x:+.3f}, {y:+.3f}) m")
    print(f"plot written to {path}")
    return path


if __name__ == "__main__":
    ap = ExampleParser(__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default="out/foldable_workspace.png",
                    help="the plot (.png, .pdf or .svg; default out/foldable_workspace.png)")
    main(ap.plot_path(ap.parse().out))
