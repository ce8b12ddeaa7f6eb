"""The VentOnExit mixin the drivers share: vent and close on every way out of a with-block."""
import pytest

from softctl.errors import HardwareError
from softctl.hardware import VentOnExit


class Recorder(VentOnExit):
    def __init__(self, vent_fails=False):
        self.calls, self.vent_fails = [], vent_fails

    def open(self):
        self.calls.append("open")

    def vent(self):
        self.calls.append("vent")
        if self.vent_fails:
            raise HardwareError("link down")

    def close(self):
        self.calls.append("close")


def test_normal_exit_and_exception_both_vent_then_close():
    with Recorder() as r:
        pass
    assert r.calls == ["open", "vent", "close"]
    r = Recorder()
    with pytest.raises(KeyboardInterrupt):
        with r:
            raise KeyboardInterrupt
    assert r.calls == ["open", "vent", "close"]


def test_failed_vent_raises_on_normal_exit_but_does_not_hide_the_original_error():
    r = Recorder(vent_fails=True)
    with pytest.raises(HardwareError, match="link down"):
        with r:
            pass
    assert r.calls[-1] == "close"
    r = Recorder(vent_fails=True)
    with pytest.raises(ValueError, match="original"):
        with r:
            raise ValueError("original")
    assert r.calls == ["open", "vent", "close"]
