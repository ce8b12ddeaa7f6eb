"""A ``--param`` a chain refuses names the chain file it applies to and the key (one line, exit 2)."""
from pathlib import Path

import pytest

from _cli import run

ROOT = Path(__file__).resolve().parents[1]
TWO = str(ROOT / "examples" / "chains" / "extensa_two_horizontal.toml")
ZEROS = ",".join(["0"] * 12)


@pytest.mark.parametrize("item, needles", [
    ("s1.arm_mass=-1", ["s1.arm_mass=-1", "arm_mass = -1.0 kg must be >= 0"]),
    ("s2.arm_mass=1e4", ["s2.arm_mass=1e4", "above the limit 50 kg"]),
    ("s1.mass=abc", ["s1.mass", "'abc' is not a valid float"]),
    ("s1.area=-1", ["s1.area=-1", "area = -1.0 m^2 must be > 0"]),
    ("s1.rigid.mass=1e4", ["s1.rigid.mass=1e4", "above the limit 50 kg"]),
    ("s2.rigid.mass=0.1", ["s2.rigid.mass", "segment 2 has no rigid section"]),
    ("s3.area=1", ["'s3.area'", "i = 1..2"]),
    ("gravity=1e6", ["gravity = 1000000.0", "above the limit 49.05"]),
])
@pytest.mark.parametrize("command", [["pose", "chain", "--pressures", ZEROS],
                                     ["track", "chain", "--duration", "0.1"]])
def test_bad_chain_param_names_the_chain_file_and_the_key(capsys, command, item, needles):
    code, out, err = run(capsys, *command, "--chain", TWO, "--param", item)
    lines = err.strip().splitlines()
    assert code == 2, (out, err)
    assert len(lines) == 1 and lines[0].startswith("softctl: error: "), err
    assert f"chain file {TWO}" in lines[0], lines[0]
    assert all(n in lines[0] for n in needles), lines[0]
    assert "Traceback" not in err and out == ""


def test_good_chain_param_is_applied(capsys):
    code, out, err = run(capsys, "pose", "chain", "--chain", TWO, "--param", "s2.arm_mass=0.4",
                         "--pressures", ZEROS, "--json")
    assert code == 0 and "error" not in err, err
    code2, out2, _ = run(capsys, "pose", "chain", "--chain", TWO, "--pressures", ZEROS, "--json")
    assert code2 == 0 and out != out2           # a lighter tip module sags less: another pose
