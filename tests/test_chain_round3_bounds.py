"""Upper bounds of a chain's gravity and masses (GRAVITY_MAX, MASS_MAX of softctl.models.chain.params).

The limits are the numbers the docstring decides (five times 9.81 m/s^2, 50 kg); each test
gives a value beyond them the way a user would (code, a chain file, ``--param`` strings) and
checks the error names the key, the value and the limit, and that the limit itself and the
values below it are still accepted.
"""
import pytest

from softctl.errors import FileFormatError, GeometryError
from softctl.models.chain import Chain, ChainParams, Rigid, Segment, load_chain
from softctl.models.extensa import BellowsArmParams
from softctl.models.foldable import FoldableParams
from softctl.models.multidof import ModuleParams

#: the limits as the docstring states them
GRAVITY_LIMIT = 49.05
MASS_LIMIT = 50.0


def test_the_limits_are_the_documented_numbers():
    from softctl.models.chain.params import GRAVITY_MAX, MASS_MAX

    assert GRAVITY_MAX == pytest.approx(GRAVITY_LIMIT, abs=1e-12)
    assert MASS_MAX == MASS_LIMIT


@pytest.mark.parametrize("make, key, value", [
    (lambda: ChainParams(gravity=1e6), "gravity", "1000000.0"),
    (lambda: ChainParams(gravity=981.0), "gravity", "981.0"),
    (lambda: Segment("extensa", mass=1e4), "segment mass", "10000.0"),
    (lambda: Segment("extensa", BellowsArmParams(arm_mass=1e4)), "arm_mass", "10000.0"),
    (lambda: Segment("extensa", BellowsArmParams(arm_mass=1e4), mass=0.8), "arm_mass", "10000.0"),
    (lambda: Rigid((0.0, 0.0, 0.02), mass=1e4), "rigid mass", "10000.0"),
    (lambda: Segment("foldable", FoldableParams(plate_areal_density=1e4)), "plate_areal_density", "10000.0"),
    (lambda: Segment("module", ModuleParams(linear_density=1e4)), "linear_density", "10000.0"),
])
def test_code_beyond_a_limit_is_refused_naming_key_value_and_limit(make, key, value):
    with pytest.raises(GeometryError) as ei:
        make()
    msg = str(ei.value)
    limit = f"{GRAVITY_LIMIT:g}" if key == "gravity" else f"{MASS_LIMIT:g} kg"
    assert f"{key} = {value}" in msg and "above the limit" in msg and limit in msg, msg


def test_values_at_and_below_the_limits_are_accepted_and_evaluate():
    seg = Segment("extensa", mass=MASS_LIMIT, rigid=Rigid((0.0, 0.0, 0.02), mass=MASS_LIMIT))
    ChainParams(segments=(seg,), gravity=GRAVITY_LIMIT)
    moon = Chain(ChainParams(segments=(Segment("extensa"), Segment("extensa")), gravity=1.6))
    assert moon.evaluate([0.0] * 12).tip.shape == (3,)


def test_with_strings_beyond_a_limit_names_the_assignment():
    p = ChainParams(segments=(Segment("extensa"), Segment("extensa", rigid=Rigid((0.0, 0.0, 0.02)))))
    for item, key in (("s2.arm_mass=1e4", "arm_mass = 10000.0"), ("s1.mass=60", "segment mass = 60.0"),
                      ("s2.rigid.mass=1e4", "rigid mass = 10000.0"), ("gravity=1e6", "gravity = 1000000.0")):
        with pytest.raises(GeometryError) as ei:
            p.with_strings([item])
        msg = str(ei.value)
        assert key in msg and "above the limit" in msg, msg
        if item.startswith("s"):
            assert msg.startswith(item + ":"), msg
    assert p.with_strings(["s1.mass=50", "gravity=49"]).gravity == 49.0


SEG = '[[segment]]\nmodel = "{model}"\n'


@pytest.mark.parametrize("text, key", [
    ('[base]\ngravity = 1e6\n' + SEG.format(model="extensa"), "base.gravity = 1000000.0 m/s^2"),
    (SEG.format(model="extensa") + "mass = 1e4\n", "segment 1: mass = 10000.0 kg"),
    (SEG.format(model="extensa") + "[segment.params]\narm_mass = 1e4\n", "segment 1: params.arm_mass = 10000.0 kg"),
    (SEG.format(model="extensa") + SEG.format(model="extensa") + "[segment.rigid]\nmass = 1e4\n",
     "segment 2: rigid.mass = 10000.0 kg"),
    (SEG.format(model="module") + "[segment.params]\nlinear_density = 1e4\n",
     "segment 1: params.linear_density = 10000.0"),
    (SEG.format(model="foldable") + "[segment.params]\nbellows_areal_density = 1e4\n",
     "params.bellows_areal_density = 10000.0"),
])
def test_chain_file_beyond_a_limit_is_a_file_format_error(tmp_path, text, key):
    path = tmp_path / "arm.toml"
    path.write_text(text)
    with pytest.raises(FileFormatError) as ei:
        load_chain(path)
    msg = str(ei.value)
    limit = f"{GRAVITY_LIMIT:g} m/s^2" if "gravity" in key else f"{MASS_LIMIT:g} kg"
    assert msg.startswith(f"{path}: ") and key in msg and f"above the limit {limit}" in msg, msg


def test_chain_file_at_the_limits_loads(tmp_path):
    path = tmp_path / "arm.toml"
    path.write_text(f'[base]\ngravity = {GRAVITY_LIMIT}\n' + SEG.format(model="extensa")
                    + f"mass = {MASS_LIMIT}\n[segment.rigid]\nmass = {MASS_LIMIT}\n")
    p = load_chain(path)
    assert p.gravity == GRAVITY_LIMIT and p.segments[0].mass == MASS_LIMIT
