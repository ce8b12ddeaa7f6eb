"""The ``pneudrive`` driver and its sensors against an emulated PneuDrive board (no spidev).

The board (``tests/_pneudrive_peer.py``) packs and unpacks the frame with :mod:`struct`
from ``origarm_ros`` ``include/myData.h``, independently of the driver's numpy dtypes,
and carries an ExtenSA arm (softctl's model) so the sensors can be checked against the
arm's true length and end-plate angles.
"""
from __future__ import annotations

import math
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from softctl.errors import HardwareError, LimitError, ParameterError
from softctl.hardware import PressureController
from softctl.hardware.pneudrive import (FRAME_BYTES, PneuDrive, PneuDriveIMU, PneuDriveLength,
                                        SpidevTransport, decode_reply, encode_commands, parse_segments,
                                        plate_angles, quaternion_multiply)

from _pneudrive_peer import CMD, SEN, PneuDrivePeer, plate_quaternion


def _open(peer=None, **kw):
    peer = peer or PneuDrivePeer()
    d = PneuDrive(transport=peer, **kw)
    d.open()
    return peer, d


# -- the frame of myData.h --------------------------------------------------------------------

def test_frame_is_658_bytes_of_9_by_6_records_and_ten_info_bytes():
    # 9 * 6 * sizeof(COMMANDDATA = int16[5] + uint16) + char infos[10]
    assert FRAME_BYTES == 9 * 6 * 12 + 10 == 658 and CMD.size == SEN.size == 12
    hpa = np.arange(54).reshape(9, 6) * 37 - 900
    tx = encode_commands(hpa)
    assert len(tx) == 658 and tx[-10:] == bytes(10)
    for k in range(54):
        v0, v1, v2, v3, v4, kind = CMD.unpack_from(tx, 12 * k)
        assert (v0, kind) == (hpa.flat[k], 1) and (v1, v2, v3, v4) == (0, 0, 0, 0)


@settings(max_examples=50)
@given(st.lists(st.tuples(st.integers(-32768, 32767), st.integers(0, 65535),
                          st.lists(st.integers(-32768, 32767), min_size=4, max_size=4)),
                min_size=54, max_size=54))
def test_reply_decoding_matches_struct(records):
    raw = b"".join(SEN.pack(p, d, *q) for p, d, q in records) + bytes(10)
    rec = decode_reply(raw)
    for k, (p, d, q) in enumerate(records):
        s, b = divmod(k, 6)
        assert (rec["pressure"][s, b], rec["distance"][s, b]) == (p, d)
        assert rec["quaternion"][s, b].tolist() == q
    with pytest.raises(ValueError, match="657 bytes"):
        decode_reply(raw[:-1])


# -- the driver ---------------------------------------------------------------------------------

def test_commands_in_hpa_gauge_for_used_segments_zero_elsewhere_and_readings_in_pa():
    peer, d = _open(segments="0,2")
    assert isinstance(d, PressureController) and d.n_channels == 12
    p = np.r_[np.arange(6) * 10e3, -np.arange(6) * 5e3]
    d.write(p)
    values, kinds = peer.commands[-1]
    assert values[0].tolist() == [0, 100, 200, 300, 400, 500]        # hPa
    assert values[2].tolist() == [0, -50, -100, -150, -200, -250]
    assert not values[[1, 3, 4, 5, 6, 7, 8]].any()                    # unused segments vented
    assert np.all(kinds == 1)                                         # pressureCommandType
    for _ in range(200):                                              # tau 50 ms, dt 10 ms per transfer
        meas = d.read()
    # absolute hPa on the wire: within 1 hPa and the 25 Pa of rounding the atmosphere
    np.testing.assert_allclose(meas, p, atol=100.0)
    np.testing.assert_allclose(meas, np.r_[peer.pressure[0], peer.pressure[2]], atol=100.0)
    d.vent()
    assert not peer.commands[-1][0].any()
    d.close()


def test_rated_range_and_options():
    d = PneuDrive(transport=PneuDrivePeer())
    np.testing.assert_array_equal(d.limits[0], [-100e3] * 6)          # the bellows' sensors, paper 003
    np.testing.assert_array_equal(d.limits[1], [300e3] * 6)
    assert PneuDrive(transport=PneuDrivePeer(), p_max="2e5").limits[1].tolist() == [200e3] * 6
    assert parse_segments("0-2") == (0, 1, 2)
    for kw, match in [({"p_max": "3.5e5"}, "rated range"), ({"p_min": "-2e5"}, "rated range"),
                      ({"segments": "9"}, "0..8"), ({"segments": "1,1"}, "twice"), ({"mode": 4}, "mode"),
                      ({"segments": "3,1"}, "segments='3,1' is not in increasing order"),
                      ({"speed": 1}, "unknown option 'speed'"), ({"transport": object()}, "no open")]:
        with pytest.raises(ParameterError, match=match):
            PneuDrive(**{"transport": PneuDrivePeer(), **kw})
    with pytest.raises(ParameterError, match="spidevB.C"):
        PneuDrive(device="/dev/ttyUSB0")
    assert PneuDrive(device="/dev/spidev1.2").transport.bus == 1


def test_out_of_range_commands_never_reach_the_board():
    peer, d = _open()
    n = peer.transfers
    for bad in ([3.5e5, 0, 0, 0, 0, 0], [np.nan] * 6, [0] * 5):
        with pytest.raises((LimitError, ValueError)):
            d.write(bad)
    assert peer.transfers == n
    d.close()
    with pytest.raises(HardwareError, match="before open"):
        d.write([0.0] * 6)


@pytest.mark.parametrize("fault", ["short", "silent", "zeros", "glitch"])
def test_an_implausible_reply_is_retried_and_a_lasting_one_vents_and_raises(fault):
    peer, d = _open(retries=2)
    d.write([20e3] * 6)
    peer.fault, peer.fault_count = fault, 1
    d.read()                                          # one bad reply: the repeated transfer succeeds
    assert d.bad_replies == 1 and d.last_error
    peer.fault, peer.fault_count = fault, None
    with pytest.raises(HardwareError, match=r"read failed after 3 transfer\(s\).*tried to vent: done"):
        d.read()
    assert not peer.commands[-1][0].any()             # the zeros went out
    d.close()


def test_a_frozen_board_is_a_fault_after_stale_timeout():
    peer, d = _open(stale_timeout=0.05)
    d.read()
    peer.fault = "frozen"
    d.read()
    time.sleep(0.06)
    with pytest.raises(HardwareError, match="stopped updating"):
        d.read()
    peer.fault = None
    d.close()
    peer2, d2 = _open(stale_timeout=0)
    peer2.fault = "frozen"
    d2.read()
    time.sleep(0.01)
    d2.read()                                         # stale_timeout=0: the check is off
    d2.close()


def test_a_failing_bus_is_a_hardware_error():
    peer, d = _open()
    peer.fault = "closed"
    with pytest.raises(HardwareError, match="SPI transfer failed.*SPI bus gone"):
        d.write([1e3] * 6)
    with pytest.raises(HardwareError, match="cannot open the SPI link"):
        PneuDrive(transport=_BrokenLink()).open()


class _BrokenLink:
    def open(self):
        raise OSError("no such device")

    def close(self):
        pass

    def transfer(self, data):
        return data


def test_no_board_at_open_fails_and_closes_the_link():
    peer = PneuDrivePeer()
    peer.fault = "silent"
    d = PneuDrive(transport=peer)
    with pytest.raises(HardwareError, match="no board answering"):
        d.open()
    assert not peer.is_open


def test_spidev_transport_without_spidev_says_how_to_install():
    code = ("import sys; sys.modules['spidev'] = None\n"
            "from softctl.hardware.pneudrive import SpidevTransport\n"
            "try:\n    SpidevTransport('/dev/spidev0.0').open()\n"
            "except Exception as e:\n    print(type(e).__name__, e)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "HardwareError" in out.stdout and "softctl[pneudrive]" in out.stdout
    assert SpidevTransport("/dev/spidev0.1").cs == 1


# -- sensors on the frame -------------------------------------------------------------------------

def test_plate_angles_match_an_independent_rotation():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        n = Rotation.from_quat([q[1], q[2], q[3], q[0]]).apply([0.0, 0.0, 1.0])
        alpha, beta = plate_angles(q)
        assert math.isclose(alpha, math.acos(np.clip(n[2], -1, 1)), abs_tol=1e-9)
        assert math.isclose(beta, math.atan2(n[1], n[0]) % (2 * math.pi), abs_tol=1e-9)
        # a mounting rotation q0 is taken out: q = q0 * q_plate gives q_plate's angles
        q0 = rng.normal(size=4)
        q0 /= np.linalg.norm(q0)
        a2, b2 = plate_angles(quaternion_multiply(q0, q), q0)
        assert math.isclose(a2, alpha, abs_tol=1e-9) and math.isclose(b2, beta, abs_tol=1e-9)
    assert plate_angles(plate_quaternion(0.4, 1.0)) == pytest.approx((0.4, 1.0), abs=1e-12)
    assert plate_angles((1, 0, 0, 0)) == (0.0, 0.0)


def test_length_and_imu_sensors_report_the_arms_state_and_only_fresh_values():
    peer, d = _open(PneuDrivePeer(payload=0.5))
    length, imu = PneuDriveLength(controller=d), PneuDriveIMU(controller=d)
    length.open(), imu.open()
    assert length.keys == ("length",) and imu.keys == ("alpha", "beta")
    for _ in range(100):
        d.write([60e3, 30e3, 0.0, 0.0, 0.0, 30e3])
        d.read()
    truth = peer.history[-1]                                          # what the last reply carried
    got_l, got_i = length.read(), imu.read()
    assert got_l["length"] == pytest.approx(truth["length"], abs=1e-3)      # 1 mm counts
    assert got_i["alpha"] == pytest.approx(truth["alpha"], abs=2e-3)
    assert got_i["beta"] == pytest.approx(truth["beta"], abs=2e-2)
    assert truth["alpha"] > 0.05
    assert length.read() == {} and imu.read() == {}        # no transfer since: nothing new
    d.read()
    assert "length" in length.read()
    one = PneuDriveLength(controller=d, nodes=3, scale=2e-3, offset=0.01)
    assert one.read()["length"] == pytest.approx(2 * truth["length"] + 0.01, abs=3e-3)
    d.close()


def test_imu_without_a_fresh_or_a_unit_quaternion_reports_nothing():
    peer, d = _open(PneuDrivePeer(imu=False))           # no IMU: the node sends zeros
    imu = PneuDriveIMU(controller=d)
    d.read()
    assert imu.read() == {} and imu.rejected == 0       # never changed: not fresh (ActiveIMU)
    peer2, d2 = _open(PneuDrivePeer())
    imu2 = PneuDriveIMU(controller=d2, tolerance=0.0)   # any rounding of |q| is refused
    d2.read()
    d2.read()
    assert imu2.read() == {} and imu2.rejected == 1
    with pytest.raises(ParameterError, match="unit quaternion"):
        PneuDriveIMU(controller=d2, q0="1,1,0,0")
    with pytest.raises(ParameterError, match="node"):
        PneuDriveIMU(controller=d2, node=6)


def test_sensors_need_the_pneudrive_controller():
    from softctl.hardware.sim import SimRig

    with pytest.raises(ParameterError, match="needs --controller pneudrive"):
        PneuDriveLength(controller=SimRig())
    with pytest.raises(ParameterError, match="needs --controller pneudrive"):
        PneuDriveIMU(controller=None)


def test_plant_with_both_sensors_gives_the_ekf_the_papers_measurements(tmp_path):
    from softctl.estimation.ekf import PayloadEKF
    from softctl.hardware.plant import build_plant
    from softctl.loop import read_log, run_loop
    from softctl.models import get_model

    peer = PneuDrivePeer(payload=0.5)
    plant = build_plant("pneudrive", {"transport": peer}, ["pneudrive-length", "pneudrive-imu"], rate=100)
    frames = plant.sensors[0][1]._source                   # the driver's latest_frame, as the sensor reads it
    model = get_model("extensa")
    ekf = PayloadEKF.for_plant(model, plant)
    assert set(ekf.config.sensors) == {"pressures", "length", "imu", "tip"}     # tip: used if x, y, z come
    assert ekf.config.length_resolution == pytest.approx(1e-3)

    class Hold:
        def make_step(self, x):
            return np.array([40e3, 20e3, 0.0, 0.0, 0.0, 20e3])

    log = tmp_path / "run.csv"
    run_loop(plant, Hold(), ekf, steps=30, log=log)
    rows = read_log(log)
    truth = peer.history[frames().seq - 1]                              # what the last read carried
    assert truth["alpha"] > 0.05
    assert rows["sens_length"][-1] == pytest.approx(truth["length"], abs=2e-3)
    assert rows["sens_alpha"][-1] == pytest.approx(truth["alpha"], abs=5e-3)
    assert rows["sens_beta"][-1] == pytest.approx(truth["beta"], abs=5e-2)
    assert not peer.commands[-1][0].any() and not peer.is_open      # vented and closed at the end
