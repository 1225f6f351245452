# occam-jax.  `make dataset train eval SYSTEM=branin` runs the pipeline; `make test` the tests.
SYSTEM ?= branin
PY := .venv/bin/python
STAMP := .venv/.installed
# N_TASKS=1500 runs a dataset size other than the config's (results/<system>_<N>tasks/)
RUN := $(PY) -m experiments.run $(if $(N_TASKS),--n-tasks $(N_TASKS))

.PHONY: venv dataset train train-nll eval all smoke test test-slow bench clean

$(STAMP): pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

dataset: $(STAMP)
	$(RUN) dataset --system $(SYSTEM)

train: $(STAMP)
	$(RUN) train --system $(SYSTEM)

train-nll: $(STAMP)
	$(RUN) train-nll --system $(SYSTEM)

eval: $(STAMP)
	$(RUN) eval --system $(SYSTEM)

all: $(STAMP)
	$(RUN) all --system $(SYSTEM)

smoke: $(STAMP)
	$(RUN) all --system $(SYSTEM) --smoke --results results/smoke --fresh

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

bench: $(STAMP)
	$(PY) -m experiments.bench

clean:
	rm -rf results
