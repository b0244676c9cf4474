# Two commands on a fresh machine: `make demo` runs companiond, `make test` runs the tests.
# Both make `.venv` with the project and its dev tools on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: venv test lint demo sim bench clean

$(BIN)/companiond: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@

venv: $(BIN)/companiond

test: venv
	$(BIN)/pytest

lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/lint-imports

demo: venv
	$(BIN)/companiond demo

sim: venv
	$(BIN)/companiond sim

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache
