"""The mutation check itself (.ci/mutants.py): a stale pattern is an error naming the mutant."""
import importlib.util
import sys
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / ".ci" / "mutants.py"
_spec = importlib.util.spec_from_file_location("softctl_mutants", _PATH)
mutants = importlib.util.module_from_spec(_spec)
sys.modules["softctl_mutants"] = mutants          # dataclasses look their module up there
_spec.loader.exec_module(mutants)


def test_a_pattern_must_match_exactly_once_and_the_error_names_the_mutant():
    mu = mutants.Mutant("Z1", "softctl/x.py", "a sign", "tests/t.py::t", ("tests/t.py",), (("a - b", "a + b"),))
    assert mutants.mutate("y = a - b\n", mu) == "y = a + b\n"
    for text, count in (("y = a + b\n", 0), ("y = a - b\nz = a - b\n", 2)):
        with pytest.raises(mutants.StalePattern) as e:
            mutants.mutate(text, mu)
        msg = str(e.value)
        assert "mutant Z1 (a sign) no longer applies" in msg and f"occurs {count} times in softctl/x.py" in msg


def test_the_list_is_curated_enough():
    """At least 25 mutants over the physics, the estimator and the safety layer, unique keys,
    each with a kill test inside its own test files."""
    keys = [m.key for m in mutants.MUTANTS]
    assert len(keys) >= 25 and len(set(keys)) == len(keys)
    areas = {m.path.split("/")[1] for m in mutants.MUTANTS}
    assert {"models", "estimation", "hardware"} <= areas
    for m in mutants.MUTANTS:
        assert m.kill.split("::")[0] in m.tests, m.key
        assert (_PATH.parents[1] / m.path).exists(), m.key


def test_every_pattern_applies_to_the_tree_as_it_is():
    """A refactor that moves a mutated line fails here, in the suite, naming the mutant (not only
    in ``make mutants`` after it)."""
    for m in mutants.MUTANTS:
        mutated = mutants.mutate((_PATH.parents[1] / m.path).read_text(), m)
        assert mutated != (_PATH.parents[1] / m.path).read_text(), m.key
