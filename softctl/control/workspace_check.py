"""Is a trajectory inside the workspace? Reported before a run starts.

Every sample of the trajectory goes through the static inverse (warm-started along
the path); samples whose nearest reachable tip is farther than ``tol`` are outside.
The report says how many, where the worst one is (time, target, nearest reachable
tip, distance) and what limits it (pressure bounds, length or bending limits).

A target that is outside is a warning: the controller tracks as close as the limits
allow. A target farther from the nearest reachable tip than :data:`ABSURD_FACTOR` times
the arm's size (the largest distance of a reachable tip from the base along the
trajectory) is an error instead (:class:`~softctl.errors.UnreachableError`): no arm
tracks that, and it is almost always a trajectory in the wrong unit (mm read as m) or a
broken file; tracking it would only report fallbacks and a meaningless error figure.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import UnreachableError

#: a target this many times the arm's size away from anything reachable is refused
ABSURD_FACTOR = 10.0


@dataclass(frozen=True)
class WorkspaceReport:
    """Outside-workspace report of a trajectory.

    Attributes
    ----------
    inside : every sample is reachable
    n_outside : number of samples outside
    n_samples : samples checked
    worst_distance : largest distance to the nearest reachable tip, m
    worst_time : time of that sample, s
    worst_target : (3,) its target tip, m
    worst_nearest : (3,) the nearest reachable tip, m
    limit : what limits the nearest point there
    first_time, last_time : first and last time outside, s (nan when inside)
    pressures : (T, n) static-inverse pressures of every sample, Pa (exact min-norm for
        ExtenSA-type arms; for the others an exact, not necessarily least-norm, solution)
    """

    inside: bool
    n_outside: int
    n_samples: int
    worst_distance: float
    worst_time: float
    worst_target: np.ndarray
    worst_nearest: np.ndarray
    limit: str
    first_time: float
    last_time: float
    pressures: np.ndarray

    def message(self) -> str:
        if self.inside:
            return f"trajectory inside the workspace ({self.n_samples} samples checked)"
        t = np.round(self.worst_target, 4).tolist()
        nb = np.round(self.worst_nearest, 4).tolist()
        return (f"trajectory leaves the workspace at {self.n_outside} of {self.n_samples} samples "
                f"(t = {self.first_time:.3f} .. {self.last_time:.3f} s); worst at t = "
                f"{self.worst_time:.3f} s: target {t} m is {self.worst_distance * 1e3:.2f} mm from "
                f"the nearest reachable tip {nb} m ({self.limit})")

    def as_dict(self) -> dict:
        return {"inside": self.inside, "n_outside": self.n_outside, "n_samples": self.n_samples,
                "worst_distance_m": self.worst_distance, "worst_time_s": self.worst_time,
                "worst_target_m": self.worst_target.tolist(),
                "worst_nearest_m": self.worst_nearest.tolist(), "limit": self.limit}


def check_trajectory(model, trajectory, payload: float | None = 0.0, dt: float | None = None,
                     tol: float = 1e-6) -> WorkspaceReport:
    """Check ``trajectory`` (a :class:`~softctl.control.trajectory.Trajectory`) against
    ``model``'s workspace at ``payload`` (kg; None: the model's default, a chain file's);
    samples every ``dt`` s (default: its own). Models of any kind (a chain: gravity and
    every segment's limits) go through the same static inverse."""
    from .inverse import StaticInverse

    traj = trajectory.resample(dt) if dt is not None else trajectory
    inv = StaticInverse(model, payload=payload, tol=tol)
    res = inv.solve_many(traj.tip, "tip", min_norm=False)
    d = np.array([r.distance for r in res])
    out = np.array([not r.reachable for r in res])
    P = np.array([r.pressures for r in res])
    i = int(np.argmax(np.where(out, d, -1.0))) if out.any() else int(np.argmax(d))
    size = max(float(np.linalg.norm(r.tip)) for r in res)
    if out.any() and not (d[i] <= ABSURD_FACTOR * size):
        t = np.asarray(traj.tip[i], float).tolist()
        raise UnreachableError(f"trajectory target {t} m at t = {traj.t[i]:.3f} s is {d[i]:.6g} m from the nearest "
                               f"reachable tip, more than {ABSURD_FACTOR:g} times the arm's size ({size:.3g} m): "
                               "is the trajectory in metres (not mm)?")
    times = traj.t[out]
    return WorkspaceReport(
        inside=not out.any(), n_outside=int(out.sum()), n_samples=int(d.size),
        worst_distance=float(d[i]) if out.any() else 0.0, worst_time=float(traj.t[i]),
        worst_target=traj.tip[i].copy(), worst_nearest=res[i].tip.copy(),
        limit=res[i].message if out.any() else "",
        first_time=float(times[0]) if times.size else float("nan"),
        last_time=float(times[-1]) if times.size else float("nan"), pressures=P)
