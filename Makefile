# occam-jax.  `make dataset train eval SYSTEM=branin` runs the pipeline; `make test` the tests.
SYSTEM ?= branin
PY := .venv/bin/python
STAMP := .venv/.installed
# one BLAS thread: the many tiny LAPACK calls (GP solves, Cholesky) slow down 100x with thread contention
export OPENBLAS_NUM_THREADS ?= 1
# N_TASKS=1500 runs a dataset size other than the config's (results/<system>_<N>tasks/)
# SEEDS=5 trains (and evaluates) five training seeds in one compiled program
RUN_OPTS := $(if $(N_TASKS),--n-tasks $(N_TASKS)) $(if $(SEEDS),--seeds $(SEEDS))
# the pipeline's targets give JAX one CPU device per core and split their batch (tasks, training seeds,
# test runs) over them, since one CPU device computes on about one core (a 64-robot quadruped
# evaluation: 5.65 s on one device, 2.85 s on two; no effect on a GPU); CPU_DEVICES=1 runs on one.
# The tests run on JAX's one CPU device.
CPU_DEVICES ?= $(shell nproc 2>/dev/null || echo 1)
DEVICES_ENV := XLA_FLAGS="--xla_force_host_platform_device_count=$(CPU_DEVICES) $(XLA_FLAGS)"

.PHONY: venv dataset train train-nll baselines paper eval all smoke test test-slow test-dist bench report sweep clean

$(STAMP): pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

dataset: $(STAMP)
	$(DEVICES_ENV) $(PY) -m experiments.run dataset --system $(SYSTEM) $(RUN_OPTS)

train: $(STAMP)
	$(DEVICES_ENV) $(PY) -m experiments.run train --system $(SYSTEM) $(RUN_OPTS)

train-nll: $(STAMP)
	$(DEVICES_ENV) $(PY) -m experiments.run train-nll --system $(SYSTEM) $(RUN_OPTS)

eval: $(STAMP)
	$(DEVICES_ENV) $(PY) -m experiments.run eval --system $(SYSTEM) $(RUN_OPTS)

all: $(STAMP)
	$(DEVICES_ENV) $(PY) -m experiments.run all --system $(SYSTEM) $(RUN_OPTS)

# Reptile and F-PACOH for every training seed; `make eval` then adds their rows
baselines: $(STAMP)
	$(DEVICES_ENV) $(PY) -m experiments.run train-baselines --system $(SYSTEM) $(RUN_OPTS)

# the paper's comparison (supp. Tables 10-11) on PAPER_SYSTEMS, resumable, then docs/results.md
PAPER_SYSTEMS ?= branin hartmann racecar quadrotor quadruped
paper: $(STAMP)
	for s in $(PAPER_SYSTEMS); do $(DEVICES_ENV) $(PY) -m experiments.run paper --system $$s $(RUN_OPTS) || exit 1; done
	$(PY) -m experiments.results_doc $(REPORT_OPTS)

# SWEEP="--param friction_limit=200:500:32" sweeps parameters with the trained model (python -m experiments.sweep -h)
sweep: $(STAMP)
	$(DEVICES_ENV) $(PY) -m experiments.sweep --system $(SYSTEM) $(if $(N_TASKS),--n-tasks $(N_TASKS)) $(SWEEP)

smoke: $(STAMP)
	$(DEVICES_ENV) $(PY) -m experiments.run all --system $(SYSTEM) --smoke --results results/smoke --fresh

# the tests in parallel worker processes (pytest-xdist), one test file per worker at a time so that a
# file's compiled fixtures are built once; at most 4 workers (each holds its own JAX runtime)
TEST_WORKERS ?= $(shell n=$$(nproc 2>/dev/null || echo 1); echo $$(( n < 4 ? n : 4 )))

test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

# two local CPU processes (jax.distributed) against one, bit for bit; LK-GP on two CPU devices of one process
test-dist: $(STAMP)
	$(PY) -m pytest -q -m slow tests/test_distributed.py tests/test_lkgp.py

bench: $(STAMP)
	$(PY) -m experiments.bench

# docs/results.md from the tables under results/; REPORT_OPTS=--keep carries over the sections of
# folders that results/ lacks (after rerunning one system)
report: $(STAMP)
	$(PY) -m experiments.results_doc $(REPORT_OPTS)

clean:
	rm -rf results
