# Quick start: `make demo` runs the paper scenario, `make test` runs the test suite.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow bench report lint clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/regionreach simulate --preset paper --out out/paper

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

bench: $(STAMP)
	$(BIN)/python benchmarks/single_run.py

report: $(STAMP)
	$(BIN)/regionreach report reproduction --out docs/

lint: $(STAMP)
	$(BIN)/ruff check regionreach_jax tests benchmarks

clean:
	rm -rf $(VENV) out build *.egg-info
