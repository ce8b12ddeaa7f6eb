"""The simulated rig under heavy payloads: its hidden truth is a pose of the arm, equal to the
model's static equilibrium, and a payload the arm cannot carry within its length is refused.

Review finding: with 100 kg on a bent arm the rig's equilibrium solve (plain Newton from the
unloaded pose, the numpy fallback included) ended at a length of -1.28 m and alpha 16.9 rad
(-6.04 m at 500 kg), poses the arm cannot have.
"""
import math

import numpy as np
import pytest

from _cli import run
from softctl.errors import LimitError
from softctl.hardware.sim import SimRig
from softctl.models import get_model
from softctl.models.extensa import BellowsArmParams, bellows_angles, equilibrium
from test_hw_sim import quiet_rig as quiet

P0 = BellowsArmParams()
ARM = get_model("extensa")
#: the bellows pressures (Pa) at t = 0.52 s of the review's run, where the rig reported -1.28 m
REVIEW_P = np.array([-99026.68002412019, 102379.11931944844, 196454.30674129067,
                     76575.6753553465, -50973.12897673384, -95571.40263516872])
#: the limit with the default parameters, written out: N k (length_max - l0 - A p_min / k) / g
LIMIT = 6 * 1900.0 * (0.50 - 0.25 + 2.8e-3 * 100e3 / 1900.0) / 9.81


def settle(rig, P, seconds=3.0):
    rig.write(P)
    for _ in range(int(round(seconds / 0.01))):
        rig.advance(0.01)
    return rig.state()


def force_balance(P, payload, A, k, l0, length, bend):
    """Eqs. 1-2 with the hanging payload (eq. 19 in vector form), written out here (N, N m)."""
    th = bellows_angles(P0)
    bx, by = bend
    li = length - P0.radius * (bx * np.cos(th) + by * np.sin(th))
    F = P * A - k * (li - l0)
    a = math.hypot(bx, by)
    mg = payload * P0.gravity
    lever = mg * length * (1 - math.cos(a)) / a ** 2 if a > 1e-8 else mg * length * 0.5
    return np.array([F.sum() + mg * math.cos(a), (F * P0.radius * np.cos(th)).sum() + lever * bx,
                     (F * P0.radius * np.sin(th)).sum() + lever * by])


def assert_physical_and_bounded(P, payload, length, bend):
    """A pose of the arm, inside the bounds the closed form gives: the payload straightens the
    arm (0 < s <= 1) and pulls it by at most its weight over the springs, m g / (N k)."""
    free = ARM.evaluate(P, payload_model="none", check_pressures=False)
    th = bellows_angles(P0)
    bellows = length - P0.radius * (bend[0] * np.cos(th) + bend[1] * np.sin(th))
    assert bellows.min() > 0, bellows
    alpha = math.hypot(*bend)
    assert alpha <= free.alpha + 1e-12
    assert abs(length - free.length) <= payload * P0.gravity / (6 * P0.stiffness) + 1e-12


def test_the_review_case_is_the_model_pose():
    """Fails before the fix: at exactly these pressures the rig's physics gave length -1.28 m,
    alpha 16.9 rad (the plain Newton iteration is chaotic there: 1e-8 Pa away it converged)."""
    rig = quiet(payload=100.0)
    st = rig._physics.state(REVIEW_P, 100.0)
    ref = ARM.evaluate(REVIEW_P, payload=100.0)
    assert (st["length"], st["alpha"]) == (pytest.approx(0.353238, abs=1e-6), pytest.approx(0.593262, abs=1e-6))
    np.testing.assert_allclose(st["length"], ref.length, rtol=0, atol=1e-10)
    np.testing.assert_allclose(st["bend"], ref.bend, rtol=0, atol=1e-10)
    # and the rig settled there, through its valves
    st = settle(rig, REVIEW_P)
    ref = ARM.evaluate(rig.true_pressures, payload=100.0)
    assert st["length"] == pytest.approx(0.35324, abs=1e-5)
    np.testing.assert_allclose(st["length"], ref.length, rtol=0, atol=1e-10)
    np.testing.assert_allclose(st["bend"], ref.bend, rtol=0, atol=1e-10)
    assert_physical_and_bounded(rig.true_pressures, 100.0, st["length"], st["bend"])


@pytest.mark.parametrize("payload", [100.0, 300.0, 500.0])
def test_the_numpy_force_balance_finds_the_physical_root(payload):
    """The full force balance, which the rig falls back on, with no limit of its own: the root
    that is a pose of the arm (it converged to -0.005 m, alpha 2.3 rad at 500 kg; did not
    converge at 100 kg), equal to the closed form of eq. 19."""
    e = equilibrium(P0, REVIEW_P, payload)
    assert e["converged"] and e["physical"]
    ref = ARM.evaluate(REVIEW_P, payload=payload)
    np.testing.assert_allclose(e["length"], ref.length, rtol=0, atol=1e-10)
    np.testing.assert_allclose(e["bend"], ref.bend, rtol=0, atol=1e-10)


def box(n_random, seed):
    corners = np.where((np.arange(64)[:, None] >> np.arange(6)) & 1, P0.p_max, P0.p_min)
    rng = np.random.default_rng(seed)
    return np.vstack([corners, REVIEW_P, rng.uniform(P0.p_min, P0.p_max, (n_random, 6))])


@pytest.mark.parametrize("payload", [0.0, 0.51, 5.0, 20.0, 50.0, 100.0, 200.0, 300.0, 400.0, 0.999 * LIMIT])
def test_rig_physics_over_the_pressure_box_is_the_model_equilibrium(payload):
    rig = quiet(payload=payload)
    P = box(150, int(payload))
    ref = ARM.raw(P, payload=payload)
    ones = np.ones(6)
    for i in range(P.shape[0]):
        st = rig._physics.state(P[i], payload)
        assert abs(st["length"] - ref["length"][i]) < 1e-9, (P[i], st["length"], ref["length"][i])
        np.testing.assert_allclose(st["bend"], ref["bend"][i], rtol=0, atol=1e-9)
        assert_physical_and_bounded(P[i], payload, st["length"], st["bend"])
        res = force_balance(P[i], payload, P0.area * ones, P0.stiffness * ones, P0.rest_length * ones,
                            st["length"], st["bend"])
        assert np.max(np.abs(res)) < 1e-7


@pytest.mark.parametrize("payload", [20.0, 100.0, 400.0])
def test_rig_with_offsets_balances_its_forces(payload):
    """Hidden per-bellows offsets: no closed form, but the force balance written out here holds
    at the rig's pose, and the pose is one of the arm."""
    rig = SimRig(payload=payload, offset_seed=3, pressure_noise=0.0)
    rig.open()
    for P in box(60, 7):
        st = rig._physics.state(P, payload)
        res = force_balance(P, payload, rig.area, rig.stiffness, rig.rest_length, st["length"], st["bend"])
        assert np.max(np.abs(res)) < 1e-7
        th = bellows_angles(P0)
        assert (st["length"] - P0.radius * (st["bend"][0] * np.cos(th) + st["bend"][1] * np.sin(th))).min() > 0
        assert st["alpha"] < math.pi


def test_payload_steps_mid_run_settle_to_the_model_pose():
    rig = quiet(payload=0.0, payload_steps="1:20,2:100,3:300,4:0.5,5:50", tau=0.05)
    rig.write(REVIEW_P)
    expected = {0.9: 0.0, 1.9: 20.0, 2.9: 100.0, 3.9: 300.0, 4.9: 0.5, 5.9: 50.0}
    seen = []
    for step in range(1, 601):
        rig.advance(0.01)
        st = rig.state()
        # every step, settled or not (pressures moving, payload jumping): a bounded physical pose
        assert_physical_and_bounded(rig.true_pressures, rig.payload, st["length"], st["bend"])
        t = round(step * 0.01, 2)
        if t in expected:
            assert rig.payload == expected[t]
            ref = ARM.evaluate(rig.true_pressures, payload=rig.payload)
            np.testing.assert_allclose(st["length"], ref.length, rtol=0, atol=1e-10)
            np.testing.assert_allclose(st["bend"], ref.bend, rtol=0, atol=1e-10)
            seen.append(t)
    assert seen == sorted(expected)
    rig.set_payload(150.0)                      # a weight hung on by hand, mid-run
    st = rig.state()
    ref = ARM.evaluate(rig.true_pressures, payload=150.0)
    np.testing.assert_allclose(st["length"], ref.length, rtol=0, atol=1e-10)


def test_the_limit_is_the_length_bound_at_the_lowest_pressures():
    rig = quiet()
    assert rig.payload_limit == pytest.approx(LIMIT, rel=1e-12)
    # at the limit the arm at its lowest pressures hangs exactly at length_max ...
    low = np.full(6, P0.p_min)
    assert rig._physics.state(low, rig.payload_limit)["length"] == pytest.approx(P0.length_max, abs=1e-12)
    # ... and just beyond it no pressure of the box keeps the arm within length_max
    lengths = ARM.raw(box(3000, 1), payload=1.001 * LIMIT)["length"]
    assert lengths.min() > P0.length_max
    # a narrower rated range, a leak or a dead valve lower what the arm carries
    assert quiet(p_min=-50e3).payload_limit < LIMIT
    assert quiet(leak="1:0.5").payload_limit < LIMIT
    assert quiet(dead="2").payload_limit < LIMIT
    # with offsets: the rig's own arm; its length at the lowest pressures near length_max
    off = SimRig(offset_seed=5)
    off.open()
    assert abs(off.payload_limit - LIMIT) < 0.2 * LIMIT
    assert off._physics.state(low, off.payload_limit)["length"] == pytest.approx(P0.length_max, abs=2e-3)


def test_a_payload_beyond_the_limit_is_refused_with_value_and_limit():
    with pytest.raises(LimitError, match=r"payload = 500 kg .*payload limit 461\.8 kg"):
        quiet(payload=500.0)
    with pytest.raises(LimitError, match=r"payload_steps payload at 2 s = 470 kg"):
        quiet(payload_steps="1:5,2:470")
    rig = quiet(payload=10.0)
    with pytest.raises(LimitError, match=r"payload = 462 kg"):
        rig.set_payload(462.0)
    assert rig.payload == 10.0
    rig.set_payload(461.0)
    assert rig.payload == 461.0


def test_cli_refuses_a_payload_beyond_the_limit_in_one_line(capsys, tmp_path):
    code, out, err = run(capsys, "track", "extensa", "--sensor", "sim-length", "--opt", "payload=500",
                         "--opt", "offset_scale=0", "--opt", "rest_length_offset=0", "--estimate-payload",
                         "--duration", "1", "--log", str(tmp_path / "x.csv"))
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("softctl: error: ") and "500 kg" in lines[0] and "461.8 kg" in lines[0]
    assert not (tmp_path / "x.csv").exists()


def test_cli_track_under_100_kg_logs_physical_truth(capsys, tmp_path):
    import csv

    log = tmp_path / "x.csv"
    code, out, err = run(capsys, "track", "extensa", "--sensor", "sim-length", "--opt", "payload=100",
                         "--opt", "offset_scale=0", "--opt", "rest_length_offset=0", "--estimate-payload",
                         "--duration", "1", "--log", str(log))
    assert code == 0, err
    rows = list(csv.DictReader(log.open()))
    assert len(rows) >= 50
    for r in rows:
        P = np.array([float(r[f"true_p_{i}"]) for i in range(1, 7)])
        ref = ARM.evaluate(P, payload=100.0, check_pressures=False)
        assert float(r["true_length"]) == pytest.approx(float(ref.length), abs=1e-9)
        assert float(r["true_alpha"]) == pytest.approx(float(ref.alpha), abs=1e-9)
