"""Pick-and-place with the two-module manipulator (paper 001), planned and tracked by the MPC.

The paper drives this sequence with hand-programmed open-loop pressures: rest pose above
point A, the gripper closes, move above point B, the gripper opens, return. Here the
points are tip positions, the path between them is planned as smooth (cosine-blended)
tip segments with dwell times, and the RTI MPC tracks it on the simulated rig (hidden
parameter offsets, valve lag and dead time, sensor noise). The gripper channel does not
move the tip; the MPC pins it to "open" (0 Pa) or "closed" (the model's
``grip_close_pressure``) at the scheduled times and ramps it at the rate bound.

Run:  .venv/bin/python examples/pick_and_place.py [OUT]   (writes OUT, .png, .pdf or .svg; default
out/pick_and_place.png)
"""
from pathlib import Path

import numpy as np

from softctl.cli.common import ExampleParser
from softctl.control.mpc import MPCSettings, RTIController
from softctl.control.trajectory import Trajectory
from softctl.control.tracking import run_tracking
from softctl.models import get_model

DT = 0.02


def plan(points, times):
    """Tip path through ``points`` (k, 3) reached at ``times`` (k,), cosine blends, DT samples."""
    t = np.arange(0.0, times[-1] + 1e-9, DT)
    tip = np.empty((t.size, 3))
    for i, ti in enumerate(t):
        j = min(np.searchsorted(times, ti, side="right") - 1, len(times) - 2)
        s = np.clip((ti - times[j]) / (times[j + 1] - times[j]), 0.0, 1.0)
        w = 0.5 - 0.5 * np.cos(np.pi * s)
        tip[i] = (1 - w) * points[j] + w * points[j + 1]
    return Trajectory(t, tip, "pick-and-place")


class PickAndPlace:
    """The MPC with the gripper schedule: pin the gripper channel as the sequence says."""

    def __init__(self, mpc, gripper: int, schedule):
        self.mpc, self.gripper, self.schedule = mpc, gripper, schedule
        self.name = mpc.name

    @property
    def horizon(self):
        return self.mpc.horizon

    @property
    def info(self):
        return self.mpc.info

    @property
    def settings(self):
        return self.mpc.settings

    def set_reference(self, *a):
        self.mpc.set_reference(*a)

    def make_step(self, x):
        value = [v for t0, v in self.schedule if x.t >= t0 - 1e-9][-1]
        self.mpc.pin_channel(self.gripper, value)
        return self.mpc.make_step(x)


def main(out="out/pick_and_place.png", duration=None):
    """Plan, track on the sim rig, print the errors, plot; returns the TrackingResult."""
    man = get_model("manipulator")
    n, g = man.n_inputs, man.gripper_index
    close = man.params.grip_close_pressure
    lo, hi = man.pressure_limits()
    home = man.raw(np.zeros(n))["tip"][0]
    pa = np.zeros(n); pa[[0, 4]] = [7e3, 4e3]          # point A: module 1 ch1, module 2 ch1
    pb = np.zeros(n); pb[[1, 5]] = [7e3, 4e3]          # point B: module 1 ch2, module 2 ch2
    A, B = man.raw(pa)["tip"][0], man.raw(pb)["tip"][0]
    #            rest  above A     (grip)  above B      (release)  home
    points = np.array([home, home, A, A, A, B, B, B, home])
    times = np.array([0.0, 0.5, 2.5, 3.0, 4.0, 6.5, 7.0, 8.0, 10.0])
    traj = plan(points, times)
    schedule = [(0.0, 0.0), (3.0, close), (7.0, 0.0)]    # gripper: open, close at A, open at B
    s = MPCSettings(dt=DT, horizon=20, tau=0.1, dead_time=0.01, rate_max=1e3)
    ctl = PickAndPlace(RTIController(man, s), g, schedule)
    res = run_tracking(man, traj, mpc=ctl, duration=duration,
                       label="manipulator pick-and-place (RTI MPC)")
    e = res.tip_error
    print(f"points: home {np.round(home * 1e3, 1)} mm, A {np.round(A * 1e3, 1)} mm, "
          f"B {np.round(B * 1e3, 1)} mm")
    for name, t0, t1 in (("at A (gripper closing)", 3.0, 4.0), ("at B (gripper opening)", 7.0, 8.0)):
        m = (res.t >= t0) & (res.t < t1)
        if not m.any():
            continue
        print(f"tip error {name}: mean {np.mean(e[m]) * 1e3:.3f} mm, max {np.max(e[m]) * 1e3:.3f} mm")
    print(res.summary())

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.plot(*(res.ref.T * 1e3), "k--", lw=1, label="planned path")
    ax.plot(*(res.tip.T * 1e3), lw=1.5, label="tip (sim rig)")
    for name, p in (("home", home), ("A", A), ("B", B)):
        ax.scatter(*(p * 1e3), s=40)
        ax.text(*(p * 1e3), f" {name}")
    ax.set_xlabel("x [mm]"); ax.set_ylabel("y [mm]"); ax.set_zlabel("z [mm]")
    ax.legend(fontsize=8)
    ax.set_title("pick-and-place path")
    ax = fig.add_subplot(1, 2, 2)
    ax.plot(res.t, e * 1e3, label="tip error [mm]")
    ax.plot(res.t, res.commands[:, g] / 1e3, label="gripper command [kPa]")
    for t0, v in schedule[1:]:
        ax.axvline(t0, color="0.6", ls=":")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=8)
    ax.set_title("tracking error and gripper")
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    print(f"plot written to {out}")
    res.points = {"home": home, "A": A, "B": B}
    return res


if __name__ == "__main__":
    ap = ExampleParser(__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default="out/pick_and_place.png", help="the plot (.png, .pdf or .svg; default out/pick_and_place.png)")
    main(ap.plot_path(ap.parse().out))
