"""Round 3 review of the payload EKF: configurations that cannot estimate a payload are
refused, and an out-of-range sensor is refused with a hint that fits the value read."""
from __future__ import annotations

import numpy as np
import pytest

from softctl.errors import InputError, ParameterError
from softctl.estimation import EKFConfig, PayloadEKF
from softctl.interfaces import Measurement
from softctl.models import get_model

U = np.full(6, 80e3)          # Pa, held


@pytest.fixture(scope="module")
def arm():
    return get_model("extensa")


def test_payload_model_none_is_refused_not_a_filter_blind_to_the_payload():
    # "none" is a payload model of the model definition (the payload left out): the payload
    # column of H would be zero and the estimate would stay at its prior whatever was hung
    with pytest.raises(ParameterError, match=r"EKFConfig.payload_model = 'none'; allowed: exact, approx"):
        EKFConfig(payload_model="none")
    with pytest.raises(ParameterError, match=r"payload_model = 'exactt'"):
        EKFConfig(payload_model="exactt")


def test_both_payload_models_see_the_payload(arm):
    length = arm.evaluate(U, payload=0.5).length
    for model in ("exact", "approx"):
        ekf = PayloadEKF(arm, EKFConfig(payload_model=model))
        _, H = ekf.model_outputs(np.r_[U, 0.5])
        assert H[0, 6] > 5e-4                                    # m/kg: ~0.86 mm/kg at this pose
        for k in range(150):
            x = ekf.make_step(Measurement(t=0.02 * k, pressures=U, sensors={"length": length}), U)
        assert abs(x.payload - 0.5) < 0.15


def _feed(arm, sensors, n=25):
    ekf = PayloadEKF(arm, EKFConfig(sensors=("pressures", "length", "imu")))
    for k in range(n):
        ekf.make_step(Measurement(t=0.02 * k, pressures=U, sensors=dict(sensors)), U)
    return ekf


def test_an_encoder_in_mm_is_still_named_as_such(arm):
    with pytest.raises(InputError, match=r"'length' = 358 .* is the encoder reporting metres \(not mm\)\?"):
        _feed(arm, {"length": 358.0})


@pytest.mark.parametrize("value, hint, not_hint", [
    (0.72, "longer than the arm can stretch: a payload beyond what it can carry", "mm"),
    (-0.024, "no pose of the arm is that short", "mm"),
])
def test_a_length_in_metres_out_of_range_is_not_blamed_on_millimetres(arm, value, hint, not_hint):
    # 0.72 m is what a 500 kg payload stretches the arm to (softctl pose extensa --payload 500 gives
    # 0.68-0.72 m); telling that user to check for millimetres sends them the wrong way
    with pytest.raises(InputError) as err:
        _feed(arm, {"length": value})
    msg = str(err.value)
    assert hint in msg and not_hint not in msg and "first 20 readings" in msg


@pytest.mark.parametrize("alpha, hint", [
    (30.0, "is the IMU reporting radians (not degrees)?"),
    (-0.2, "a bending angle is never negative"),
    (400.0, "no bending angle is that large"),
])
def test_imu_out_of_range_hint_fits_the_value(arm, alpha, hint):
    with pytest.raises(InputError) as err:
        _feed(arm, {"alpha": alpha, "beta": 1.0})
    msg = str(err.value)
    assert hint in msg
    if alpha < 0:
        assert "degrees" not in msg
