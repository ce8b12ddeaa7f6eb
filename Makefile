# Two set-up commands: `make demo` and `make test`. Both create .venv if missing and are safe to re-run.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test mutants bench clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	mkdir -p out
	$(VENV)/bin/softctl track extensa --trajectory figure8 --sensor sim-length --sensor sim-imu --plot out/track_figure8.png --force

test: $(STAMP)
	$(PY) -m pytest

# wrong changes to the physics, the estimator, the safety layer and the C step, each on a temporary copy
# of the tree: fails if the tests let one through (.ci/mutants.py --list shows them)
mutants: $(STAMP)
	$(PY) .ci/mutants.py

bench: $(STAMP)
	$(PY) -m pip install --quiet -e '.[test,bench]'
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

# the suite on the lowest versions pyproject.toml allows: each direct dependency of `.[test]` pinned
# to its lower bound by a constraints file (.ci/lowest_constraints.py), installed once into its own
# venv (re-created when pyproject.toml changes); not part of .ci/run (it is a second full suite run)
LOWEST ?= .venv-lowest
.PHONY: test-lowest
$(LOWEST)/.installed: pyproject.toml .ci/lowest_constraints.py
	rm -rf $(LOWEST)
	$(PYTHON) -m venv $(LOWEST)
	$(LOWEST)/bin/python -m pip install --quiet --upgrade pip
	$(PYTHON) .ci/lowest_constraints.py > $(LOWEST)/constraints.txt
	$(LOWEST)/bin/python -m pip install --quiet -c $(LOWEST)/constraints.txt -e '.[test]'
	$(LOWEST)/bin/python -m pip check
	touch $@

test-lowest: $(LOWEST)/.installed
	$(LOWEST)/bin/python -m pytest

clean:
	rm -rf $(VENV) $(LOWEST) out .pytest_cache
