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


def reference_statistics(system, n_tasks: int = RECIPE["n_tasks"], points_per_task: int = RECIPE["points_per_task"],
                         seed: int = RECIPE["seed"]) -> RewardNormaliser:
    """Mean and std of the inverted metrics over the valid points of a fixed-seed reference dataset."""
    from occam_jax.dataset import make_task_generator

    gen = make_task_generator(system, points_per_task)
    data = gen(jax.random.split(jax.random.PRNGKey(seed), n_tasks))
    valid = np.asarray(data["valid"])
    y = np.asarray(system.invert(jnp.asarray(data["metrics"])))[valid]
    if y.shape[0] < 2:
        raise ValueError(f"{system.name}: fewer than 2 valid reference points; cannot fit the reporting normaliser")
    std = np.maximum(y.std(0), 1e-6)
    return RewardNormaliser(tuple(float(v) for v in y.mean(0)), tuple(float(v) for v in std))
