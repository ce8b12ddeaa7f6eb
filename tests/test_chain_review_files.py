"""Chain files as a lab writes them: rotations to a few decimals, the segments' own masses, missing keys."""
import math

import numpy as np
import pytest

from softctl.errors import FileFormatError, GeometryError
from softctl.models.chain import Chain, ChainParams, Segment, load_chain
from softctl.models.extensa import BellowsArmParams

from _cli import run


def write(tmp_path, text, name="arm.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


TILTED = """\
[base]
orientation = [[0.707, 0.0, 0.707], [0.0, 1.0, 0.0], [-0.707, 0.0, 0.707]]
[[segment]]
model = "extensa"
[[segment]]
model = "module"
"""


def test_a_rotation_written_to_three_decimals_is_the_rotation_it_rounds(tmp_path):
    """cos 45 deg written as 0.707 (|Q Q^T - I| = 3e-4): the base tilted 45 deg about y, exactly."""
    c = math.cos(math.pi / 4)
    exact = np.array([[c, 0.0, c], [0.0, 1.0, 0.0], [-c, 0.0, c]])
    params = load_chain(write(tmp_path, TILTED))
    assert np.max(np.abs(params.rotation - exact)) < 1e-12
    assert np.max(np.abs(np.asarray(params.orientation) - exact)) < 1e-12
    same = Chain(ChainParams(segments=params.segments, orientation=exact.tolist()))
    pressures = np.zeros(Chain(params).n_inputs)
    assert np.max(np.abs(Chain(params).evaluate(pressures).tip_world - same.evaluate(pressures).tip_world)) < 1e-12
    # a matrix orthonormal to rounding is kept bit for bit
    t = 0.3
    given = [[math.cos(t), 0.0, math.sin(t)], [0.0, 1.0, 0.0], [-math.sin(t), 0.0, math.cos(t)]]
    assert ChainParams(orientation=given).orientation == tuple(tuple(row) for row in given)


def test_a_matrix_that_is_no_rotation_names_the_tolerance(tmp_path, capsys):
    path = write(tmp_path, TILTED.replace("0.707], [0.0, 1.0, 0.0], [-0.707, 0.0, 0.707]]",
                                          "0.707], [0.0, 1.0, 0.0], [-0.707, 0.0, 0.72]]"))
    with pytest.raises(FileFormatError) as e:
        load_chain(path)
    msg = str(e.value)
    # |Q Q^T - I|: row 3 times itself is 0.707^2 + 0.72^2 - 1
    assert path in msg and f"{0.707 ** 2 + 0.72 ** 2 - 1:.3g}" in msg and "to 0.001" in msg
    code, out, err = run(capsys, "pose", "chain", "--chain", path, "--pressures", "0")
    assert code == 2 and out == "" and err.startswith("softctl: error: ") and len(err.splitlines()) == 1


@pytest.mark.parametrize("value", ["-0.3", "nan"])
def test_an_extensa_segment_with_a_negative_or_nan_arm_mass_is_refused(tmp_path, capsys, value):
    path = write(tmp_path, f'[[segment]]\nmodel = "extensa"\n[[segment]]\nmodel = "extensa"\n'
                           f'[segment.params]\narm_mass = {value}\n')
    with pytest.raises(FileFormatError) as e:
        load_chain(path)
    msg = str(e.value)
    assert path in msg and f"segment 2: arm_mass = {float(value)!r}" in msg
    code, out, err = run(capsys, "pose", "chain", "--chain", path, "--pressures", ",".join(["0"] * 12))
    assert code == 2 and out == "" and err.startswith("softctl: error: ") and len(err.splitlines()) == 1
    assert "arm_mass" in err


def test_a_negative_arm_mass_from_python_or_the_command_line_is_refused(tmp_path, capsys):
    with pytest.raises(GeometryError, match=r"arm_mass = -0\.5 kg must be >= 0"):
        ChainParams(segments=(Segment("extensa", BellowsArmParams(arm_mass=-0.5)),))
    path = write(tmp_path, '[base]\norientation = "hanging"\n[[segment]]\nmodel = "extensa"\n')
    code, out, err = run(capsys, "pose", "chain", "--chain", path, "--pressures", ",".join(["0"] * 6),
                         "--param", "s1.arm_mass=-0.5")
    assert code == 2 and out == "" and len(err.splitlines()) == 1 and "arm_mass = -0.5" in err


def test_a_segment_without_a_model_says_the_key_is_missing(tmp_path):
    path = write(tmp_path, '[[segment]]\nmodel = "extensa"\n[[segment]]\nmass = 0.3\n')
    with pytest.raises(FileFormatError) as e:
        load_chain(path)
    msg = str(e.value)
    assert path in msg and "segment 2: model" in msg and "missing" in msg and "extensa, foldable, module" in msg


def test_an_extensa_arm_mass_that_is_negative_or_not_finite_is_refused_by_the_model_itself():
    """The single ExtenSA's parameters refuse it too (a design study or a chain built from them
    would carry it as weight)."""
    from softctl.errors import GeometryError
    from softctl.models.extensa import BellowsArmParams

    for bad in (-0.3, float("nan"), float("inf")):
        with pytest.raises(GeometryError, match=r"arm_mass = "):
            BellowsArmParams(arm_mass=bad)
    assert BellowsArmParams(arm_mass=0.0).arm_mass == 0.0
