"""The foldable module's gravity error: how far its own weight moves the tip, per mounting.

The foldable paper (000) blames gravity for its largest model error, 23-33 mm at the tip with
one bellows at low pressure. This prints the tip shift of the weighted model (the chain model's
mass estimate of one foldable module, gravity 9.81 m/s^2) against the weightless one, with
bellows 1 alone at 0.02 .. 0.1 MPa, for each mounting: the README table of section "Chains of
modules", as markdown.

Run:  .venv/bin/python examples/foldable_gravity_error.py
"""
import numpy as np

from softctl.cli.common import ExampleParser
from softctl.models.chain import Chain, ChainParams, Segment

PRESSURES = (0.02e6, 0.04e6, 0.06e6, 0.08e6, 0.1e6)      # Pa, bellows 1 alone
MOUNTINGS = {
    "upright": "upright (gravity along -z; it bends further)",
    "hanging": "hanging (it straightens)",
    "horizontal": "horizontal (bellows 1 alone bends it toward 120 deg, partly downhill)",
}


def shifts(orientation: str) -> np.ndarray:
    """Tip shift, m, of the weighted module against the weightless one at each of PRESSURES."""
    weighted = Chain(ChainParams(segments=(Segment("foldable"),), orientation=orientation, gravity=9.81))
    weightless = Chain(ChainParams(segments=(Segment("foldable"),), orientation=orientation, gravity=0.0))
    return np.array([np.linalg.norm(weighted.tip(u) - weightless.tip(u))
                     for u in (np.array([p, 0.0, 0.0]) for p in PRESSURES)])


def main():
    print("| mounting | tip shift, mm | toward the paper's trend (larger at low pressure)? |")
    print("|---|---|---|")
    for key, label in MOUNTINGS.items():
        s = shifts(key)
        if np.all(np.diff(s) > 0):
            trend = "no: grows with pressure"
        elif np.all(np.diff(s) < 0):
            # the paper measured 23-33 mm
            trend = "yes, but larger than the measured errors" if s.min() > 0.033 else "yes"
        else:
            trend = "no: not monotonic"
        print(f"| {label} | {' / '.join(f'{1e3 * v:.1f}' for v in s)} | {trend} |")


if __name__ == "__main__":
    ExampleParser(__doc__.splitlines()[0]).parse()         # no options: --help, or an error for any
    main()
