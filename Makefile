# Every target works on a fresh clone with nothing installed.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= results/reproduce

.PHONY: install test test-fast lint reproduce bench docs clean

install: $(STAMP)

# Torch is pinned first, so that the project's range (torch>=2.2) installs nothing more. Which build the pin gets
# depends on the index: pip's own (PyPI or its mirror; on Linux x86-64 that is the CUDA build, several GB) unless
# TORCH_INDEX names another, e.g. make install TORCH_INDEX=https://download.pytorch.org/whl/cpu for the CPU build.
TORCH_INDEX ?=
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	@echo "installing torch==2.13.0 from $(if $(TORCH_INDEX),$(TORCH_INDEX),pip's default index (set TORCH_INDEX=https://download.pytorch.org/whl/cpu for the CPU build))"
	$(BIN)/python -m pip install --quiet torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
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

# The documentation site into site/ (mkdocs.yml), every warning an error; the docs extra has its own stamp.
DOCS_STAMP := $(VENV)/.installed-docs
$(DOCS_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[docs]'
	touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	$(BIN)/mkdocs build --strict --site-dir site

bench: install
	$(BIN)/python benchmarks/bench_tabular.py
	$(BIN)/python benchmarks/bench_safe_oc.py

# numba's on-disk cache (cache=True) does not notice edits to a module a kernel calls (tabular/budget.py,
# tabular/sampling.py): `make clean` (or deleting src/safevar/tabular/__pycache__/*.nb[ic]) recompiles them.
clean:
	rm -rf $(VENV) results site .pytest_cache
	find src -name '*.nbi' -delete -o -name '*.nbc' -delete
