"""``hw identify``'s sensor-scale verdict with the simulated rig's default bellows differences
(5 % area and spring-rate offsets, drawn from the seed) and its IMU's noise: a 40 % scale error
is an "error" at the default 1 s holds on whichever bellows it sits, a small one with short
holds never is, and what stays ambiguous is "inconclusive: hold longer". Ground truth: the rig's
``pressure_gain`` option; the gain a sound sensor shows on each bellows (``h``) comes from the
same rig with a noise-free IMU."""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from softctl.hardware import HardwarePlant, SafetyConfig, build_plant
from softctl.hardware.identify import SCALE_SIGMAS, identify, scale_bound, scale_decision
from softctl.hardware.sim import SimIMU, SimRig
from softctl.models import get_model

MODEL = get_model("extensa")


def _identify(options: dict, settle: float = 1.0):
    plant = build_plant("sim", options, ["sim-imu"], rate=50, safety=SafetyConfig(thread=False))
    return identify(plant, MODEL, settle=settle)


@functools.lru_cache(maxsize=None)
def _bellows_gain(seed: int) -> tuple:
    """The gain a sound sensor shows on each bellows of the rig of ``seed`` without IMU noise:
    the bellows' own difference from the model (``h`` of the identify module docstring)."""
    rig = SimRig(seed=seed)
    plant = HardwarePlant(rig, [("imu", SimIMU(rig, noise=0.0))], rate=50, safety=SafetyConfig(thread=False))
    return tuple(f.gain for f in identify(plant, MODEL).findings)


@pytest.mark.parametrize("channel", range(1, 7))
@pytest.mark.parametrize("seed", range(6))
def test_a_sensor_reading_40_percent_low_is_an_error_on_every_bellows(seed, channel):
    """Seeds 0-5 put the error on 36 bellows whose own gains are 0.87-1.16: among them seed 4's
    bellows 1 (1.16: the sensor's 0.6 reads 0.69 +- 0.05), seed 0's bellows 3 and seed 1's bellows
    6 (1.04 and 1.07, the noise up by about 2 standard errors), which the rule before (tolerance
    + 3 standard errors: 0.35 from 1) called inconclusive."""
    res = _identify({"seed": str(seed), "pressure_gain": f"{channel}:0.6"})
    verdicts = [f.scale for f in res.findings]
    assert verdicts == ["error" if c == channel else "ok" for c in range(1, 7)], [
        (f.channel + 1, round(f.gain, 3), round(f.gain_se, 3)) for f in res.findings]
    f = res.findings[channel - 1]
    assert abs(f.gain - 0.6 * _bellows_gain(seed)[channel - 1]) < 4 * f.gain_se
    assert res.as_dict()["scale_error"] == [channel] and res.as_dict()["scale_inconclusive"] == []
    gains = res.channel_map.gains
    assert gains[channel - 1] == round(f.gain, 2)
    assert [g for i, g in enumerate(gains) if i != channel - 1] == [1.0] * 5
    assert "pressure sensor reads" in f.note and not any("inconclusive" in p for p in res.problems)


@pytest.mark.parametrize("seed", range(4))
def test_a_sensor_reading_40_percent_high_is_an_error_where_its_bellows_does_not_hide_it(seed):
    """1.4 x on a bellows whose own gain is at least 1 reads at least 1.4 (gain_se about 0.07):
    an error; the rule before called most of them inconclusive (its bound 0.2 + 3 x 0.07 = 0.41).
    On a weaker bellows (own gain 0.88-1) the reading may come within the noise of the tolerance,
    and a short hold may rightly leave it inconclusive: only its gain is checked there."""
    h = _bellows_gain(seed)
    strong = [c for c in range(6) if h[c] >= 1.0]
    assert strong
    for c in range(6):
        res = _identify({"seed": str(seed), "pressure_gain": f"{c + 1}:1.4"})
        f = res.findings[c]
        assert abs(f.gain - 1.4 * h[c]) < 4 * f.gain_se
        if c in strong:
            assert f.scale == "error", (c + 1, h[c], f.gain, f.gain_se)
            assert res.channel_map.gains[c] == round(f.gain, 2)
        assert [g.scale for g in res.findings if g.channel != c] == ["ok"] * 5


def test_a_small_error_with_short_holds_is_never_a_scale_error():
    """2 % errors on two channels, short 0.6 s holds (gain_se 0.06-0.11, against 0.05 at 1 s),
    10 seeds: nothing is written and no channel, healthy or not, is a scale error; the ones noise
    and bellows push beyond 20 % are inconclusive with the advice to hold longer, and 4 s holds
    decide them as ok."""
    options = {"pressure_gain": "2:0.98,5:1.02"}
    results = {seed: _identify({**options, "seed": str(seed)}, settle=0.6) for seed in range(10)}
    assert {s: r.as_dict()["scale_error"] for s, r in results.items()} == {s: [] for s in range(10)}
    assert all(r.channel_map is not None and np.all(r.channel_map.gains == 1.0) for r in results.values())
    unsure = {s: r.as_dict()["scale_inconclusive"] for s, r in results.items() if r.as_dict()["scale_inconclusive"]}
    assert unsure, "no ambiguous case: the short hold does not exercise the inconclusive verdict"
    for seed, chans in unsure.items():
        res = results[seed]
        for c in chans:
            f = res.findings[c - 1]
            assert 0.2 < abs(f.gain - 1) <= scale_bound(f.gain_se, 0.2)
            assert "scale inconclusive: hold longer" in f.note
            assert f"but not beyond {scale_bound(f.gain_se, 0.2):.0%}, the tolerance and 3 standard errors combined" in f.note
            assert any(p.startswith(f"channel {c}: sensor scale inconclusive") and "--settle" in p
                       for p in res.problems)
        longer = _identify({**options, "seed": str(seed)}, settle=4.0)
        assert [longer.findings[c - 1].scale for c in chans] == ["ok"] * len(chans)


def test_the_bound_adds_the_tolerance_and_the_noise_in_quadrature():
    assert SCALE_SIGMAS == 3.0
    assert scale_bound(0.05, 0.2) == pytest.approx(0.25)            # hypot(0.2, 0.15)
    assert scale_bound(0.0, 0.2) == 0.2                              # no noise: the tolerance alone
    assert scale_bound(0.1, 0.0) == pytest.approx(0.3)               # no tolerance: 3 standard errors
    # the cases that separate it from tolerance + 3 se (0.35): 0.71 +- 0.05 is clear now
    assert scale_decision(0.71, 0.05, 0.2) == "error"
    assert scale_decision(1.3, 0.05, 0.2) == "error"
    assert scale_decision(-0.71, 0.05, 0.2) == "error"              # the sign apart
    # beyond the tolerance, within the bound: still inconclusive
    assert scale_decision(0.78, 0.05, 0.2) == "inconclusive"
    assert scale_decision(1.24, 0.05, 0.2) == "inconclusive"
    assert scale_decision(1.26, 0.1, 0.2) == "inconclusive"         # a short hold's standard error
    # within the tolerance: ok however small the standard error; without one: beyond is an error
    assert scale_decision(1.19, 1e-6, 0.2) == "ok" and scale_decision(0.81, None, 0.2) == "ok"
    assert scale_decision(1.21, None, 0.2) == "error"
    # the bound never falls below either margin alone
    for se in (0.0, 0.01, 0.05, 0.2):
        assert scale_bound(se, 0.2) >= max(0.2, 3 * se) and scale_bound(se, 0.2) <= 0.2 + 3 * se
        assert scale_bound(se, 0.2) == pytest.approx(math.hypot(0.2, 3 * se))
