"""Parameter files, CSV reading, units, and keyword hygiene across the models."""
import numpy as np
import pytest

from softctl.errors import FileFormatError, ParameterError, UnknownNameError
from softctl.io import read_numeric_csv
from softctl.models import get_model, model_names
from softctl.models.extensa import BellowsArmParams
from softctl.params import load_params, save_params
from softctl.units import from_pa, to_pa


def test_params_round_trip(tmp_path):
    p = BellowsArmParams().replace(area=3.1e-3, n_bellows=8)
    f = tmp_path / "p.toml"
    save_params(f, p, "extensa", comment="calibrated on bench 2")
    assert load_params(f, BellowsArmParams(), "extensa") == p


@pytest.mark.parametrize("text, message", [
    ('[params]\nradiuss = 0.1\n', "unknown parameter [params].radiuss"),
    ('[params]\nn_bellows = 6.5\n', "[params].n_bellows = 6.5 must be an integer"),
    ('[params]\nradius = "big"\n', "[params].radius = 'big' must be a number"),
    ('[params]\nn_bellows = 2\n', "n_bellows = 2 is below 3"),
    ('radius = 0.1\n', "missing [params] table"),
    ('model = "foldable"\n[params]\nradius = 0.1\n', "parameters are for model 'foldable', not 'extensa'"),
    ('[params\nradius = 0.1\n', "invalid TOML"),
])
def test_bad_parameter_files(tmp_path, text, message):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(FileFormatError) as e:
        load_params(f, BellowsArmParams(), "extensa")
    assert message in str(e.value) and str(f) in str(e.value)


def test_csv_required_columns_and_errors(tmp_path):
    f = tmp_path / "t.csv"
    f.write_text("t,x,y,z\n0,0,0,0.3\n0.1,0.01,0,0.3\n")
    data, header = read_numeric_csv(f, required=["t", "z"])
    assert header == ["t", "z"] and data.tolist() == [[0, 0.3], [0.1, 0.3]]
    with pytest.raises(FileFormatError, match="line 1: missing column 'alpha'"):
        read_numeric_csv(f, required=["t", "alpha"])
    f.write_text("t,x\n0,1\n0.1\n")
    with pytest.raises(FileFormatError, match="line 3: 1 values, expected 2"):
        read_numeric_csv(f)
    f.write_text("1,2\n3,inf\n")
    with pytest.raises(FileFormatError, match="line 2, column 2: 'inf' is not finite"):
        read_numeric_csv(f)


def test_units():
    assert to_pa(1, "bar") == 1e5 and to_pa(250, "mbar") == 2.5e4 and from_pa(1e6, "MPa") == 1
    with pytest.raises(UnknownNameError, match="psi"):
        to_pa(1, "psi")


@pytest.mark.parametrize("name", model_names() + ["module"])
def test_misspelt_keywords_are_not_silently_ignored(name):
    """python-control style meta-test: a typo in an option must raise, never be dropped."""
    m = get_model(name)
    p = np.zeros(m.n_inputs)
    with pytest.raises((TypeError, ParameterError), match="payload_modle"):
        m.raw(p, payload_modle="exact")
    with pytest.raises((TypeError, ParameterError), match="payload_modle"):
        m.casadi_function(["tip"], payload_modle="exact")
    with pytest.raises(ParameterError):
        m.casadi_function(["tip"], symbolic=["no_such_parameter"])
