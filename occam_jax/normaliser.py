"""The fixed reporting normaliser: how a system's raw metrics become the reported reward.

The reward of one interval is ``J = r . (invert(m) - mean) / std`` (``r`` = the system's cost
weights).  ``mean`` and ``std`` are statistics of a *reference dataset* drawn once with a fixed
recipe (:data:`RECIPE`: training-box parameters, random gains, fixed seed) and shipped in
``sims/normalisers.json``, so the same gains on the same test set score the same whatever model
was trained, on whatever dataset.  Models keep their own scalers for learning; this one is
only for reporting.  ``python -m experiments.run normaliser --system NAME`` regenerates an entry.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

RECIPE = dict(n_tasks=16, points_per_task=32, seed=20240917)


class RewardNormaliser(NamedTuple):
    mean: tuple[float, ...]  # (M,) of the inverted metrics
    std: tuple[float, ...]  # (M,)


def reference_points(system, n_tasks: int, points_per_task: int, seed: int):
    """Raw metrics (N, B, M) and validity (N, B) of the reference dataset: per task a training-box
    parameter vector; per point a random task, a random initial segment and a random test gain."""

    def point(params, key):
        k_task, k_init, k_g0, k_g1, k_s0, k_s1 = jax.random.split(key, 6)
        task = system.sample_task(k_task)
        first = system.run_initial(params, system.sample_gains(k_g0), task, system.init_state(params, task, k_init),
                                   k_s0)
        second = system.run_segment(params, system.sample_gains(k_g1), task, first.state, k_s1)
        return second.metrics, ~first.crashed & jnp.all(jnp.isfinite(second.metrics))

    def one_task(key):
        k_theta, k_points = jax.random.split(key)
        params = system.params.sample_train(k_theta)
        return jax.vmap(point, in_axes=(None, 0))(params, jax.random.split(k_points, points_per_task))

    return jax.jit(jax.vmap(one_task))(jax.random.split(jax.random.PRNGKey(seed), n_tasks))


def reference_statistics(system, n_tasks: int = RECIPE["n_tasks"], points_per_task: int = RECIPE["points_per_task"],
                         seed: int = RECIPE["seed"]) -> RewardNormaliser:
    """Mean and std of the inverted metrics over the valid points of the fixed-seed reference dataset."""
    metrics, valid = reference_points(system, n_tasks, points_per_task, seed)
    y = np.asarray(system.invert(metrics))[np.asarray(valid)]
    if y.shape[0] < 2:
        raise ValueError(f"{system.name}: fewer than 2 valid reference points; cannot fit the reporting normaliser")
    std = np.maximum(y.std(0), 1e-6)
    return RewardNormaliser(tuple(float(v) for v in y.mean(0)), tuple(float(v) for v in std))
