# Every target works on a fresh clone with nothing installed.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= results/reproduce

.PHONY: install test test-fast lint reproduce bench clean

install: $(STAMP)

# Torch is pinned to the CPU build first, so that the project's range (torch>=2.2) installs nothing more.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[deep,stats,ray,dev]'
	touch $(STAMP)

test: install
	$(BIN)/python -m pytest -q

test-fast: install
	$(BIN)/python -m pytest -q -m "not slow"

lint: install
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

reproduce: install
	$(BIN)/safevar reproduce --out $(OUT)

bench: install
	$(BIN)/python benchmarks/bench_tabular.py
	$(BIN)/python benchmarks/bench_safe_oc.py

clean:
	rm -rf $(VENV) results .pytest_cache
