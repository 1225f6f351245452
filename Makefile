# occam-jax.  `make dataset train eval SYSTEM=branin` runs the pipeline; `make test` the tests.
SYSTEM ?= branin
PY := .venv/bin/python
STAMP := .venv/.installed
# one BLAS thread: the many tiny LAPACK calls (GP solves, Cholesky) slow down 100x with thread contention
export OPENBLAS_NUM_THREADS ?= 1
# N_TASKS=1500 runs a dataset size other than the config's (results/<system>_<N>tasks/)
# SEEDS=5 trains (and evaluates) five training seeds in one compiled program
RUN_OPTS := $(if $(N_TASKS),--n-tasks $(N_TASKS)) $(if $(SEEDS),--seeds $(SEEDS))
# training gets one JAX CPU device per core and splits its seeds over them (no effect on a GPU);
# CPU_DEVICES=1 trains on one.  Every other target and the tests run on JAX's one CPU device.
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
	$(PY) -m experiments.run dataset --system $(SYSTEM) $(RUN_OPTS)

train: $(STAMP)
	$(DEVICES_ENV) $(PY) -m experiments.run train --system $(SYSTEM) $(RUN_OPTS)

train-nll: $(STAMP)
	$(DEVICES_ENV) $(PY) -m experiments.run train-nll --system $(SYSTEM) $(RUN_OPTS)

eval: $(STAMP)
	$(PY) -m experiments.run eval --system $(SYSTEM) $(RUN_OPTS)

all: $(STAMP)
	$(PY) -m experiments.run all --system $(SYSTEM) $(RUN_OPTS)

# Reptile and F-PACOH for every training seed; `make eval` then adds their rows
baselines: $(STAMP)
	$(PY) -m experiments.run train-baselines --system $(SYSTEM) $(RUN_OPTS)

# the paper's comparison (supp. Tables 10-11) on PAPER_SYSTEMS, resumable, then docs/results.md
PAPER_SYSTEMS ?= branin hartmann racecar quadrotor quadruped
paper: $(STAMP)
	for s in $(PAPER_SYSTEMS); do $(PY) -m experiments.run paper --system $$s $(RUN_OPTS) || exit 1; done
	$(PY) -m experiments.results_doc

# SWEEP="--param friction_limit=200:500:32" sweeps parameters with the trained model (python -m experiments.sweep -h)
sweep: $(STAMP)
	$(PY) -m experiments.sweep --system $(SYSTEM) $(if $(N_TASKS),--n-tasks $(N_TASKS)) $(SWEEP)

smoke: $(STAMP)
	$(PY) -m experiments.run all --system $(SYSTEM) --smoke --results results/smoke --fresh

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

# two local CPU processes (jax.distributed) against one, bit for bit; LK-GP on two CPU devices of one process
test-dist: $(STAMP)
	$(PY) -m pytest -q -m slow tests/test_distributed.py tests/test_lkgp.py

bench: $(STAMP)
	$(PY) -m experiments.bench

# docs/results.md from the tables under results/
report: $(STAMP)
	$(PY) -m experiments.results_doc

clean:
	rm -rf results
