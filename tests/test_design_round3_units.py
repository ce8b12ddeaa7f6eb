"""A bound written with a unit but not finite ("1e400 m" overflows, "nan cm") is refused as
not finite, naming the key and the text, in one line with exit 2; the hint to write a unit is
kept for a bare number in a string."""
import pytest

from _cli import run

HEAD = ('[study]\nname = "u"\nmodel = "foldable"\n[variables]\nn_slices = 8\n'
        'radius = {{ min = "3 cm", max = {max} }}\n[objectives]\nlateral_reach = "max"\n')


@pytest.mark.parametrize("text", ['"1e400 m"', '"nan cm"', '"-inf m"', '"inf mm"'])
def test_a_non_finite_bound_with_a_unit_is_called_not_finite(tmp_path, capsys, text):
    f = tmp_path / "u.toml"
    f.write_text(HEAD.format(max=text))
    code, out, err = run(capsys, "design", "run", str(f))
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1
    assert lines[0] == f"softctl: error: {f}: [variables].radius.max = '{text[1:-1]}' must be a finite number"


def test_a_number_without_a_unit_in_a_string_still_gets_the_unit_hint(tmp_path, capsys):
    f = tmp_path / "u.toml"
    f.write_text(HEAD.format(max='"6"'))
    code, out, err = run(capsys, "design", "run", str(f))
    assert code == 2 and "write a number and a unit" in err
