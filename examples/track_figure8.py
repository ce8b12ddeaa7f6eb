"""Figure-eight tracking with the RTI MPC on the simulated ExtenSA rig.

The rig has hidden per-bellows offsets (area, spring rate, rest length), a valve dead
time and sensor noise; the MPC sees the measured pressures and, for the offset-free
correction, a length encoder and an IMU. The open-loop static inverse (the papers'
baseline) runs on the same rig for comparison.

Run:  .venv/bin/python examples/track_figure8.py [OUT]   (writes OUT, .png, .pdf or .svg; default
out/track_figure8.png)
"""
from pathlib import Path

import numpy as np

from softctl.cli.common import ExampleParser
from softctl.control.trajectory import builtin
from softctl.control.tracking import OpenLoopInverse, run_tracking
from softctl.models import get_model


def main(out="out/track_figure8.png"):
    arm = get_model("extensa")
    traj = builtin("figure8", arm, duration=10.0, dt=0.02)
    mpc = run_tracking(arm, traj, sensors=["sim-length", "sim-imu"], label="extensa RTI MPC, figure-eight")
    ol = run_tracking(arm, traj, mpc=OpenLoopInverse(arm, traj, 0.02, rate_max=20e3))
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    mpc.plot(out)
    for name, r in (("MPC (length + IMU)", mpc), ("open-loop static inverse", ol)):
        e = r.tip_error
        print(f"{name:<26} RMS {np.sqrt(np.mean(e ** 2)) * 1e3:7.3f} mm, after 1 s "
              f"{np.sqrt(np.mean(e[50:] ** 2)) * 1e3:7.3f} mm")
    print(mpc.summary())
    print(f"plot written to {out}")


if __name__ == "__main__":
    ap = ExampleParser(__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default="out/track_figure8.png", help="the plot (.png, .pdf or .svg; default out/track_figure8.png)")
    main(ap.plot_path(ap.parse().out))
