"""Chain files and the commands that take them (pose, workspace, models)."""
import json
import math

import numpy as np
import pytest

from softctl.cli.main import main
from softctl.errors import FileFormatError
from softctl.models.chain import Chain, ChainParams, Rigid, Segment, load_chain
from softctl.models.extensa import BellowsArmParams
from softctl.models.foldable import FoldableParams

ARM = """\
payload = 0.5
[base]
orientation = "horizontal"
gravity = 9.81

[[segment]]
model = "extensa"
[segment.rigid]
length = 0.02
twist_deg = 30
mass = 0.05

[[segment]]
model = "extensa"
mass = 0.6
[segment.params]
radius = 0.09
n_bellows = 4
"""


def run(capsys, *args):
    with pytest.raises(SystemExit) as e:
        main(list(args))
    out, err = capsys.readouterr()
    return e.value.code, out, err


def write(tmp_path, text, name="arm.toml"):
    f = tmp_path / name
    f.write_text(text)
    return str(f)


def test_a_chain_file_gives_the_chain_it_describes(tmp_path):
    p = load_chain(write(tmp_path, ARM))
    expected = ChainParams(segments=(Segment("extensa", rigid=Rigid((0.0, 0.0, 0.02), math.radians(30), 0.05)),
                                     Segment("extensa", BellowsArmParams(radius=0.09, n_bellows=4), 0.6)),
                           orientation="horizontal", gravity=9.81, payload=0.5)
    assert p == expected
    defaults = load_chain(write(tmp_path, '[[segment]]\nmodel = "foldable"\n[segment.params]\nn_slices = 8\n'))
    assert defaults == ChainParams(segments=(Segment("foldable", FoldableParams(n_slices=8)),))
    assert defaults.orientation == "upright" and defaults.gravity == 9.81 and defaults.payload == 0.0
    rot = load_chain(write(tmp_path, '[base]\norientation = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]\n'
                                     '[[segment]]\nmodel = "module"\n'))
    assert np.array_equal(rot.rotation, [[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    tr = load_chain(write(tmp_path, '[[segment]]\nmodel = "module"\n[segment.rigid]\ntranslation = [0.01, 0, 0.02]\n'))
    assert tr.segments[0].rigid == Rigid((0.01, 0.0, 0.02))


@pytest.mark.parametrize("text,message", [
    ("", "no segments"),
    ('[[segment]]\nmodel = "extensia"\n', "segment 1: model = 'extensia'; allowed: extensa, foldable, module"),
    ('[[segment]]\nmodel = "extensa"\n[[segment]]\n', "segment 2: model = None"),
    ('[[segment]]\nmodel = "extensa"\nmas = 1\n', "unknown key segment 1: mas"),
    ('[[segment]]\nmodel = "extensa"\n[segment.params]\nradiuss = 0.1\n', "segment 1: unknown parameter params.radiuss"),
    ('[[segment]]\nmodel = "extensa"\n[segment.params]\nn_bellows = 6.5\n', "params.n_bellows = 6.5 must be an integer"),
    ('[[segment]]\nmodel = "extensa"\n[segment.params]\nradius = -1\n', "radius = -1.0 m must be > 0"),
    ('[[segment]]\nmodel = "extensa"\n[segment.params]\ngravity = 1.6\n', "segment 1: params.gravity"),
    ('[[segment]]\nmodel = "module"\nmass = -1\n', "segment 1: mass = -1 must be >= 0"),
    ('[[segment]]\nmodel = "module"\n[segment.rigid]\nlength = 0.1\ntranslation = [0, 0, 1]\n',
     "segment 1: rigid: give length or translation, not both"),
    ('[[segment]]\nmodel = "module"\n[segment.rigid]\ntranslation = [0, 1]\n', "rigid.translation = [0, 1] must be"),
    ('[[segment]]\nmodel = "module"\n[segment.rigid]\ntwist = 1\n', "unknown key segment 1: rigid.twist"),
    ('[base]\norientation = "sideways"\n[[segment]]\nmodel = "module"\n', "base.orientation = 'sideways'"),
    ('[base]\norientation = [[1, 0, 0], [0, 1, 0], [0, 0, 2]]\n[[segment]]\nmodel = "module"\n',
     "base.orientation is not a rotation"),
    ('[base]\ngravity = -9.81\n[[segment]]\nmodel = "module"\n', "base.gravity = -9.81 must be >= 0"),
    ('[base]\ngravit = 0\n[[segment]]\nmodel = "module"\n', "unknown key base.gravit"),
    ('payload = "heavy"\n[[segment]]\nmodel = "module"\n', "payload = 'heavy' must be a finite number"),
    ('model = "chain"\n[[segment]]\nmodel = "module"\n', "unknown key model"),
    ('[[segment]\n', "invalid TOML"),
])
def test_bad_chain_files_name_the_key(tmp_path, capsys, text, message):
    path = write(tmp_path, text)
    with pytest.raises(FileFormatError) as e:
        load_chain(path)
    assert message in str(e.value) and path in str(e.value)
    code, out, err = run(capsys, "pose", "chain", "--chain", path, "--pressures", "0")
    assert code == 2 and out == "" and err.startswith("softctl: error: ") and len(err.splitlines()) == 1


def test_pose_chain_json_has_the_single_model_fields_and_every_segment(tmp_path, capsys):
    path = write(tmp_path, ARM)
    p_kpa = [100, 0, 0, 0, 0, 0, 0, 50, 0, 0]
    code, out, _ = run(capsys, "pose", "chain", "--chain", path, "--pressures", ",".join(map(str, p_kpa)),
                       "--unit", "kPa", "--json")
    assert code == 0
    rec = json.loads(out)
    pose = Chain(load_chain(path)).evaluate(np.array(p_kpa) * 1e3)         # payload 0.5 from the file
    assert rec["tip"] == pytest.approx(list(pose.tip), abs=1e-15)
    assert rec["tip_world"] == pytest.approx(list(pose.tip_world), abs=1e-15)
    assert rec["payload"] == 0.5 and rec["within_limits"] is True
    assert [s["segment"] for s in rec["segments"]] == [1, 2]
    s2 = rec["segments"][1]
    assert set(s2) == {"segment", "model", "tip", "load", "alpha", "beta", "length", "within_limits"}
    assert s2["length"] == pytest.approx(float(pose.segment(1)["length"]), rel=1e-15)
    assert s2["load"]["force"] == pytest.approx(float(pose.loads[1, 0]), rel=1e-15)
    assert s2["tip"] == pytest.approx(rec["tip"], abs=1e-15)              # no rigid section after it
    code, out, _ = run(capsys, "pose", "chain", "--chain", path, "--pressures", ",".join(map(str, p_kpa)),
                       "--unit", "kPa", "--json", "--payload", "0")
    assert json.loads(out)["payload"] == 0.0 and json.loads(out)["tip"] != rec["tip"]
    code, out, _ = run(capsys, "pose", "chain", "--chain", path, "--pressures", ",".join(map(str, p_kpa)),
                       "--unit", "kPa")
    assert code == 0 and "segment 2 (extensa): alpha=" in out and out.count("\n") == 3


def test_one_segment_chain_pose_is_the_single_model_pose(tmp_path, capsys):
    path = write(tmp_path, '[base]\ngravity = 0\n[[segment]]\nmodel = "extensa"\n')
    code, out, _ = run(capsys, "pose", "chain", "--chain", path, "--pressures", "100,0,0,0,0,50", "--unit", "kPa",
                       "--json")
    _, single, _ = run(capsys, "pose", "extensa", "--pressures", "100,0,0,0,0,50", "--unit", "kPa", "--json")
    seg, ref = json.loads(out)["segments"][0], json.loads(single)
    # a chain names broken limits once, at the top ("segment 1: ..."), the single model in its record
    assert ref.pop("violations") == [] and json.loads(out)["violations"] == []
    assert {k: seg[k] for k in ref} == ref


def test_chain_param_overrides_and_option_errors(tmp_path, capsys):
    path = write(tmp_path, ARM)
    p = ",".join(["0"] * 10)
    code, out, _ = run(capsys, "pose", "chain", "--chain", path, "--pressures", p, "--json",
                       "--param", "s2.radius=0.1", "--param", "gravity=0")
    assert code == 0
    ref = Chain(ChainParams(segments=(Segment("extensa", rigid=Rigid((0, 0, 0.02), math.radians(30), 0.05)),
                                      Segment("extensa", BellowsArmParams(radius=0.1, n_bellows=4), 0.6)),
                            orientation="horizontal", gravity=0.0, payload=0.5)).evaluate(np.zeros(10))
    assert json.loads(out)["tip"] == pytest.approx(list(ref.tip), abs=1e-15)
    for args, msg in ((["--param", "s3.radius=1"], "unknown chain parameter 's3.radius'"),
                      (["--params", path], "--params is for single models"),
                      ([], None)):
        code, out, err = run(capsys, "pose", "chain", "--chain", path, "--pressures", p, *args)
        assert (code == 0) if msg is None else (code == 2 and msg in err)
    code, _, err = run(capsys, "pose", "chain", "--pressures", "0")
    assert code == 2 and "needs --chain FILE.toml" in err
    code, _, err = run(capsys, "pose", "extensa", "--chain", path, "--pressures", "0,0,0,0,0,0")
    assert code == 2 and "--chain is for the model name 'chain'" in err
    code, _, err = run(capsys, "pose", "chain", "--chain", path, "--pressures", "0,0,0")
    assert code == 2 and "s1.P1, s1.P2" in err
    code, _, err = run(capsys, "pose", "chain", "--chain", path, "--pressures", p, "--payload-model", "approx")
    assert code == 2 and "payload_model = 'approx'" in err


def test_workspace_chain_reports_base_and_gravity(tmp_path, capsys):
    path = write(tmp_path, ARM)
    code, out, _ = run(capsys, "workspace", "chain", "--chain", path, "--samples", "200", "--json")
    assert code == 0
    s = json.loads(out)
    # --samples 200 gives 200 samples: the 2^10 corners of the pressure box are more than half of them
    ws = Chain.from_file(path).sample_workspace(200, seed=0, include_corners=False)
    assert s["bbox"]["min"] == pytest.approx(list(ws.bbox_min), abs=1e-15)
    assert s["base"] == {"orientation": "horizontal", "gravity": 9.81, "payload": 0.5}
    assert s["no_equilibrium"] == 0 and s["samples"] == 200 and s["corner_samples"] == 0
    code, out, _ = run(capsys, "workspace", "chain", "--chain", path, "--samples", "50")
    assert code == 0 and "base horizontal, gravity 9.81 m/s^2, payload 0.5 kg" in out


def test_models_documents_the_chain_file(capsys):
    code, out, _ = run(capsys, "models", "--json")
    rec = next(json.loads(line) for line in out.splitlines() if json.loads(line)["model"] == "chain")
    assert rec["segment_models"] == ["extensa", "foldable", "module"]
    text = "\n".join(rec["file_format"])
    for key in ("[[segment]]", "[segment.params]", "[segment.rigid]", "[base]", "orientation", "gravity", "payload",
                "twist_deg", "translation"):
        assert key in text
    code, out, _ = run(capsys, "models")
    assert code == 0 and "chain: " in out and "softctl pose chain --chain arm.toml" in out
    # the format printed there is a valid chain file
    import tomllib

    data = tomllib.loads(text)
    assert data["segment"][0]["model"] == "extensa"


def test_the_documented_format_loads(tmp_path):
    from softctl.models.chain import FILE_FORMAT

    p = load_chain(write(tmp_path, FILE_FORMAT))
    assert p.orientation == "hanging" and p.payload == 0.5 and p.segments[0].mass == 0.8
    assert p.segments[0].params == BellowsArmParams(radius=0.11)
    assert Chain(p).evaluate(np.zeros(6)).tip[2] > 0


def test_example_chain_files(rng):
    from pathlib import Path

    from softctl.models.multidof import Manipulator

    root = Path(__file__).resolve().parents[1] / "examples" / "chains"
    man = Manipulator()
    lo, hi = man.pressure_limits()
    P = lo + (hi - lo) * rng.random((50, man.n_inputs))
    chain = Chain.from_file(root / "manipulator_001.toml")
    r, ref = chain.raw(P[:, :7]), man.raw(P)
    assert np.array_equal(r["tip"], ref["tip"]) and np.array_equal(r["joints"], ref["joints"])
    two = Chain.from_file(root / "extensa_two_horizontal.toml")
    assert two.n_inputs == 12 and two.params.payload == 0.5 and two.params.orientation == "horizontal"
    sag = two.evaluate(np.zeros(12)).tip_world
    assert -0.05 < sag[2] < -0.04                 # the straight arm sags by 43 mm under 2.1 kg
    three = Chain.from_file(root / "foldable_three.toml")
    assert three.n_inputs == 9 and three.params.gravity == 0.0
    assert three.evaluate(np.zeros(9)).tip[2] == pytest.approx(3 * 0.762, abs=1e-12)     # 3 x (N T + L_full)
