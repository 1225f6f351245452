"""Compile counts of the evaluation: one set of programs per adapter kind and batch size (the system's
two physics programs, shared by every adapter, and the adapter's init, propose and observe), whatever
the seeds, the settings or an uneven last chunk.  Used by ``make bench``.

    python -m experiments.bench_compile
"""
from __future__ import annotations

import dataclasses
import json
import time

import jax
import numpy as np

from experiments.configs import get_config
from occam_jax import adapters
from occam_jax.evaluate import compile_count, evaluate
from occam_jax.model import ModelConfig, fit_scalers, init_model
from sims import get_system


def _untrained_model(system, cfg, seed: int):
    """A model with the config's sizes and scalers fitted on a few random segments (no training needed:
    compile counts do not depend on the weights)."""
    from occam_jax.normaliser import reference_points

    metrics, _ = reference_points(system, 2, 8, seed)
    hist = np.zeros((1, system.history_length, system.history_dim), np.float32)
    task = np.zeros((1, system.task_dim), np.float32)
    scalers = fit_scalers(system, system.invert(metrics), hist, task)
    return init_model(ModelConfig.for_system(system, **cfg.model_sizes()), scalers, jax.random.PRNGKey(seed))


def compile_counts(system_name: str = "racecar", n_trials: int = 2, grid: int = 12) -> dict:
    """Programs compiled for (a) the config's whole test set (runs x seeds in chunks of 256, the last
    one uneven) for three training seeds, and (b) a ``grid``-setting sensitivity sweep of the beta
    schedule and survival weight."""
    cfg = get_config(system_name)
    system = get_system(system_name, **dict(cfg.system_options))
    params, tasks = system.test_set(cfg.test_set, jax.random.PRNGKey(cfg.test_seed), cfg.n_test)
    seeds = list(cfg.seeds)
    out = dict(runs=int(params.shape[0] * len(seeds)), chunk=256, n_trials=n_trials)
    c0, t0 = compile_count(), time.time()
    for seed in range(3):
        evaluate(system, adapters.occam(_untrained_model(system, cfg, seed), cfg.search), params, tasks, seeds,
                 n_trials, progress=False)
    out["test_set_3_training_seeds.compiles"] = compile_count() - c0
    out["test_set_3_training_seeds.s"] = round(time.time() - t0, 1)
    model = _untrained_model(system, cfg, 0)
    c0, t0 = compile_count(), time.time()
    for i in range(grid):
        search = dataclasses.replace(cfg.search, beta0=0.5 - 0.25 * i, beta_step=-0.01 * i,
                                     survival_weight=float(i % 3) * 5.0 if system.is_robot else 0.0)
        evaluate(system, adapters.occam(model, search), params[:8], jax.tree.map(lambda x: x[:8], tasks), seeds[:1],
                 n_trials, progress=False)
    out[f"grid_{grid}_settings.compiles"] = compile_count() - c0
    out[f"grid_{grid}_settings.s"] = round(time.time() - t0, 1)
    return out


if __name__ == "__main__":
    print(json.dumps(compile_counts(), indent=1))
