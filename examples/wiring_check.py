"""Wiring check on a scrambled bench: find the channel map, then track through it.

    python examples/wiring_check.py [OUT]      # OUT .png, .pdf or .svg; default out/wiring_check.png

The simulated rig plays a ten-channel valve terminal tubed in whatever order the
tubing allowed: bellows 1..6 on driver channels 7, 2, 9, 4, 1, 6; channels 3 and 8
dead, 5 and 10 spare; channel 9 leaks 40 % of its pressure; bellows 4's pressure
sensor is wired with the wrong sign. ``identify`` (``softctl hw identify``) drives
each channel alone through the safety layer and reads the IMU; the map it finds
then drives the MPC, and the same tracking run with a naive 1:1 guess of the first
six channels shows what the map is worth. (What is left with the map is mostly the
leak: bellows 3 cannot reach the pressures the MPC asks for.)
"""
from softctl.cli.common import ExampleParser
from softctl.control.tracking import run_tracking
from softctl.control.trajectory import builtin
from softctl.hardware import SafetyConfig, build_plant
from softctl.hardware.identify import identify
from softctl.hardware.wiring import ChannelMap
from softctl.models import get_model

BENCH = {"channels": 10, "wiring": "7,2,9,4,1,6", "dead": "3,8", "leak": "9:0.4", "pressure_gain": "4:-1"}

ap = ExampleParser(__doc__.strip().splitlines()[0])
ap.add_argument("out", nargs="?", default="out/wiring_check.png", help="the plot (.png, .pdf or .svg; default out/wiring_check.png)")
out = ap.plot_path(ap.parse().out)
arm = get_model("extensa")
plant = build_plant("sim", BENCH, ["sim-imu", "sim-length"], rate=50, safety=SafetyConfig(thread=False))
found = identify(plant, arm)
print(found.table())

traj = builtin("figure8", arm, duration=6.0, dt=0.02)
for label, cmap in (("found map", found.channel_map), ("naive 1:1 guess", ChannelMap.from_labels("1,2,3,4,5,6", 10))):
    res = run_tracking(arm, traj, options=BENCH, sensors=["sim-length", "sim-imu"], channel_map=cmap,
                       label=f"extensa MPC, {label}")
    rms, mx = res.settled_error(1.0)
    print(f"{label:>16}: tip error after the first second RMS {rms * 1e3:6.2f} mm, max {mx * 1e3:6.2f} mm")
    if cmap is found.channel_map:
        res.plot(out)
print(f"plot written to {out}")
