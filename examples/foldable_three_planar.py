"""The foldable paper's future-work arm: three foldable modules tracking a planar path.

Paper 000 ends with "a soft manipulator composed of three pneumatic modules" moving on an
air-floating table. ``examples/chains/foldable_three.toml`` is that arm (9 pressures, each
module with its straight arm deployed, gravity 0: the table carries the weight). The path
lies in the table's plane (the base x-z plane): a 100 mm circle every 10 s around the tip of
a pose with every module bent the same way in that plane (bellows 1 and 3 equal, bellows 2
0.03 MPa above them), checked against the workspace before the run.

On the simulated chain rig (hidden 5 % offsets of every module's slice stiffness and 1 % of
its slice rest length, valve lag and dead time, sensor noise) it runs twice:

* the RTI MPC (all 9 pressures, the foldable validity margin of every module as a soft
  limit) with a tip tracker for the offset-free correction;
* the open-loop static inverse of the path (the papers' baseline) on the same rig.

The tip errors come from the rig's hidden truth; the y error shows how far the path leaves
the plane (the controller is free to use every bellows).

Run:  .venv/bin/python examples/foldable_three_planar.py [OUT]   (writes OUT, default
out/foldable_three_planar.png, and OUT with _xz before its extension)
"""
import math
from pathlib import Path

import numpy as np

from softctl.cli.common import ExampleParser
from softctl.control.mpc import MPCSettings
from softctl.control.tracking import OpenLoopInverse, run_tracking
from softctl.control.trajectory import Trajectory
from softctl.control.workspace_check import check_trajectory
from softctl.hardware.sim import sim_options
from softctl.models.chain import Chain
from softctl.progress import Progress

CHAIN = Path(__file__).parent / "chains" / "foldable_three.toml"
DT = 0.02


def planar_pose(u=0.03e6, mid=0.05e6):
    """(9,) Pa: every module bent in the x-z plane (bellows 1 = 3 = mid - u/2, bellows 2 = mid + u)."""
    return np.tile([mid - 0.5 * u, mid + u, mid - 0.5 * u], 3)


def circle_xz(chain, radius=0.1, period=10.0, duration=12.0):
    """A circle in the base x-z plane (y = 0) through the tip of :func:`planar_pose`."""
    c = chain.tip(planar_pose())
    t = np.arange(0.0, duration + 1e-9, DT)
    w = 2 * math.pi / period
    tip = c + radius * np.stack([np.cos(w * t) - 1, 0 * t, np.sin(w * t)], axis=1)
    return Trajectory(t, tip, "planar circle")


def plot_xz(results, traj, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 5))
    ax.plot(traj.tip[:, 0] * 1e3, traj.tip[:, 2] * 1e3, "k--", lw=1, label="reference")
    for name, r in results.items():
        late = r.t >= r.t[0] + 2.0            # the start from the straight arm at rest left out
        ax.plot(r.tip[late, 0] * 1e3, r.tip[late, 2] * 1e3, lw=1.1, label=name)
        ax2.plot(r.t, r.tip_error * 1e3, lw=1, label=f"{name}: |error|")
        ax2.plot(r.t, np.abs(r.tip[:, 1]) * 1e3, lw=0.8, ls=":", label=f"{name}: |y| (out of plane)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [mm]"); ax.set_ylabel("z [mm]"); ax.set_title("tip in the table plane (base x-z), from t = 2 s")
    ax.legend(fontsize=8)
    ax2.set_yscale("log"); ax2.set_xlabel("t [s]"); ax2.set_ylabel("mm"); ax2.legend(fontsize=7)
    fig.suptitle("three foldable modules (paper 000, future work) on the simulated rig")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(out="out/foldable_three_planar.png"):
    chain = Chain.from_file(CHAIN)
    traj = circle_xz(chain)
    print(check_trajectory(chain, traj, dt=0.5).message())
    settings = MPCSettings(dt=DT, horizon=20, tau=0.1, dead_time=0.01, rate_max=1e6 * DT)
    common = dict(options=sim_options(chain), rate=1 / DT, check_workspace=False, notify=lambda msg: None)
    with Progress("MPC run", unit="steps") as bar:                  # on stderr, only on a terminal
        mpc = run_tracking(chain, traj, settings=settings, sensors=["sim-tip"], progress=bar,
                           label="three foldable modules, RTI MPC + tip tracker", **common)
    results = {
        "RTI MPC + tip tracker": mpc,
        "open-loop static inverse": run_tracking(chain, traj, mpc=OpenLoopInverse(chain, traj, DT, rate_max=20e3),
                                                 label="three foldable modules, open loop", **common),
    }
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    results["RTI MPC + tip tracker"].plot(out)
    xz = str(Path(out).with_name(Path(out).stem + "_xz" + Path(out).suffix))
    plot_xz(results, traj, xz)
    print(f"{'run':<26} {'RMS after 2 s':>14} {'max after 2 s':>14} {'max |y|':>10} {'solve median':>13}")
    for name, r in results.items():
        rms, worst = r.settled_error(after=2.0)
        print(f"{name:<26} {rms * 1e3:11.2f} mm {worst * 1e3:11.2f} mm {np.nanmax(np.abs(r.tip[:, 1])) * 1e3:7.2f} mm "
              f"{r.summary()['solve_ms']['median']:10.3f} ms")
    print("(solve times from this machine, indicative only)")
    print(f"plots written to {out} and {xz}")


if __name__ == "__main__":
    ap = ExampleParser(__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default="out/foldable_three_planar.png", help="the plot (.png, .pdf or .svg; default out/foldable_three_planar.png)")
    main(ap.plot_path(ap.parse().out))
