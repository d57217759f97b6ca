# Quick start: `make run` calibrates the embedded mock cell; `make test` runs the whole suite.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
STAMP_TEST := $(VENV)/.installed-test
# Most of the suite's time is waiting on simulated cell time (moves, stalls, timeouts) in subprocesses:
# four workers on two cores overlap those waits (pytest took 226-296 s, against 287-315 s with two).
TEST_WORKERS ?= 4

.PHONY: run test lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(STAMP_TEST): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@ $(STAMP)

run: $(STAMP)
	$(BIN)/tcpcal calibrate

test: $(STAMP_TEST)
	scripts/ensure-chromium.sh
	$(BIN)/ruff check app drivers tests scripts
	$(BIN)/python -m pytest -n $(TEST_WORKERS) -q

lint: $(STAMP_TEST)
	$(BIN)/ruff check app drivers tests scripts

bench: $(STAMP_TEST)
	$(BIN)/python scripts/bench/accuracy.py

clean:
	rm -rf $(VENV) .pytest_cache
