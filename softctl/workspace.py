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

        Returns the matplotlib figure; writes it to ``path`` if given.
        """
        import matplotlib

        if path is not None:
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        t = self.tips * 1e3
        fig = plt.figure(figsize=(11, 5))
        ax = fig.add_subplot(1, 2, 1, projection="3d")
        ax.scatter(t[:, 0], t[:, 1], t[:, 2], s=2, c=t[:, 2], cmap="viridis")
        ax.set_xlabel("x [mm]"); ax.set_ylabel("y [mm]"); ax.set_zlabel("z [mm]")
        ax.set_title("tip workspace (3-D)")
        ax2 = fig.add_subplot(1, 2, 2)
        ax2.scatter(t[:, 0], t[:, 1], s=2, alpha=0.4, label="sampled tips")
        if overlay_xy is not None:
            o = np.vstack([overlay_xy, overlay_xy[:1]]) * 1e3
            ax2.plot(o[:, 0], o[:, 1], "r-o", lw=1.5, label=overlay_label or "overlay")
        ax2.set_aspect("equal")
        ax2.set_xlabel("x [mm]"); ax2.set_ylabel("y [mm]")
        ax2.set_title("x-y projection")
        ax2.grid(True, alpha=0.3)
        ax2.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, fontsize=8)
        fig.suptitle(title or f"{self.model}: {t.shape[0]} samples")
        fig.tight_layout()
        if path is not None:
            fig.savefig(path, dpi=120, bbox_inches="tight")
            plt.close(fig)
        return fig
