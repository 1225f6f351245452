"""Throughput benchmark: ``python -m sims.quadruped.bench [n_robots] [mpc|wls|compare]``.

bench() vmaps ``run_segment`` over ``n_robots`` robots (random training theta, random behaviour
from ``sample_gains``, random training commands), jits it, makes 2 warm-up calls and times
``repeats`` more.  The dataset estimate assumes ``n_points`` points of initial + measured
segment (2 x segment_s simulated each).  ``compare`` times both stance controllers in one
process, alternately, and prints the ratio of their wall times per simulated second.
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


def compare(n_robots: int = 64, rounds: int = 4, seed: int = 0) -> dict:
    """Wall time per call of one vmapped segment for the WLS and the MPC stance controllers on the
    same robots, gains and tasks: both compiled first, then timed alternately ``rounds`` times
    (so a change of machine load hits both); the minimum of each and their ratio MPC / WLS."""
    import time

    import jax

    from . import make_system

    runs = {}
    for kind in ("wls", "mpc"):
        sysm = make_system(stance_controller=kind)
        k = jax.random.split(jax.random.PRNGKey(seed), 4)
        theta = sysm.params.sample_train(k[0], (n_robots,))
        gains = jax.vmap(sysm.sample_gains)(jax.random.split(k[1], n_robots))
        tasks = jax.vmap(sysm.sample_task)(jax.random.split(k[2], n_robots))
        keys = jax.random.split(k[3], n_robots)
        args = (theta, gains, tasks, jax.vmap(sysm.init_state)(theta, tasks, keys), keys)
        run = jax.jit(jax.vmap(sysm.run_segment))
        t0 = time.perf_counter()
        out = jax.block_until_ready(run(*args))
        runs[kind] = dict(run=run, args=args, compile_s=time.perf_counter() - t0, times=[],
                          crash_fraction=float(jnp.mean(out.crashed)), seg_s=sysm.segment_steps * sysm.ctrl_dt)
    for _ in range(rounds):
        for r in runs.values():
            t0 = time.perf_counter()
            jax.block_until_ready(r["run"](*r["args"]))
            r["times"].append(time.perf_counter() - t0)
    res = {kind: dict(compile_and_first_call_s=r["compile_s"], wall_per_call_s=min(r["times"]), all_calls_s=r["times"],
                      sim_seconds_per_wall_second=n_robots * r["seg_s"] / min(r["times"]),
                      crash_fraction=r["crash_fraction"]) for kind, r in runs.items()}
    res["wall_ratio_mpc_over_wls"] = res["mpc"]["wall_per_call_s"] / res["wls"]["wall_per_call_s"]
    return res


if __name__ == "__main__":
    a = sys.argv[1:]
    n = int(a[0]) if a else 64
    if len(a) > 1 and a[1] == "compare":
        res = compare(n)
        for k in ("wls", "mpc"):
            print(k, {key: round(v, 3) if isinstance(v, float) else v for key, v in res[k].items()})
        print(f"wall ratio MPC / WLS: {res['wall_ratio_mpc_over_wls']:.2f}")
    else:
        opts = {"stance_controller": a[1]} if len(a) > 1 else {}
        for key, v in bench(n_robots=n, **opts).items():
            print(f"{key}: {v}")
