"""Two ExtenSA modules mounted horizontally, carrying a 0.5 kg tool, on the simulated chain rig.

The arm (``examples/chains/extensa_two_horizontal.toml``: 12 pressures, a 0.1 kg flange
between the modules) carries its own weight and the tool. The rig hides per-module offsets
(bellows area, spring rate, rest length, module mass) and has valve lag, dead time and
sensor noise. The task: lift and lower the tool around a 40 mm circle in the vertical plane
(base x is up) in 4 s, twice, with the RTI MPC, three ways:

* the controller told the tool's weight (0.5 kg);
* the tool unknown to the controller (0 kg) and nothing estimating it;
* the tool unknown, the payload EKF estimating it (``PayloadEKF.for_plant``: the keys the
  rig's sensors report, ``s1.length``, ``s2.length``, ``s1.alpha`` ... and ``x, y, z``);

each with two sensor sets: the modules' length encoders and IMUs alone (the MPC's offset-free
correction composes the measured module poses into a measured tip, ``Chain.measured_tip``;
the IMUs' 0.5 deg noise per module makes it a noisy one), and with a tip tracker as well (the
direct measurement, used first). The offset-free correction absorbs most of an unmodelled
tool either way; the EKF's estimate shows what it weighs (biased by the hidden stiffness
offsets where only the encoders and IMUs see it). Errors are measured against the rig's
hidden truth. Before the runs the path is checked against the workspace under gravity (the static
inverse through the chain's equilibrium).

Run:  .venv/bin/python examples/chain_horizontal_tool.py [OUT]   (writes OUT, default
out/chain_horizontal_tool.png, and OUT with _tracker before its extension: the EKF runs)
"""
import math
from pathlib import Path

import numpy as np

from softctl.cli.common import ExampleParser
from softctl.control.mpc import MPCSettings
from softctl.control.tracking import run_tracking
from softctl.control.trajectory import Trajectory
from softctl.control.workspace_check import check_trajectory
from softctl.estimation.ekf import PayloadEKF
from softctl.hardware.sim import sim_options
from softctl.interfaces import PassThrough
from softctl.models.chain import Chain
from softctl.progress import Progress

CHAIN = Path(__file__).parent / "chains" / "extensa_two_horizontal.toml"
DT = 0.02
TOOL = 0.5


def circle(chain, radius=0.04, period=4.0, loops=2.0):
    """A circle in the base x-y plane (x is up) through the tip at 60 kPa in every bellows."""
    centre = chain.tip(np.full(chain.n_inputs, 60e3), payload=TOOL) - [radius, 0.0, 0.0]
    t = np.arange(0.0, loops * period + 1e-9, DT)
    w = 2 * math.pi / period
    tip = centre + radius * np.stack([np.cos(w * t), np.sin(w * t), 0 * t], axis=1)
    return Trajectory(t, tip, "vertical circle")


def main(out="out/chain_horizontal_tool.png"):
    chain = Chain.from_file(CHAIN)
    traj = circle(chain)
    report = check_trajectory(chain, traj, payload=TOOL, dt=0.25)
    print(report.message())
    settings = MPCSettings(dt=DT, horizon=20, tau=0.1, dead_time=0.01, rate_max=1e6 * DT)
    estimators = {
        "tool known (0.5 kg)": lambda plant: PassThrough(TOOL),
        "tool unknown": lambda plant: PassThrough(0.0),
        "tool unknown, payload EKF": lambda plant: PayloadEKF.for_plant(chain, plant, payload=0.0),
    }
    sensor_sets = {"encoders + IMUs": ["sim-length", "sim-imu"],
                   "+ tip tracker": ["sim-length", "sim-imu", "sim-tip"]}
    results = {}
    steps = int(round(traj.duration / DT)) + 1
    runs = len(sensor_sets) * len(estimators)
    with Progress("chain runs", runs * steps, "steps") as bar:     # on stderr, only on a terminal
        for sname, sensors in sensor_sets.items():
            for ename, est in estimators.items():
                done = len(results) * steps
                results[sname, ename] = run_tracking(
                    chain, traj, settings=settings, options=sim_options(chain, payload=TOOL), sensors=sensors,
                    rate=1 / DT, estimator=est, check_workspace=False, notify=lambda msg: None,
                    label=f"2 x ExtenSA horizontal, 0.5 kg tool\n{sname}, {ename}",
                    progress=lambda k, n, done=done: bar(done + k))
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    results["encoders + IMUs", "tool unknown, payload EKF"].plot(out)
    tracker_plot = str(Path(out).with_name(Path(out).stem + "_tracker" + Path(out).suffix))
    results["+ tip tracker", "tool unknown, payload EKF"].plot(tracker_plot)
    print(f"{'sensors':<17} {'controller':<27} {'RMS after 1 s':>14} {'max after 1 s':>14} {'solve median':>13} "
          f"{'payload est.':>13}")
    for (sname, ename), r in results.items():
        rms, worst = r.settled_error(after=1.0)
        s = r.summary()
        print(f"{sname:<17} {ename:<27} {rms * 1e3:11.2f} mm {worst * 1e3:11.2f} mm "
              f"{s['solve_ms']['median']:10.3f} ms {r.payload_est[-1]:10.3f} kg")
    print("(solve times from this machine, indicative only; the rig hides ~5 % offsets of every module's "
          "stiffness and mass, which the EKF's payload estimate partly absorbs)")
    print(f"plots written to {out} and {tracker_plot}")


if __name__ == "__main__":
    ap = ExampleParser(__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default="out/chain_horizontal_tool.png", help="the plot (.png, .pdf or .svg; default out/chain_horizontal_tool.png)")
    main(ap.plot_path(ap.parse().out))
