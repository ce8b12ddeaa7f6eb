"""A glitching tip tracker in a tracking run: its implausible readings are rejected by the
controller's offset-free correction (``MPCSettings.innovation_max``), the run tracks as if they
had not come, and the summary (``softctl track --json``) counts them."""
import numpy as np

from softctl.control.trajectory import builtin
from softctl.control.tracking import run_tracking
from softctl.loop import read_log
from softctl.models import get_model

GLITCH_STEPS = range(10, 15)


class GlitchingTracker:
    """A sensor with only the documented Protocol (open, close, read): a temperature every
    step (so it is never silent) and, at the glitch steps, a tip 1e3 m away."""

    def __init__(self, glitch: bool):
        self.glitch, self.reads = glitch, 0

    def open(self):
        pass

    def close(self):
        pass

    def read(self):
        k, self.reads = self.reads, self.reads + 1
        if self.glitch and k in GLITCH_STEPS:
            return {"temperature": 21.0, "x": 1e3, "y": 0.0, "z": 0.0}
        return {"temperature": 21.0}


def _run(glitch, log):
    arm = get_model("extensa")
    traj = builtin("figure8", arm, duration=1.0, dt=0.02)
    return run_tracking(arm, traj, rate=50, duration=1.0, sensors=[GlitchingTracker(glitch)],
                        notify=lambda msg: None, log=log)


def test_a_glitching_tracker_is_rejected_and_counted_and_changes_no_command(tmp_path):
    clean, glitchy = _run(False, tmp_path / "clean.csv"), _run(True, tmp_path / "glitchy.csv")
    s = glitchy.summary()
    assert s["disturbance_rejects"] == len(GLITCH_STEPS)
    assert clean.summary()["disturbance_rejects"] == 0
    assert s["fallbacks"] == 0 and s["steps"] == clean.summary()["steps"]
    np.testing.assert_array_equal(glitchy.commands, clean.commands)
    log = read_log(tmp_path / "glitchy.csv")
    assert int(np.nansum(np.asarray(log["ctrl_disturbance_rejected"], float))) == len(GLITCH_STEPS)
    assert np.nanmax(np.asarray(log["ctrl_disturbance_rejects"], float)) == len(GLITCH_STEPS)
    assert np.nanmax(np.asarray(log["ctrl_disturbance_innovation_m"], float)) > 999.0
