"""Open-loop pressure program on the simulated rig: what the controller's model gets wrong.

    python examples/sim_rig_open_loop.py [OUT]      # OUT .png, .pdf or .svg; default out/sim_rig_open_loop.png

Runs a pressure program (a slow rotation of the bending plane, one bellows pair at a
time) at 100 Hz in simulated time on the ``sim`` rig with a hidden 0.51 kg payload and
per-bellows parameter offsets, logs every step, and compares the rig's true pose with
what the unloaded nominal model predicts for the measured pressures -- the mismatch an
MPC with offset-free correction and an EKF for the payload have to remove.
"""
import math
import tempfile
from pathlib import Path

import numpy as np

from softctl.cli.common import ExampleParser
from softctl.hardware import build_plant
from softctl.interfaces import PassThrough
from softctl.loop import read_log, run_loop
from softctl.models import get_model


class RotatingBend:
    """Two neighbouring bellows at 120 kPa, the pair stepping round the arm every 2 s."""

    def __init__(self, n=6, period=2.0, level=120e3):
        self.n, self.period, self.level = n, period, level
        self.info = {}

    def make_step(self, x):
        i = int(x.t // self.period) % self.n
        u = np.zeros(self.n)
        u[i] = u[(i + 1) % self.n] = self.level
        self.info = {"status": f"pair {i + 1}+{(i + 1) % self.n + 1}"}
        return u


ap = ExampleParser(__doc__.strip().splitlines()[0])
ap.add_argument("out", nargs="?", default="out/sim_rig_open_loop.png", help="the plot (.png, .pdf or .svg; default out/sim_rig_open_loop.png)")
out = ap.plot_path(ap.parse().out)
plant = build_plant("sim", {"payload": 0.51, "seed": 1}, ["sim-length", "sim-imu"], rate=100)
with tempfile.TemporaryDirectory() as d:
    res = run_loop(plant, RotatingBend(), PassThrough(), duration=12.0, log=Path(d) / "run.csv")
    log = read_log(res.log_path)
    res.plot(out)
P = np.stack([log[f"meas_{i + 1}"] for i in range(6)], axis=1)
model = get_model("extensa").raw(P)
true_tip = np.stack([log["true_x"], log["true_y"], log["true_z"]], axis=1)
err = np.linalg.norm(model["tip"] - true_tip, axis=1)
settled = log["t"] > 1.0
print(f"{res.steps} steps, {res.deadline_misses} deadline misses, slew-limited values {res.slew_limited}")
print("nominal unloaded model vs the rig (hidden 0.51 kg and per-bellows offsets), after 1 s:")
print(f"  tip error     median {1e3 * np.median(err[settled]):.1f} mm, max {1e3 * err[settled].max():.1f} mm")
print(f"  length error  median {1e3 * np.median(np.abs(model['length'] - log['true_length'])[settled]):.1f} mm")
print(f"  bending error median "
      f"{math.degrees(np.median(np.abs(model['alpha'] - log['true_alpha'])[settled])):.2f} deg")
print(f"  IMU vs truth  alpha std {math.degrees(np.std((log['sens_alpha'] - log['true_alpha'])[settled])):.2f} deg")
print(f"plot written to {out}")
