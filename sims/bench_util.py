"""Timing one vmapped adaptation interval of a system, shared by the robots' bench scripts."""
from __future__ import annotations

import time

import jax


def time_segment(system, n_robots: int, seed: int = 0, repeats: int = 1):
    """Run ``run_segment`` for ``n_robots`` random training robots/gains/tasks.

    Returns (seconds of the first call incl. compile, mean seconds per call after two
    warm-ups, the last Segment).
    """
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    theta = system.params.sample_train(k[0], (n_robots,))
    gains = jax.vmap(system.sample_gains)(jax.random.split(k[1], n_robots))
    tasks = jax.vmap(system.sample_task)(jax.random.split(k[2], n_robots))
    keys = jax.random.split(k[3], n_robots)
    states = jax.vmap(system.init_state)(theta, tasks, keys)
    run = jax.jit(jax.vmap(system.run_segment))
    t0 = time.perf_counter()
    out = jax.block_until_ready(run(theta, gains, tasks, states, keys))
    first = time.perf_counter() - t0
    out = jax.block_until_ready(run(theta, gains, tasks, states, keys))  # second warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = jax.block_until_ready(run(theta, gains, tasks, states, keys))
    return first, (time.perf_counter() - t0) / repeats, out
