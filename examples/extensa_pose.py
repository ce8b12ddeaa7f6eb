"""ExtenSA pose and tip for a few pressure sets, unloaded and with the paper's payloads.

    python examples/extensa_pose.py

Prints the pose from the model (eq. 18), then with 0.51 kg and 0.9 kg hanging from the end
plate: the paper's approximation (eqs. 20-21) next to the exact solution of eq. 19.
"""
import math

import numpy as np

from softctl.cli.common import ExampleParser
from softctl.models.extensa import BellowsArm

ExampleParser(__doc__.strip().splitlines()[0]).parse()     # no options: --help, or an error for any
arm = BellowsArm()
sets_kpa = {
    "all vented": [0, 0, 0, 0, 0, 0],
    "all 100 kPa": [100] * 6,
    "bellows 1 at 150 kPa": [150, 0, 0, 0, 0, 0],
    "bellows 1+2 at 150, 4+5 vacuum": [150, 150, 0, -80, -80, 0],
}
print(f"{'pressures':<32} {'payload':>8} {'model':>7} {'alpha deg':>10} {'beta deg':>9} {'length mm':>10}  tip mm")
for label, p in sets_kpa.items():
    P = np.array(p, float) * 1e3
    for m, model in [(0.0, "none"), (0.51, "approx"), (0.51, "exact"), (0.9, "approx"), (0.9, "exact")]:
        pose = arm.evaluate(P, payload=m, payload_model=model)
        tip = ", ".join(f"{1e3 * v:7.1f}" for v in pose.tip)
        flag = "" if pose.within_limits else "  (outside limits: " + "; ".join(pose.violations) + ")"
        print(f"{label:<32} {m:>6.2f}kg {model:>7} {math.degrees(pose.alpha):10.2f} "
              f"{math.degrees(pose.beta):9.1f} {1e3 * pose.length:10.1f}  [{tip}]{flag}")
