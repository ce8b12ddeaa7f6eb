"""A silicone segment that its carried weight shortens past zero is reported outside the model."""
import numpy as np

from softctl.models.chain import Chain, ChainParams, Segment
from softctl.models.multidof import ModuleParams


def test_a_crushed_silicone_channel_is_outside_the_limits():
    chain = Chain(ChainParams(segments=(Segment("module", ModuleParams(n_channels=3)),), orientation="upright"))
    light, heavy = chain.evaluate(np.zeros((2, 3)), payload=0.5), chain.evaluate(np.zeros(3), payload=100.0)
    # 100 kg on a 150 mm Ecoflex module standing upright: its straight channels pass zero length
    lengths = np.asarray(heavy.segment(0)["channel_lengths"])
    assert np.all(lengths < 0) and heavy.tip[2] < 0
    assert not heavy.within_limits
    j = int(np.argmin(lengths))
    assert heavy.violations == [[f"segment 1: channel ch{j + 1} length {lengths[j]:.4g} m <= 0 "
                                 "(crushed by the weight it carries)"]]
    assert np.all(np.asarray(light.segment(0)["channel_lengths"]) > 0)
    assert list(light.within_limits) == [True, True] and light.violations == [[], []]


def test_a_crushed_silicone_segment_in_a_hanging_chain_is_named_by_its_number():
    """Hanging, the base module carries the weight in tension; the upright one is crushed. Only
    the crushed segment is named."""
    segs = (Segment("extensa"), Segment("module", ModuleParams(n_channels=4)))
    upright = Chain(ChainParams(segments=segs, orientation="upright")).evaluate(np.zeros(10), payload=100.0)
    hanging = Chain(ChainParams(segments=segs, orientation="hanging")).evaluate(np.zeros(10), payload=100.0)
    assert np.all(np.asarray(upright.segment(1)["channel_lengths"]) < 0)
    assert any(v.startswith("segment 2: channel ch") and v.endswith("<= 0 (crushed by the weight it carries)")
               for v in upright.violations[0])
    assert np.all(np.asarray(hanging.segment(1)["channel_lengths"]) > 0)
    assert not any(v.startswith("segment 2:") for v in hanging.violations[0])
