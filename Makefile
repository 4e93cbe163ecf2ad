# The two commands of the quick start: `make demo` and `make test`. The first use creates .venv.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
export NUMBA_CACHE_DIR ?= $(CURDIR)/.cache/numba
# pytest-xdist workers for `make test`: the suite waits on sockets and child processes about half
# its time, so two workers on 2 cores take about 0.55 of one's time (docs/design.md, make test)
TEST_WORKERS ?= 2

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,bench]'
	touch $@

demo: $(STAMP)
	$(BIN)/semmap demo --out demo_out

lint: $(STAMP)
	$(BIN)/ruff check common services tests
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

bench: $(STAMP)
	$(BIN)/semmap bench raycast --json
	$(BIN)/semmap bench model --json

clean:
	rm -rf $(VENV) .cache demo_out .pytest_cache .mypy_cache .ruff_cache
