# Two commands for a newcomer: `make run` (the demo on a bundled real video) and `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

$(BIN)/ivm: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(BIN)/ivm

.PHONY: setup run up test test-fast lint bench
setup: $(BIN)/ivm

run: setup
	$(BIN)/ivm demo --out out/demo

up: setup
	$(BIN)/ivm up --exit-when-done

JOBS ?= 2  # test workers (pytest-xdist), one torch thread each (3 on 2 cores: 12:51 against 11:29); namespace tests in turn on one
test: setup
	$(BIN)/python -m pytest -n $(JOBS) --dist loadgroup

test-fast: setup  # the inner loop: the pure cores (tests marked slow left out); CI and `make test` run everything
	$(BIN)/python -m pytest -m "not slow"

lint: setup
	$(BIN)/ruff check .

bench: setup
	$(BIN)/ivm bench memory
