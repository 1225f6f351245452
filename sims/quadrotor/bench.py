"""Throughput benchmark: ``python -m sims.quadrotor.bench [n_robots] [backend] [dt]``.

bench() vmaps ``run_segment`` over ``n_robots`` robots (random flyable training theta, random
gains in the box, random training ellipses), jits it, makes 2 warm-up calls and times
``repeats`` more.  The dataset estimate assumes 1500 x 64 points of 2 s + 4 s simulated each.
"""
from __future__ import annotations

import sys

import jax.numpy as jnp


def bench(n_robots: int = 1024, backend: str = "mjx", controller: str = "se3", dt: float = 0.01,
          repeats: int = 1, n_points: int = 1500 * 64, seconds_per_point: float = 6.0, seed: int = 0) -> dict:
    from . import make_system
    from sims.bench_util import time_segment

    sysm = make_system(controller=controller, backend=backend, dt=dt)
    first, wall, out = time_segment(sysm, n_robots, seed, repeats)
    sim_s = n_robots * sysm.segment_steps * sysm.ctrl_dt
    rate = sim_s / wall
    return {
        "backend": backend,
        "controller": controller,
        "dt": dt,
        "n_robots": n_robots,
        "compile_and_first_call_s": first,
        "wall_per_call_s": wall,
        "sim_seconds_per_wall_second": rate,
        "physics_steps_per_second": rate / dt,
        "dataset_estimate_minutes": n_points * seconds_per_point / rate / 60.0,
        "crash_fraction": float(jnp.mean(out.crashed)),
        "finite_metrics": bool(jnp.all(jnp.isfinite(out.metrics))),
    }


if __name__ == "__main__":
    a = sys.argv[1:]
    res = bench(n_robots=int(a[0]) if a else 1024, backend=a[1] if len(a) > 1 else "mjx",
                dt=float(a[2]) if len(a) > 2 else 0.01)
    for key, v in res.items():
        print(f"{key}: {v}")
