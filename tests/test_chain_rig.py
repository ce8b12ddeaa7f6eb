"""The simulated rig with a chain: options as the CLI gives them, hidden per-segment offsets,
sensors reporting what the model predicts, its truth against the chain's numpy equilibrium,
and the workspace under gravity per base orientation."""
import dataclasses

import numpy as np
import pytest

from softctl.errors import ParameterError
from softctl.hardware.plugins import create_controller
from softctl.hardware.sim import SimIMU, SimLengthEncoder, SimRig, SimTipTracker, sim_options
from softctl.models.chain import Chain, ChainParams, Segment

HORIZONTAL = "examples/chains/extensa_two_horizontal.toml"
FOLDABLE = "examples/chains/foldable_three.toml"


@pytest.fixture(scope="module")
def two():
    return Chain.from_file(HORIZONTAL)


def test_chain_rig_from_option_strings_hides_offsets_and_carries_the_files_payload(two):
    r = create_controller("sim", {"model": "chain", "params": HORIZONTAL, "seed": "3"})
    assert r.n_channels == 12 and r.payload == 0.5            # the file's tool, unless --opt payload=
    # hidden offsets on every segment's pressure law and mass (default: Chain.uncertain_parameters)
    assert sorted(r.offsets) == sorted(two.uncertain_parameters())
    for name, v in r.offsets.items():
        nominal = two.params.value(name)
        scale = 0.01 if name.endswith("rest_length") else 0.05
        assert v != nominal and abs(v / nominal - 1) <= 3 * scale + 1e-12
    r.open()
    P = np.linspace(20e3, 120e3, 12)
    r.write(P)
    r.advance(5.0)
    st = r.state()
    # the truth is the chain's numpy equilibrium with the perturbed parameters (a second solver)
    ref = Chain(r.true_params).raw(r.true_pressures, payload=0.5)
    np.testing.assert_allclose(st["tip"], ref["tip"][0], atol=1e-9)
    np.testing.assert_allclose(st["outputs"]["s2.bend"], ref["s2.bend"][0], atol=1e-9)
    nominal = two.tip(r.true_pressures, payload=0.5)
    assert np.linalg.norm(st["tip"] - nominal) > 1e-3            # the offsets matter
    truth = r.truth()
    assert truth["s1.length"] == pytest.approx(ref["s1.length"][0]) and truth["payload"] == 0.5


def test_chain_rig_sensors_report_every_segment_under_the_models_keys(two):
    r = SimRig(model="chain", params=two.params, payload=0.2, offset_scale=0, rest_length_offset=0,
               pressure_noise=0, pressure_resolution=0)
    assert r.sensor_groups["length"] == [(("s1.length",), "s1.length"), (("s2.length",), "s2.length")]
    r.open()
    r.write(np.r_[np.full(6, 60e3), np.zeros(3), np.full(3, 90e3)])
    r.advance(5.0)
    enc, imu, tip = (SimLengthEncoder(controller=r, resolution=1e-9), SimIMU(controller=r, noise=0.0),
                     SimTipTracker(controller=r, noise=0.0))
    assert enc.keys == ("s1.length", "s2.length")
    assert imu.keys == ("s1.alpha", "s1.beta", "s2.alpha", "s2.beta") and tip.keys == ("x", "y", "z")
    for s in (enc, imu, tip):
        s.open()
    ref = two.raw(r.true_pressures, payload=0.2)
    got = {**enc.read(), **imu.read(), **tip.read()}
    assert got["s2.length"] == pytest.approx(ref["s2.length"][0], abs=1e-9)
    b = ref["s2.bend"][0]
    assert got["s2.alpha"] == pytest.approx(np.hypot(*b), abs=1e-12)
    assert got["s2.beta"] == pytest.approx(np.mod(np.arctan2(b[1], b[0]), 2 * np.pi), abs=1e-9)
    assert [got[k] for k in "xyz"] == pytest.approx(ref["tip"][0].tolist(), abs=1e-12)


def test_chain_rig_payload_schedule_and_sim_options(two):
    r = create_controller("sim", sim_options(two, payload=0.0, payload_steps="0.5:0.9", offset_scale=0,
                                             rest_length_offset=0))
    assert r.base_params == two.params
    r.open()
    r.advance(0.4)
    light = r.state()["tip"].copy()
    r.advance(0.2)
    assert r.payload == 0.9
    heavy = r.state()["tip"]
    ref = two.raw(np.zeros(12), payload=0.9)["tip"][0]
    np.testing.assert_allclose(heavy, ref, atol=1e-9)
    assert light[0] - heavy[0] > 0.01                            # base x is up: the tool sags


def test_single_models_keep_their_rig():
    with pytest.raises(ParameterError, match="payload"):
        SimRig(model="foldable", payload=0.5)
    r = SimRig(model="foldable", offset_scale=0.05)
    assert r.offsets == {}                                      # no default offsets for single models
    assert SimLengthEncoder(controller=r).keys == ("length",)


def test_workspace_under_gravity_per_orientation(two):
    """Weightless, the orientation does not matter; with gravity the sag is largest held out
    horizontally, and the world bounding box turns with the base."""
    free = Chain(dataclasses.replace(two.params, gravity=0.0))
    rows = free.workspace_by_orientation(samples=200)
    for r in rows[1:]:
        np.testing.assert_allclose(r.workspace.tips, rows[0].workspace.tips, atol=1e-12)
        assert np.max(r.sag) == 0.0
    rows = {r.orientation: r for r in two.workspace_by_orientation(samples=200)}
    sag = {k: r.summary()["max_sag_m"] for k, r in rows.items()}
    assert sag["horizontal"] > max(sag["upright"], sag["hanging"]) > 0.01, sag
    # a sample's sag is its distance from the weightless tip at the same pressures
    P = rows["horizontal"].workspace.pressures[5]
    heavy = Chain(dataclasses.replace(two.params, orientation="horizontal")).tip(P)
    assert rows["horizontal"].sag[5] == pytest.approx(np.linalg.norm(heavy - free.tip(P, payload=0.5)), rel=1e-9)
    # base z along world +x: the horizontal arm reaches out along x, the hanging one down
    assert rows["horizontal"].summary()["bbox_world"]["max"][0] > 0.5
    assert rows["hanging"].summary()["bbox_world"]["min"][2] < -0.5


def test_foldable_chain_rig_refuses_a_pose_outside_the_paper_model():
    from softctl.errors import GeometryError

    chain = Chain(ChainParams(segments=(Segment("foldable"),) * 2, gravity=0.0))
    r = SimRig(model="chain", params=chain.params, offset_scale=0, rest_length_offset=0)
    r.open()
    r.write(np.array([0.1e6, 0, 0, 0.1e6, 0, 0]))            # inside the pressure box, inside the validity
    r.advance(2.0)
    assert np.all(np.isfinite(r.state()["tip"]))
    assert Chain.from_file(FOLDABLE).n_inputs == 9
    bad = Chain(ChainParams(segments=(Segment("foldable", dataclasses.replace(
        chain.params.segments[0].params, side=0.009)),), gravity=0.0))
    r = SimRig(model="chain", params=bad.params, offset_scale=0, rest_length_offset=0)
    r.open()
    r.write(np.array([0.1e6, 0, 0]))
    r.advance(2.0)
    with pytest.raises(GeometryError):
        r.state()
