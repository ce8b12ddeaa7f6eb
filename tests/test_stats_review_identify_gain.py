"""``hw identify``'s sensor-gain decision: each gain carries its standard error from the holds'
samples, and a scale error is declared (and written into the map) only beyond the tolerance by
more than 3 standard errors; nearer, it is "inconclusive: hold longer". Ground truth: the
simulated rig's options (``pressure_gain``; ``offset_scale=0 rest_length_offset=0`` leaves the
IMU's noise as the only difference from the model, so the true gain is the option's)."""
import json

import numpy as np

from _cli import run
from softctl.hardware import SafetyConfig, build_plant
from softctl.hardware.identify import identify
from softctl.models import get_model

NOISE_ONLY = {"offset_scale": "0", "rest_length_offset": "0"}


def _identify(options, settle):
    plant = build_plant("sim", options, ["sim-imu"], rate=50, safety=SafetyConfig(thread=False))
    return identify(plant, get_model("extensa"), settle=settle)


def test_a_true_40_percent_gain_error_is_detected_with_its_standard_error():
    for seed in range(3):
        res = _identify({**NOISE_ONLY, "seed": str(seed), "pressure_gain": "3:1.4,5:0.6"}, 1.0)
        d = res.as_dict()
        assert d["scale_error"] == [3, 5] and d["scale_inconclusive"] == []
        for f, true in ((res.findings[2], 1.4), (res.findings[4], 0.6)):
            assert f.scale == "error" and 0 < f.gain_se < 0.15
            assert abs(f.gain - true) < 4 * f.gain_se
            assert res.channel_map.gains[f.bellows] == round(f.gain, 2)
        assert [c["gain_se"] > 0 for c in d["channels"]] == [True] * 6


def test_noise_alone_never_declares_a_scale_error():
    """Exact pressure sensors (gain 1), 0.6 s holds, the rig's 5 % bellows differences: over
    10 seeds the old rule (any gain beyond 20 %) wrote 1.26 and 1.24 (seed 6) and 1.2 (seed 7) into
    the map; now no scale error is declared, those channels are inconclusive and the map's gains stay 1."""
    results = [_identify({"seed": str(seed)}, 0.6) for seed in range(10)]
    written = {seed: r.channel_map.gains.tolist() for seed, r in enumerate(results)
               if r.channel_map is None or np.any(r.channel_map.gains[:6] != 1.0)}
    assert written == {}
    assert [r.as_dict()["scale_error"] for r in results] == [[]] * 10
    inconclusive = {seed: r.as_dict()["scale_inconclusive"] for seed, r in enumerate(results)
                    if r.as_dict()["scale_inconclusive"]}
    assert inconclusive == {6: [2, 4], 7: [3]}
    assert all(any("scale inconclusive" in p and "hold longer" in p for p in results[s].problems) for s in (6, 7))


def test_the_standard_error_shrinks_with_a_longer_hold_and_matches_the_spread():
    short = [_identify({**NOISE_ONLY, "seed": str(s)}, 1.0) for s in range(4)]
    long = [_identify({**NOISE_ONLY, "seed": str(s)}, 4.0) for s in range(4)]
    se_short = np.mean([f.gain_se for r in short for f in r.findings])
    se_long = np.mean([f.gain_se for r in long for f in r.findings])
    # samples x 4: standard error / 2
    assert 0.4 < se_long / se_short < 0.6
    # the standard error is the spread of the gains about their true value 1 (24 channels)
    spread = np.sqrt(np.mean([(f.gain - 1.0) ** 2 for r in short for f in r.findings]))
    assert 0.6 < spread / se_short < 1.5


def test_cli_prints_the_gain_with_its_standard_error(capsys):
    args = ["hw", "identify", "extensa", "--opt", "seed=6", "--settle", "0.6", "--sensor", "sim-imu"]
    code, text, err = run(capsys, *args)
    assert code == 0, err
    lines = {int(ln.split()[0]): ln for ln in text.splitlines() if ln.split() and ln.split()[0].isdigit()}
    assert " +- " in lines[1] and "scale inconclusive: hold longer" in lines[2]
    assert "channel 4: sensor scale inconclusive" in text
    code, text, err = run(capsys, *args, "--json")
    d = json.loads(text)
    assert code == 0 and d["scale_inconclusive"] == [2, 4] and d["scale_error"] == []
    assert all(c["gain_se"] > 0 and c["scale"] in ("ok", "inconclusive") for c in d["channels"])
