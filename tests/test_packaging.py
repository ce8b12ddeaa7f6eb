"""Packaging metadata: pyproject.toml read with tomllib and checked with ``packaging`` (the PyPA
library pip itself uses), the installed distribution's metadata as setuptools wrote it, and the
constraints file of ``make test-lowest`` (.ci/lowest_constraints.py) against an independent
reading of the same requirements."""
import importlib.metadata
import importlib.util
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.licenses import canonicalize_license_expression
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PROJECT = PYPROJECT["project"]
EXTRAS = PROJECT["optional-dependencies"]
# extras the `test` extra leaves out on purpose: spidev needs the SPI bus of a Raspberry Pi (the tests use
# an emulated peer), do-mpc is only the MPC benchmark's peer
NOT_TESTED = {"pneudrive", "bench"}

_spec = importlib.util.spec_from_file_location("softctl_lowest", ROOT / ".ci" / "lowest_constraints.py")
lowest_constraints = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(lowest_constraints)


def _own(req: Requirement) -> bool:
    return canonicalize_name(req.name) == canonicalize_name(PROJECT["name"])


def _all_requirements() -> list[Requirement]:
    reqs = [Requirement(r) for r in PROJECT["dependencies"]]
    reqs += [Requirement(r) for extra in EXTRAS.values() for r in extra]
    return [r for r in reqs if not _own(r)]


def _closure(extras: list[str]) -> set[str]:
    """The extras named, and those they name through ``softctl[...]``."""
    out, todo = set(), list(extras)
    while todo:
        extra = todo.pop()
        if extra not in out:
            out.add(extra)
            todo += [x for r in map(Requirement, EXTRAS[extra]) if _own(r) for x in r.extras]
    return out


def test_license_is_an_spdx_expression_matching_the_license_file():
    license = PROJECT["license"]
    assert isinstance(license, str), "the PEP 639 string form, not the deprecated table"
    assert canonicalize_license_expression(license) == license == "MIT"
    files = PROJECT["license-files"]
    assert "LICENSE" in files
    for pattern in files:
        assert sorted(ROOT.glob(pattern)), f"license-files entry {pattern!r} matches no file"
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "Permission is hereby granted, free of charge" in text
    assert not any(c.startswith("License ::") for c in PROJECT["classifiers"]), \
        "PEP 639: no license classifiers beside a license expression"


def test_installed_metadata_carries_the_expression_and_the_files():
    """The metadata setuptools wrote when softctl was installed (``make test`` re-installs when
    pyproject.toml changes)."""
    meta = importlib.metadata.metadata("softctl")
    assert Version(meta["Metadata-Version"]) >= Version("2.4")
    assert meta["License-Expression"] == PROJECT["license"]
    assert meta.get("License") is None
    assert sorted(meta.get_all("License-File")) == sorted(PROJECT["license-files"])
    assert set(meta.get_all("Classifier")) == set(PROJECT["classifiers"])
    assert set(meta.get_all("Provides-Extra")) == set(EXTRAS)


def test_build_backend_supports_license_expressions_and_is_capped():
    reqs = [Requirement(r) for r in PYPROJECT["build-system"]["requires"]]
    (setuptools,) = [r for r in reqs if r.name == "setuptools"]
    lower = [Version(s.version) for s in setuptools.specifier if s.operator == ">="]
    upper = [Version(s.version) for s in setuptools.specifier if s.operator == "<"]
    # setuptools 77 is the first to write License-Expression from an SPDX `license` string
    assert len(lower) == 1 and lower[0] >= Version("77")
    assert len(upper) == 1 and upper[0] > lower[0]


def test_every_requirement_has_one_lower_bound_and_each_package_is_named_once():
    names = []
    for req in _all_requirements():
        lower = [s for s in req.specifier if s.operator == ">="]
        assert len(lower) == 1, f"{req} needs exactly one '>=' lower bound"
        assert req.marker is None and req.url is None, f"{req}: make test-lowest cannot pin it"
        names.append(canonicalize_name(req.name))
    repeated = {n for n in names if names.count(n) > 1}
    assert not repeated, f"{repeated} pinned twice: an extra that needs them names the extra that has them"


def test_composed_extras_name_existing_extras_and_test_covers_every_optional_feature():
    for name, reqs in EXTRAS.items():
        for req in map(Requirement, reqs):
            if _own(req):
                assert req.extras and req.extras <= set(EXTRAS), f"extra {name!r} names {req}"
                assert name not in _closure(sorted(req.extras)), f"extra {name!r} includes itself"
    assert _closure(["test"]) == set(EXTRAS) - NOT_TESTED
    assert {"dask", "peers"} <= _closure(["bench"])


def test_python_classifiers_agree_with_requires_python():
    minimum = Version(PROJECT["requires-python"].removeprefix(">="))
    versions = [Version(c.rsplit(" :: ", 1)[1]) for c in PROJECT["classifiers"]
                if c.startswith("Programming Language :: Python :: 3.")]
    assert versions and min(versions) == minimum


def test_lowest_constraints_pin_each_direct_requirement_of_the_test_extra_to_its_bound():
    out = subprocess.run([sys.executable, str(ROOT / ".ci" / "lowest_constraints.py")],
                         capture_output=True, text=True, check=True).stdout
    pins = dict(line.split("==") for line in out.splitlines() if not line.startswith("#"))
    expected = {}
    reqs = [Requirement(r) for r in PROJECT["dependencies"]]
    reqs += [Requirement(r) for extra in _closure(["test"]) for r in EXTRAS[extra]]
    for req in reqs:
        if not _own(req):
            (bound,) = [s.version for s in req.specifier if s.operator == ">="]
            expected[canonicalize_name(req.name)] = bound
    assert pins == expected
    assert "spidev" not in pins and "do-mpc" not in pins


@pytest.mark.parametrize("req, message", [
    ("numpy", "needs exactly one '>=' lower bound"),
    ("numpy<3", "needs exactly one '>=' lower bound"),
    ("numpy>=1.26; python_version < '3.12'", "markers and URLs cannot be pinned"),
])
def test_lowest_constraints_refuse_a_requirement_without_a_plain_lower_bound(req, message):
    with pytest.raises(SystemExit) as e:
        lowest_constraints.lowest([req])
    assert req in str(e.value) and message in str(e.value)


def test_lowest_constraints_refuse_an_unknown_extra_and_two_different_bounds():
    project = {"name": "softctl", "dependencies": ["numpy>=1.26"],
               "optional-dependencies": {"a": ["numpy>=2"], "b": ["softctl[c]"]}}
    with pytest.raises(SystemExit, match="no extra 'c'"):
        lowest_constraints.requirements(project, ["b"])
    with pytest.raises(SystemExit, match=r"numpy has two lower bounds, >=1.26 and >=2"):
        lowest_constraints.lowest(lowest_constraints.requirements(project, ["a"]))
