# Two commands for a newcomer: `make run` (the demo on a bundled real video) and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

$(BIN)/ivm: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(BIN)/ivm

.PHONY: setup run up test lint bench
setup: $(BIN)/ivm

run: setup
	$(BIN)/ivm demo --out out/demo

up: setup
	$(BIN)/ivm up --exit-when-done

test: setup
	$(BIN)/python -m pytest

lint: setup
	$(BIN)/ruff check .

bench: setup
	$(BIN)/ivm bench memory
