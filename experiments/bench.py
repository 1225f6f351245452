"""`make bench`: speed of every hot path, printed as a table and written to results/bench.json.

Each timing is the median of several calls after two warm-up calls (compile time is reported
separately).  The bench is a list of named entries (``BENCHES``); ``--only NAME`` runs some of
them.  Batch sizes follow the backend JAX finds (``SIZES``: e.g. 8,192 robots on a GPU), and
the JSON records the devices, the backend and the sizes used.  An entry that fails is reported
in the table and the JSON and makes the exit status 1; the others still run.

Targets (2-core CPU): a 1500-task phase-2 epoch < 2 s, one adapt_gains call with 10,000
candidates < 5 ms, 1,024 robots x 2,048 candidates < 0.5 s (``_shared``: the same with one
uniform candidate set for all robots, ``SearchConfig.shared_candidates``), the race car's
1500 x 64 dataset < 120 s.  ``quadruped.eval_devices`` times a 64-robot quadruped evaluation on one
JAX CPU device and on one per core (``experiments.bench_devices``; the Makefile's device setting).
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import time
import traceback
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import occam_jax
from experiments.configs import get_config
from occam_jax import dataset
from occam_jax.model import ModelConfig, init_model, reset_priors
from occam_jax.search import SearchConfig
from occam_jax.train import make_run_epochs, prepare, trainable, training_scalers
from sims import get_system

# batch sizes per backend; "robots" = robots adapted at once, "sim_robots" = simulator batch,
# "racecar_tasks" = tasks of the race-car dataset actually generated (the 1500-task time is
# extrapolated from them on CPU)
SIZES = {
    # the quadrotor at the dataset's batch on a CPU (100 tasks x 64 points per call), so that its
    # dataset estimate is that of `make dataset`
    "cpu": dict(dataset_tasks=1500, robots=1024, sim_robots=dict(racecar=1024, quadrotor=6400, quadruped=64),
                racecar_tasks=100),
    "gpu": dict(dataset_tasks=1500, robots=8192, sim_robots=dict(racecar=8192, quadrotor=8192, quadruped=8192),
                racecar_tasks=1500),
}
SIZES["tpu"] = SIZES["gpu"]

TARGETS = {"branin.phase2_epoch_s": 2.0, "hartmann.phase2_epoch_s": 2.0, "branin.adapt_gains_10000_ms": 5.0,
           "hartmann.adapt_gains_10000_ms": 5.0, "branin.adapt_1024x2048_s": 0.5, "hartmann.adapt_1024x2048_s": 0.5,
           "racecar.dataset_1500x64_s": 120.0, "quadrotor.dataset_estimate_minutes": 10.0,
           "branin.seed_ratio.ratio": 2.5, "racecar.seed_ratio.ratio": 2.5}


def sizes() -> dict:
    return SIZES.get(jax.default_backend(), SIZES["cpu"])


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


def bench_dataset(name: str, n_tasks: int | None = None, points: int = 64) -> dict:
    system = get_system(name)
    n_tasks = n_tasks or sizes()["dataset_tasks"]
    gen = dataset.make_task_generator(system, points)
    keys = dataset.task_keys(0, 0, n_tasks)
    first, t = timeit(lambda: gen(keys), repeats=3)
    return {f"{name}.dataset_points_per_s": n_tasks * points / t, f"{name}.dataset_full_s": t,
            f"{name}.dataset_compile_s": first - t}


def bench_racecar_dataset(points: int = 64, baseline: bool = False) -> dict:
    """The race car's dataset program as ``make dataset`` runs it (pooled lanes,
    ``RaceCar.run_points``; one call per chunk of the config's ``chunk_tasks`` on CPU, one call
    for everything elsewhere) on ``racecar_tasks`` tasks, extrapolated to 1500 tasks; with
    ``baseline`` also the plain vmapped recipe."""
    system = get_system("racecar")
    n = sizes()["racecar_tasks"]
    chunk = min(n, get_config("racecar").chunk_tasks) if jax.default_backend() == "cpu" else n
    calls = [dataset.task_keys(0, s, s + chunk) for s in range(0, n - chunk + 1, chunk)]
    out = {"racecar.dataset_tasks_timed": chunk * len(calls), "racecar.dataset_tasks_per_call": chunk}
    programs = [("", dataset.make_task_generator(system, points))]
    if baseline:
        programs.append(("_vmapped", jax.jit(dataset.make_points(_WithoutRunPoints(system), points))))
    for tag, gen in programs:
        t0 = time.perf_counter()
        jax.block_until_ready(gen(calls[0]))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        for keys in calls:
            jax.block_until_ready(gen(keys))
        t = time.perf_counter() - t0
        out[f"racecar.dataset{tag}_1500x64_s"] = t * 1500 / (chunk * len(calls))
        out[f"racecar.dataset{tag}_compile_s"] = first - t / len(calls)
    return out


class _WithoutRunPoints:
    """A system seen without its ``run_points`` (the plain vmapped dataset recipe)."""

    def __init__(self, system):
        self._system = system

    def __getattr__(self, name):
        if name == "run_points":
            raise AttributeError(name)
        return getattr(self._system, name)


def _model(name: str, n_tasks: int = 1500, points: int = 64):
    cfg = get_config(name)
    system = get_system(name)
    data = dataset.make_task_generator(system, points)(dataset.task_keys(0, 0, n_tasks))
    data = jax.tree.map(np.asarray, data)
    scalers = training_scalers(system, data, cfg.train.val_fraction)
    model = init_model(ModelConfig.for_system(system, **cfg.model_sizes()), scalers, jax.random.PRNGKey(0))
    return cfg, system, data, model


def bench_phase2(name: str) -> dict:
    cfg, system, data, model = _model(name, n_tasks=sizes()["dataset_tasks"])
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
    n_robots = sizes()["robots"]
    obss = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_robots,) + x.shape), obs)
    keys = jax.random.split(jax.random.PRNGKey(1), n_robots)
    for tag, shared in (("", False), ("_shared", True)):  # shared: one uniform candidate set for all robots
        cfg = occam_jax.AdaptConfig(search=SearchConfig(n_samples=2048, shared_candidates=shared))
        state = occam_jax.init_adapt_state(model, config=cfg)
        states = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_robots,) + x.shape), state)
        batched = jax.jit(jax.vmap(lambda s, o, k: occam_jax.adapt_gains(model, s, o, k, cfg)[0]))
        first, t = timeit(lambda: batched(states, obss, keys), repeats=3)
        out[f"{name}.adapt_{n_robots}x2048{tag}_s"] = t
        out[f"{name}.adapt_{n_robots}{tag}_robots_per_s"] = n_robots / t
    return out


def bench_adapt_parts(name: str) -> dict:
    """Where the batched adapt_gains time goes: candidate draws, the basis network alone, and
    network + predictive moments (the score), each vmapped over ``robots`` x 2,048 candidates."""
    from occam_jax import search

    _, system, _, model = _model(name, n_tasks=20, points=8)
    sc = SearchConfig(n_samples=2048)
    n_robots = sizes()["robots"]
    g = model.config.gain_dim
    empty = jnp.zeros((0,))
    prev, prev_ok = jnp.zeros((sc.n_previous, g)), jnp.zeros((sc.n_previous,), bool)
    keys = jax.random.split(jax.random.PRNGKey(1), n_robots)
    state = occam_jax.init_adapt_state(model, config=occam_jax.AdaptConfig(search=sc))
    beliefs = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_robots,) + x.shape), state.belief)
    hyper = sc.hyper()
    cand = jax.jit(jax.vmap(lambda k: search.candidates(k, g, prev, prev_ok, sc)[0]))
    pts = cand(keys)
    phi = jax.jit(jax.vmap(lambda p: model.phi_unit(p, empty, empty)))
    score = jax.jit(jax.vmap(lambda b, p: search._score(model, b, empty, empty, 0.0, p, hyper)[0]))
    out = {}
    for label, f in (("candidates", lambda: cand(keys)), ("network", lambda: phi(pts)),
                     ("score", lambda: score(beliefs, pts))):
        out[f"{name}.adapt_{n_robots}x2048_{label}_s"] = timeit(f, repeats=3)[1]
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
            res = mod.bench(n_robots=sizes()["sim_robots"][name], **kw)
            out.update({f"{tag}.{k}": v for k, v in res.items()})
    return out


# (name, function) pairs run in order; a function returns {measure: value}
BENCHES = [
    ("branin.dataset", lambda a: bench_dataset("branin")),
    ("branin.phase2", lambda a: bench_phase2("branin")),
    ("branin.adapt", lambda a: bench_adapt("branin")),
    ("branin.adapt_parts", lambda a: bench_adapt_parts("branin")),
    ("hartmann.dataset", lambda a: bench_dataset("hartmann")),
    ("hartmann.phase2", lambda a: bench_phase2("hartmann")),
    ("hartmann.adapt", lambda a: bench_adapt("hartmann")),
    ("hartmann.adapt_parts", lambda a: bench_adapt_parts("hartmann")),
    ("racecar.dataset", lambda a: bench_racecar_dataset(baseline=a.baselines)),
    ("sims", lambda a: {} if a.skip_sims else bench_sims()),
    ("evaluate.compiles", lambda a: _lazy("experiments.bench_compile", "compile_counts")()),
    ("branin.seed_ratio", lambda a: _lazy("experiments.bench_train", "seed_ratio")("branin")),
    ("racecar.seed_ratio", lambda a: _lazy("experiments.bench_train", "seed_ratio")("racecar")),
    ("quadruped.eval_devices", lambda a: _lazy("experiments.bench_devices", "eval_devices")("quadruped")),
]
# entries whose own keys do not name their system: their results are filed under the entry's name
PREFIXED = ("evaluate.compiles", "branin.seed_ratio", "racecar.seed_ratio", "quadruped.eval_devices")


def _lazy(module: str, name: str):
    """``module.name``, imported when its entry runs (so ``--only`` skips its imports)."""
    import importlib

    return getattr(importlib.import_module(module), name)


def machine() -> dict:
    from experiments.run import commit_label

    devs = jax.devices()
    return dict(machine=f"{platform.machine()} cores={os.cpu_count()}", commit=commit_label(),
                backend=jax.default_backend(),
                devices=[str(d) for d in devs], device_kind=devs[0].device_kind, device_count=len(devs),
                process_count=jax.process_count(), jax=jax.__version__, sizes=sizes())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.bench")
    ap.add_argument("--out", default="results/bench.json")
    ap.add_argument("--skip-sims", action="store_true", help="only the method's hot paths")
    ap.add_argument("--only", nargs="+", metavar="NAME",
                    help=f"run only these entries (prefixes allowed): {', '.join(n for n, _ in BENCHES)}")
    ap.add_argument("--baselines", action="store_true",
                    help="also time the slower reference programs (the race car's plain vmapped dataset recipe)")
    args = ap.parse_args(argv)
    chosen = [(n, f) for n, f in BENCHES if not args.only or any(n.startswith(o) for o in args.only)]
    if not chosen:
        ap.error(f"--only matches no entry; entries: {', '.join(n for n, _ in BENCHES)}")
    info = machine()
    res = dict(load_average_at_start=f"{os.getloadavg()[0]:.2f}")
    errors = {}
    for name, fn in chosen:
        t0 = time.perf_counter()
        try:
            out = fn(args)
            res.update({f"{name}.{k}": v for k, v in out.items()} if name in PREFIXED else out)
        except Exception as err:  # report and go on with the other entries
            errors[name] = f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
            traceback.print_exc()
        res[f"{name}.bench_wall_s"] = time.perf_counter() - t0
    res["load_average_at_end"] = f"{os.getloadavg()[0]:.2f}"
    print(f"backend {info['backend']} ({info['device_kind']} x {info['device_count']}), jax {info['jax']}")
    print(f"{'measure':48s} {'value':>14s}  target")
    for k, v in res.items():
        tgt = TARGETS.get(k)
        mark = "" if tgt is None else (f"< {tgt}  {'ok' if v < tgt else 'MISSED'}")
        shown = f"{v:14.4g}" if isinstance(v, (int, float)) else str(v)
        print(f"{k:48s} {shown:>14s}  {mark}")
    for name, msg in errors.items():
        print(f"{name:48s} {'FAILED':>14s}  {msg}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(dict(info=info, results=res, targets=TARGETS, errors=errors), indent=1))
    print(f"wrote {args.out}")
    return 1 if errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
