"""Throughput benchmark: ``python -m sims.quadruped.bench [n_robots] [mpc|wls]``.

bench() vmaps ``run_segment`` over ``n_robots`` robots (random training theta, random behaviour
from ``sample_gains``, random training commands), jits it, makes 2 warm-up calls and times
``repeats`` more.  The dataset estimate assumes ``n_points`` points of initial + measured
segment (2 x segment_s simulated each).
"""
from __future__ import annotations

import sys

import jax.numpy as jnp


def bench(n_robots: int = 64, repeats: int = 1, n_points: int = 1500 * 64, seed: int = 0, **options) -> dict:
    from . import make_system
    from sims.bench_util import time_segment

    sysm = make_system(**options)
    first, wall, out = time_segment(sysm, n_robots, seed, repeats)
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
    opts = {"stance_controller": a[1]} if len(a) > 1 else {}
    for key, v in bench(n_robots=int(a[0]) if a else 64, **opts).items():
        print(f"{key}: {v}")
