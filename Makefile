# Every target works on a fresh machine: it creates .venv and installs jaxapic into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test test-all lint docs bench bench-gpu clean

# The install takes 57 s instead of 77 s on this project's 2-core machine (a fresh clone, `time make
# install`): the venv gets the current pip from $(PYTHON)'s own (`pip --python`; 7 s, where the venv's
# ensurepip and an upgrade take 15 s; ensurepip when $(PYTHON) has no pip), and the .py files are
# compiled to bytecode on both cores, leaving out the packages nothing here imports (scipy, which jax
# only needs for its test helpers, fontTools and pygments, which load few modules, and pip itself)
# instead of pip compiling every file on one
$(STAMP): pyproject.toml
	$(PYTHON) -m venv --without-pip $(VENV)
	$(PYTHON) -m pip --python $(BIN)/python install --quiet --upgrade pip \
		|| { $(BIN)/python -m ensurepip && $(BIN)/python -m pip install --quiet --upgrade pip; }
	$(BIN)/pip install --quiet --no-compile -e '.[test]'
	$(BIN)/python -m compileall -q -j0 -x '/site-packages/(scipy|fontTools|pygments|pip|setuptools)/' $(VENV)/lib \
		> /dev/null
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/python experiments/scheme_comparison.py --quick --out results/demo

# PYTHONDONTWRITEBYTECODE emptied: where the environment sets it, every test process (two workers and the
# children tests start) would compile jaxapic's and the tests' sources again (4 s of each collection)
test: $(STAMP)
	PYTHONDONTWRITEBYTECODE= $(BIN)/python -m pytest -n 2 --dist loadgroup -q

test-all: $(STAMP)
	PYTHONDONTWRITEBYTECODE= $(BIN)/python -m pytest -n 2 --dist loadgroup -q -m ''

BENCH_STAMP := $(VENV)/.installed-bench

$(BENCH_STAMP): $(STAMP)
	$(BIN)/pip install --quiet -e '.[test,bench]'
	touch $(BENCH_STAMP)

# the suite of benchmarks/__main__.py with the Taichi and Warp peers: tables, benchmarks/results.md
bench: $(BENCH_STAMP)
	$(BIN)/python -m benchmarks --peers

# on a machine with an NVIDIA GPU: the float32 scatter-add workaround measured, benchmarks/results-gpu.md
# (docs/gpu.md; installs the cuda extra first)
bench-gpu: $(STAMP)
	$(BIN)/pip install --quiet -e '.[test,cuda]'
	$(BIN)/python -m benchmarks.gpu

lint: $(STAMP)
	$(BIN)/ruff check .

# the documentation site (mkdocs.yml, docs/) into site/: the config table regenerated from
# jaxapic.config.describe() first, then a build that fails on any warning
docs: $(STAMP)
	$(BIN)/python docs/gen_config_table.py
	$(BIN)/mkdocs build --strict

clean:
	rm -rf $(VENV) results site .pytest_cache .hypothesis
