# One command each on a fresh machine: `make demo`, `make test`. Both set up .venv first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.onebev-installed
DEMO := demo-out
BENCH_ARGS ?=
# Threads per process for the demo and benches (the machine has 2 cores).
export OMP_NUM_THREADS ?= 2

.PHONY: setup test demo bench clean

setup: $(STAMP)

# torch first, pinned to the CPU build on disk, so no dependency drags in a CUDA build.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $@

test: setup
	$(BIN)/python -m pytest -q

demo: setup
	bash demo.sh $(DEMO)

# Every benchmark prints a table; `make bench BENCH_ARGS=--quick` for a shorter run.
bench: setup
	@for script in bench/bench_*.py; do \
		echo "== $$script"; $(BIN)/python $$script $(BENCH_ARGS) || exit 1; \
	done

clean:
	rm -rf $(VENV) $(DEMO) bench-out .pytest_cache .hypothesis *.egg-info
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
