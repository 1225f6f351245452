"""`make bench`: speed of every hot path, printed as a table and written to results/bench.json.

Each timing is the median of several calls after two warm-up calls (compile time is reported
separately).  Targets (2-core CPU) from the core issue: a 1500-task phase-2 epoch < 2 s, one
adapt_gains call with 10,000 candidates < 5 ms, 1,024 robots x 2,048 candidates < 0.5 s.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import occam_jax
from experiments.configs import get_config
from occam_jax import dataset
from occam_jax.model import ModelConfig, fit_scalers, init_model, reset_priors
from occam_jax.search import SearchConfig
from occam_jax.train import make_run_epochs, prepare, trainable
from sims import get_system


def timeit(fn, repeats: int = 5) -> tuple[float, float]:
    """(first-call seconds incl. compile, median seconds of ``repeats`` calls after 2 warm-ups)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return first, float(np.median(times))


def bench_dataset(name: str, n_tasks: int = 1500, points: int = 64) -> dict:
    system = get_system(name)
    gen = dataset.make_task_generator(system, points)
    keys = jax.random.split(jax.random.PRNGKey(0), n_tasks)
    first, t = timeit(lambda: gen(keys), repeats=3)
    return {f"{name}.dataset_points_per_s": n_tasks * points / t, f"{name}.dataset_full_s": t,
            f"{name}.dataset_compile_s": first - t}


def _model(name: str, n_tasks: int = 1500, points: int = 64):
    cfg = get_config(name)
    system = get_system(name)
    data = dataset.make_task_generator(system, points)(jax.random.split(jax.random.PRNGKey(0), n_tasks))
    data = jax.tree.map(np.asarray, data)
    scalers = fit_scalers(system, system.invert(jnp.asarray(data["metrics"])), data["history"], data["task"])
    model = init_model(ModelConfig.for_system(system, **cfg.model_sizes()), scalers, jax.random.PRNGKey(0))
    return cfg, system, data, model


def bench_phase2(name: str) -> dict:
    cfg, system, data, model = _model(name)
    train = prepare(system, data, model.scalers)
    model = reset_priors(model)
    opt = __import__("optax").adam(cfg.train.phase2_lr)
    run = make_run_epochs(2, cfg.train, opt)
    state = opt.init(trainable(model, 2))
    key = jax.random.PRNGKey(0)
    first, t = timeit(lambda: run(model, state, key, train, n_epochs=1)[3], repeats=3)
    return {f"{name}.phase2_epoch_s": t, f"{name}.phase2_compile_s": first - t,
            f"{name}.phase2_tasks_per_step": cfg.train.tasks_per_step}


def bench_adapt(name: str) -> dict:
    _, system, _, model = _model(name, n_tasks=20, points=8)
    out = {}
    ctx = occam_jax.Context(jnp.zeros((0, 0)), jnp.zeros((0,)))
    obs = occam_jax.Observation(jnp.asarray(system.nominal_gains), jnp.ones((1,)), ctx)
    for n in (2048, 10_000):
        cfg = occam_jax.AdaptConfig(search=SearchConfig(n_samples=n))
        state = occam_jax.init_adapt_state(model, config=cfg)
        key = jax.random.PRNGKey(0)
        first, t = timeit(lambda: occam_jax.adapt_gains(model, state, obs, key, cfg)[0], repeats=50)
        out[f"{name}.adapt_gains_{n}_ms"] = 1e3 * t
        out[f"{name}.adapt_gains_{n}_compile_s"] = first - t
    n_robots = 1024
    cfg = occam_jax.AdaptConfig(search=SearchConfig(n_samples=2048))
    state = occam_jax.init_adapt_state(model, config=cfg)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_robots,) + x.shape), state)
    obss = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_robots,) + x.shape), obs)
    keys = jax.random.split(jax.random.PRNGKey(1), n_robots)
    batched = jax.jit(jax.vmap(lambda s, o, k: occam_jax.adapt_gains(model, s, o, k, cfg)[0]))
    first, t = timeit(lambda: batched(states, obss, keys), repeats=3)
    out[f"{name}.adapt_1024x2048_s"] = t
    out[f"{name}.adapt_1024_robots_per_s"] = n_robots / t
    return out


def bench_sims() -> dict:
    """Robot simulators' own benchmarks (``sims/<name>/bench.py::bench``) where present."""
    runs = {"racecar": [{}], "quadrotor": [{}, {"backend": "analytic"}], "quadruped": [{}]}
    out = {}
    for name, variants in runs.items():
        try:
            mod = importlib.import_module(f"sims.{name}.bench")
        except ImportError:
            continue
        for kw in variants:
            tag = name + "".join(f".{v}" for v in kw.values())
            out.update({f"{tag}.{k}": v for k, v in mod.bench(**kw).items()})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.bench")
    ap.add_argument("--out", default="results/bench.json")
    ap.add_argument("--skip-sims", action="store_true", help="only the method's hot paths")
    args = ap.parse_args(argv)
    res = dict(machine=f"{platform.machine()} cores={os.cpu_count()} backend={jax.default_backend()}",
               jax=jax.__version__, load_average_at_start=f"{os.getloadavg()[0]:.2f}")
    for name in ("branin", "hartmann"):
        res.update(bench_dataset(name))
        res.update(bench_phase2(name))
        res.update(bench_adapt(name))
    if not args.skip_sims:
        res.update(bench_sims())
    res["load_average_at_end"] = f"{os.getloadavg()[0]:.2f}"
    targets = {"branin.phase2_epoch_s": 2.0, "hartmann.phase2_epoch_s": 2.0, "branin.adapt_gains_10000_ms": 5.0,
               "hartmann.adapt_gains_10000_ms": 5.0, "branin.adapt_1024x2048_s": 0.5,
               "hartmann.adapt_1024x2048_s": 0.5}
    print(f"{'measure':44s} {'value':>14s}  target")
    for k, v in res.items():
        tgt = targets.get(k)
        mark = "" if tgt is None else (f"< {tgt}  {'ok' if v < tgt else 'MISSED'}")
        print(f"{k:44s} {v if isinstance(v, str) else f'{v:14.4g}':>14s}  {mark}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(dict(results=res, targets=targets), indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

