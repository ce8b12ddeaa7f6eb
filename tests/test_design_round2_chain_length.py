"""A chain design's module count is capped (design.chain.MAX_SEGMENTS, its docstring gives the
measured cost per segment): a larger count is refused up front, one line, exit 2, naming the
value and the limit, before any NLP is built."""
import pytest

from _cli import run
from design.chain import MAX_SEGMENTS
from design.metrics import problem_class
from design.study import parse_study
from softctl.errors import FileFormatError, LimitError


def _study(values):
    return {"study": {"name": "long", "model": "chain"},
            "variables": {"n_segments": {"values": values}, "arm_length": {"min": 0.1, "max": 0.44, "grid": 2},
                          "radius": 0.08},
            "objectives": {"reach": "max"}}


def test_a_count_above_the_cap_is_refused_and_the_cap_itself_is_accepted():
    assert 3 <= MAX_SEGMENTS < 12            # the paper's three modules fit; review's 12 took 20 s
    study = parse_study(_study([1, MAX_SEGMENTS]), "long.toml")
    assert study.variables["n_segments"].values == (1, MAX_SEGMENTS)
    with pytest.raises(FileFormatError) as ei:
        parse_study(_study([3, MAX_SEGMENTS + 1]), "long.toml")
    msg = str(ei.value)
    assert msg.startswith(f"long.toml: [variables]: n_segments = {MAX_SEGMENTS + 1} is above the limit "
                          f"{MAX_SEGMENTS} of a chain design")
    assert "per segment" in msg
    cls = problem_class("chain")
    with pytest.raises(LimitError, match=rf"n_segments = 1000 is above the limit {MAX_SEGMENTS}"):
        cls(cls.default_params()).arm_params({"n_segments": 1000})


def test_the_cli_refuses_a_long_chain_at_once_in_one_line(tmp_path, capsys):
    f = tmp_path / "long.toml"
    f.write_text('[study]\nname = "long"\nmodel = "chain"\n[variables]\n'
                 f'n_segments = {MAX_SEGMENTS + 1}\n'
                 'arm_length = { min = 0.1, max = 0.44, grid = 2 }\nradius = 0.08\n[objectives]\nreach = "max"\n')
    code, out, err = run(capsys, "design", "run", str(f))
    lines = err.strip().splitlines()
    assert code == 2 and out == "" and len(lines) == 1 and "Traceback" not in err
    assert lines[0].startswith(f"softctl: error: {f}: [variables]: n_segments = {MAX_SEGMENTS + 1} is above "
                               f"the limit {MAX_SEGMENTS}")
