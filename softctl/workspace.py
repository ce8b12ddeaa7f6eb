"""Sampled tip workspaces and their plots."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Workspace:
    """A sampled workspace.

    Attributes
    ----------
    model : model name
    pressures : (n, channels) Pa, the sampled pressures
    tips : (n, 3) m, tip positions in the base frame
    """

    model: str
    pressures: np.ndarray
    tips: np.ndarray

    @property
    def bbox_min(self) -> np.ndarray:
        return self.tips.min(axis=0)

    @property
    def bbox_max(self) -> np.ndarray:
        return self.tips.max(axis=0)

    def summary(self) -> dict:
        """JSON-ready summary: sample count, bounding box (m), largest reach (m)."""
        return {"model": self.model, "samples": int(self.tips.shape[0]),
                "bbox": {"min": [float(v) for v in self.bbox_min],
                         "max": [float(v) for v in self.bbox_max]},
                "max_reach_m": float(np.max(np.linalg.norm(self.tips, axis=1))),
                "max_lateral_m": float(np.max(np.hypot(self.tips[:, 0], self.tips[:, 1])))}

    def xy_hull(self) -> np.ndarray:
        """Vertices (m) of the convex hull of the x-y projection, counter-clockwise."""
        from scipy.spatial import ConvexHull

        pts = self.tips[:, :2]
        return pts[ConvexHull(pts).vertices]

    def plot(self, path=None, overlay_xy: np.ndarray | None = None, overlay_label: str = "",
             title: str | None = None):
        """3-D view and x-y projection; ``overlay_xy`` (k, 2) m is drawn as a closed polygon.

        Everything, the legend included, lies inside the figure's canvas (no tight bounding
        box needed when saving). Returns the matplotlib figure; writes it to ``path`` if given.
        """
        import matplotlib

        if path is not None:
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        t = self.tips * 1e3
        fig = plt.figure(figsize=(11, 5), layout="constrained")
        ax = fig.add_subplot(1, 2, 1, projection="3d")
        ax.scatter(t[:, 0], t[:, 1], t[:, 2], s=2, c=t[:, 2], cmap="viridis")
        ax.set_xlabel("x [mm]"); ax.set_ylabel("y [mm]"); ax.set_zlabel("z [mm]")
        ax.set_title("tip workspace (3-D)")
        # the box drawn smaller than its axes, so that its tick and axis labels stay inside them
        # (the layout sees the axes, not what a 3-D view draws beyond them)
        ax.set_box_aspect(None, zoom=_ZOOM_3D)
        ax2 = fig.add_subplot(1, 2, 2)
        ax2.scatter(t[:, 0], t[:, 1], s=2, alpha=0.4, label="sampled tips")
        if overlay_xy is not None:
            o = np.vstack([overlay_xy, overlay_xy[:1]]) * 1e3
            ax2.plot(o[:, 0], o[:, 1], "r-o", lw=1.5, label=overlay_label or "overlay")
        ax2.set_aspect("equal")
        ax2.set_xlabel("x [mm]"); ax2.set_ylabel("y [mm]")
        ax2.set_title("x-y projection")
        ax2.grid(True, alpha=0.3)
        # right of the projection, outside the sampled cloud; the layout keeps it on the canvas
        leg = ax2.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize=8)
        leg.legend_handles[0].set_sizes([12.0])                    # the tips' dot, visible
        fig.suptitle(title or f"{self.model}: {t.shape[0]} samples")
        _uncrowd_3d_ticks(fig, ax)
        if path is not None:
            fig.savefig(path, dpi=120)
            plt.close(fig)
        return fig


#: scale of a 3-D box in its axes (1 fills them, its labels then spill over)
_ZOOM_3D = 0.8


def _crowded(texts, gap: float) -> bool:
    """Whether two of ``texts`` (visible, non-empty) come closer than ``gap`` pixels."""
    boxes = [t.get_window_extent().padded(gap / 2) for t in texts if t.get_visible() and t.get_text()]
    return any(a.overlaps(b) for k, a in enumerate(boxes) for b in boxes[k + 1:])


def _drawn_tick_labels(axis) -> list:
    """The major tick labels a 3-D ``axis`` drew last, at the places it drew them.

    (``axis.get_ticklabels()`` would first move them back to their 2-D places.)"""
    lo, hi = sorted(axis.get_view_interval())
    eps = 1e-9 * max(hi - lo, 1e-300)
    locs = axis.get_majorticklocs()
    return [axis.majorTicks[k].label1 for k, v in enumerate(locs) if lo - eps <= v <= hi + eps]


def _uncrowd_3d_ticks(fig, ax, start: int = 6) -> None:
    """Fewer major ticks on each axis of the 3-D ``ax`` until no two of its tick labels run
    together ("-1000-750-500-250"): at most ``start`` bins, one fewer while two labels come
    closer than a third of their font size, down to 2; then each axis label moved out until
    it clears its tick labels. Lays the figure out once, then redraws only the axis at hand
    (a 3-D axis places its labels when drawn) to measure them."""
    from matplotlib.ticker import MaxNLocator

    fig.draw_without_rendering()
    get_renderer = getattr(fig.canvas, "get_renderer", None)
    renderer = get_renderer() if get_renderer is not None else None

    def redraw(axis):
        if renderer is not None:
            axis.draw(renderer)            # the axes' projection is the layout's: one axis is enough
        else:
            fig.draw_without_rendering()

    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        for nbins in range(start, 1, -1):
            axis.set_major_locator(MaxNLocator(nbins=nbins, steps=[1, 2, 2.5, 5, 10]))
            redraw(axis)
            labels = _drawn_tick_labels(axis)
            gap = labels[0].get_fontsize() * fig.dpi / 72 / 3 if labels else 0.0
            if not _crowded(labels, gap):
                break
        # the axis label clear of its tick labels (a 3-D label sits at a fixed distance)
        for _ in range(8):
            label = axis.label
            if not (label.get_visible() and label.get_text()):
                break
            box = label.get_window_extent()
            if not any(box.overlaps(t.get_window_extent()) for t in _drawn_tick_labels(axis) if t.get_text()):
                break
            axis.labelpad += 4
            redraw(axis)
