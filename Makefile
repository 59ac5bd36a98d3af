# Quick start: `make run` (benchmark simulation + plot in reports/) and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: run test lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@ $(VENV)/.installed

run: $(VENV)/.installed
	$(BIN)/bsf-robust simulate --temperature 25 --light 16 --days 14 \
		--out reports/benchmark.csv --plot reports/benchmark.png

test: $(VENV)/.installed-test
	$(BIN)/ruff check bsf_robust tests benchmarks
	$(BIN)/python -m pytest

bench: $(VENV)/.installed-test
	$(BIN)/python benchmarks/batch_simulation.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
