"""Throughput of the race car: ``python -m sims.racecar.bench [n_cars]``.

Measures, for ``n_cars`` training-range cars on random bank tracks (vmapped, jitted, after 2
warm-up calls, median of ``repeats``):

* ``segment_s``: one 75-waypoint segment from the spawn with the nominal gains;
* ``point_s``: one dataset point per car = initial segment + measured segment, both with
  uniformly random gains (the dataset recipe), and from it ``dataset_est_s`` for 1500 x 64 points;
* ``car_steps_per_s``: simulated car steps (summed over cars) per second in the point run,
  and ``loop_steps_per_s``: n_cars x while-loop iterations per second (the work actually done
  under vmap, where every car steps until the slowest has finished).

``python -m sims.racecar.bench chunk`` times instead one dataset chunk as the race car config
generates it (100 tasks x 64 points through ``occam_jax.dataset.make_points``, i.e.
``run_points``), and from it ``dataset_est_s`` for the 15 chunks of 1500 x 64.
"""
from __future__ import annotations

import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from sims.racecar.system import make_system


def _median_time(f, args, repeats):
    for _ in range(2):
        jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), out


def bench(n_cars: int = 1024, repeats: int = 3, bank_size: int = 256, seed: int = 0, n_robots: int | None = None,
          **options) -> dict:
    """Timing dict (seconds, steps per second); see the module docstring.  ``n_robots`` is an
    alias of ``n_cars`` (the name experiments/bench.py passes)."""
    if n_robots is not None:
        n_cars = n_robots
    system = make_system(bank_size=bank_size, **options)
    bank = system.task_bank()
    k_th, k_tr, k_g0, k_g1 = jax.random.split(jax.random.PRNGKey(seed), 4)
    theta = system.params.sample_train(k_th, (n_cars,))
    tasks = jax.tree.map(lambda a: a[jax.random.randint(k_tr, (n_cars,), 0, bank_size)], bank)
    nominal = jnp.broadcast_to(jnp.asarray(system.nominal_gains, jnp.float32), (n_cars, system.n_gains))
    g0, g1 = system.gains.sample(k_g0, (n_cars,)), system.gains.sample(k_g1, (n_cars,))

    def segment(th, g, task):
        return system.run_segment(th, g, task, system.init_state(th, task))

    def point(th, g0, g1, task):
        a = segment(th, g0, task)
        b = system.run_segment(th, g1, task, a.state)
        return a.crashed, b.crashed, a.state.steps, b.state.steps

    seg_f = jax.jit(jax.vmap(segment))
    point_f = jax.jit(jax.vmap(point))
    t0 = time.perf_counter()
    jax.block_until_ready(seg_f(theta, nominal, tasks))
    compile_s = time.perf_counter() - t0
    seg_s, seg = _median_time(seg_f, (theta, nominal, tasks), repeats)
    point_s, (ca, cb, steps_a, steps_b) = _median_time(point_f, (theta, g0, g1, tasks), repeats)
    steps_a, steps_b = np.asarray(steps_a), np.asarray(steps_b)
    loop_iters = steps_a.max() + (steps_b - steps_a).max()
    n_points = 1500 * 64
    return dict(
        n_cars=n_cars,
        device=str(jax.devices()[0]),
        compile_s=compile_s,
        segment_s=seg_s,
        segment_steps_max=int(np.asarray(seg.state.steps).max()),
        segment_crash_rate=float(np.asarray(seg.crashed).mean()),
        point_s=point_s,
        car_steps_per_s=float(steps_b.sum() / point_s),
        loop_steps_per_s=float(n_cars * loop_iters / point_s),
        point_crash_rate=float(np.asarray(ca | cb).mean()),
        initial_crash_rate=float(np.asarray(ca).mean()),
        # points whose initial segment crashed are redrawn (the original retries until 64 succeed)
        dataset_est_s=point_s * n_points / (n_cars * max(1e-3, 1.0 - float(np.asarray(ca).mean()))),
    )


def bench_chunk(n_tasks: int = 100, points_per_task: int = 64, repeats: int = 3, seed: int = 0, **options) -> dict:
    """Compile and run times of one dataset chunk (the generator's program, one device)."""
    from occam_jax.dataset import make_points, task_keys

    system = make_system(**options)
    system.task_bank()
    keys = jnp.asarray(task_keys(seed, 0, n_tasks))
    t0 = time.perf_counter()
    f = jax.jit(make_points(system, points_per_task)).lower(keys).compile()
    compile_s = time.perf_counter() - t0
    chunk_s, out = _median_time(f, (keys,), repeats)
    return dict(device=str(jax.devices()[0]), n_points=n_tasks * points_per_task, compile_s=compile_s,
                chunk_s=chunk_s, valid=float(np.asarray(out["valid"]).mean()),
                dataset_est_s=chunk_s * 1500 / n_tasks)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "chunk":
        result = bench_chunk()
    else:
        result = bench(int(sys.argv[1]) if len(sys.argv) > 1 else 1024)
    for key, val in result.items():
        print(f"{key}: {val:.4g}" if isinstance(val, float) else f"{key}: {val}")
