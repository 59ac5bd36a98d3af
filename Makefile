# Quick start: `make run` (the whole pipeline -> reports/report.html; `make quick` -> runs/quick/report)
# and `make test`;
# `make check` is the inner loop (ruff and the unit tests, under 90 s warm).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: run quick test test-long check bench figures clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# uv installs the same pinned ranges as pip (the same versions, checked with pip freeze) in
# 18 s against pip's 103 s on a fresh machine, much of make test's budget; pip where uv
# cannot be had. --compile-bytecode: uv, unlike pip, writes no .pyc, and where
# PYTHONDONTWRITEBYTECODE is set (this machine's image sets it) no process ever does, so
# every worker, kernel and sampler process compiled pymc, scipy and arviz from source:
# 11.2 s per import of the stack against 5.9 s.
INSTALL = $(BIN)/python -m pip install --quiet uv && \
	$(BIN)/uv pip install --quiet --compile-bytecode --python $(BIN)/python -e $(1) || \
	$(BIN)/python -m pip install --quiet -e $(1)

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(call INSTALL,.)
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(call INSTALL,'.[test]')
	touch $@ $(VENV)/.installed

run: $(VENV)/.installed
	$(BIN)/bsf-robust all

quick: $(VENV)/.installed
	$(BIN)/bsf-robust all --quick

# PyTensor compiles its graphs' C at -O0 in the tests: on a fresh machine (empty
# ~/.pytensor) compiling the ~160 modules the suite builds is much of its time, and at -O3 a
# quick calibration took 131 s against 95 s at -O0 (76 s warm); the graphs are small, so the
# sampler barely slows. Users get PyTensor's defaults.
TEST_PYTENSOR = PYTENSOR_FLAGS="$${PYTENSOR_FLAGS:+$$PYTENSOR_FLAGS,}gcc__cxxflags=-O0"

# Two pytest-xdist workers (this machine's two cores; tests/conftest.py groups the tests so
# the end-to-end run and each module's fixtures are made once).
test: $(VENV)/.installed-test
	$(BIN)/ruff check bsf_robust tests benchmarks notebooks
	$(TEST_PYTENSOR) $(BIN)/python -m pytest -n 2 --dist loadgroup -m "not long"

# The known-truth studies of a minute or more each (EVSI coverage over reruns, LOCO against
# NUTS, the design loop in the reference world, ...): kept out of make test's 8 minutes.
test-long: $(VENV)/.installed-test
	$(TEST_PYTENSOR) $(BIN)/python -m pytest -n 2 --dist loadgroup -m long

# The unit tests: no end-to-end run, notebooks or decision-quality world (marker e2e), none
# of the few that sample or start a cluster (slow); make test runs them all.
check: $(VENV)/.installed-test
	$(BIN)/ruff check bsf_robust tests benchmarks notebooks
	$(TEST_PYTENSOR) $(BIN)/python -m pytest -q -m "not e2e and not slow and not long"

# The README's figure (the paper's benchmark simulated); the rest of docs/ cites the report
# of `make run` (reports/) and the benchmarks' JSON files.
figures: $(VENV)/.installed
	$(BIN)/bsf-robust simulate --temperature 25 --light 16 --days 14 \
		--plot docs/figures/benchmark.png > /dev/null

bench: $(VENV)/.installed-test
	$(BIN)/python benchmarks/batch_simulation.py
	$(BIN)/python benchmarks/fit_recovery.py
	$(BIN)/python benchmarks/calibration_speed.py
	$(BIN)/python benchmarks/ocp_scaling.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
