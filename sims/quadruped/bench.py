"""Throughput benchmark: ``python -m sims.quadruped.bench [n_robots]``.

bench() vmaps ``run_segment`` over ``n_robots`` robots (random training theta, random behaviour
from ``sample_gains``, random training commands), jits it, makes 2 warm-up calls and times
``repeats`` more.  The dataset estimate assumes ``n_points`` points of initial + measured
segment (2 x segment_s simulated each).
"""
from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp


def bench(n_robots: int = 64, repeats: int = 1, n_points: int = 1500 * 64, seed: int = 0, **options) -> dict:
    from . import make_system

    sysm = make_system(**options)
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    theta = sysm.params.sample_train(k[0], (n_robots,))
    gains = jax.vmap(sysm.sample_gains)(jax.random.split(k[1], n_robots))
    tasks = jax.vmap(sysm.sample_task)(jax.random.split(k[2], n_robots))
    keys = jax.random.split(k[3], n_robots)
    states = jax.vmap(sysm.init_state)(theta, tasks, keys)
    run = jax.jit(jax.vmap(sysm.run_segment))

    t0 = time.perf_counter()
    out = jax.block_until_ready(run(theta, gains, tasks, states, keys))
    first = time.perf_counter() - t0
    out = jax.block_until_ready(run(theta, gains, tasks, states, keys))  # second warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = jax.block_until_ready(run(theta, gains, tasks, states, keys))
    wall = (time.perf_counter() - t0) / repeats
    seg_s = sysm.segment_steps * sysm.ctrl_dt
    rate = n_robots * seg_s / wall
    point_s = (sysm.initial_segment_steps + sysm.segment_steps) * sysm.ctrl_dt
    return {
        "n_robots": n_robots,
        "compile_and_first_call_s": first,
        "wall_per_call_s": wall,
        "sim_seconds_per_wall_second": rate,
        "physics_steps_per_second": rate / sysm.dt,
        "dataset_estimate_minutes": n_points * point_s / rate / 60.0,
        "points_in_20_minutes": int(20 * 60 * rate / point_s),
        "crash_fraction": float(jnp.mean(out.crashed)),
        "finite_metrics": bool(jnp.all(jnp.isfinite(out.metrics))),
    }


if __name__ == "__main__":
    a = sys.argv[1:]
    for key, v in bench(n_robots=int(a[0]) if a else 64).items():
        print(f"{key}: {v}")
