# One command each on a fresh machine: `make demo`, `make test`. Both set up .venv first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.onebev-installed
DEMO := demo-out
BENCH_ARGS ?=
# Threads per process for the demo and benches (the machine has 2 cores).
export OMP_NUM_THREADS ?= 2

.PHONY: setup test test-blas demo bench bench-learning clean

setup: $(STAMP)

# torch first, pinned to the CPU build on disk, so no dependency drags in a CUDA build.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $@

test: setup
	$(BIN)/python -m pytest -q

# The library tests under each OpenBLAS kernel family: BLAS/LAPACK results differ in the last bits by
# CPU, so a test that passes on one kind of machine must pass on all. Not part of `make test`; the slow
# overfit check (torch, not numpy's OpenBLAS) is left out.
BLAS_CORETYPES := Sandybridge Haswell SkylakeX Zen
test-blas: setup
	@failed=; for core in $(BLAS_CORETYPES); do \
		echo "== OPENBLAS_CORETYPE=$$core"; \
		OPENBLAS_CORETYPE=$$core $(BIN)/python -m pytest -q -p no:cacheprovider -m "not slow" tests/stitcher tests/onebev_model \
			|| failed="$$failed $$core"; \
	done; test -z "$$failed" || { echo "failed under:$$failed"; exit 1; }

demo: setup
	bash demo.sh $(DEMO)

# Every benchmark prints a table; `make bench BENCH_ARGS=--quick` for a shorter run. The learning benchmark
# trains for about 25 minutes and has a target of its own: `make bench-learning`.
bench: setup
	@for script in bench/bench_*.py; do \
		[ "$$script" = bench/bench_learning.py ] && continue; \
		echo "== $$script"; $(BIN)/python $$script $(BENCH_ARGS) || exit 1; \
	done

bench-learning: setup
	$(BIN)/python bench/bench_learning.py $(BENCH_ARGS)

clean:
	rm -rf $(VENV) $(DEMO) bench-out .pytest_cache .hypothesis *.egg-info
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
