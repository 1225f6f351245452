"""Evaluation on one JAX CPU device against one per core: the speed-up of the Makefile's device setting.

``python -m experiments.bench_devices [--system quadruped] [--robots 64] [--trials 4]`` times
:func:`occam_jax.evaluate.evaluate` of the nominal gains and of an (untrained) OCCAM adapter on the
first ``--robots`` runs of the system's in-distribution test set, once in a subprocess on one forced
CPU device and once on ``--devices`` (default: one per core).  Each timing is the median of the calls
after the first (compile excluded).  `make bench` runs it as ``<system>.eval_devices``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np


def _time_here(system_name: str, n_robots: int, n_trials: int, repeats: int) -> dict:
    """Median wall time of each adapter's evaluation in this process (its device count)."""
    from experiments import run
    from experiments.configs import get_config
    from occam_jax import adapters
    from occam_jax.evaluate import evaluate
    from occam_jax.model import ModelConfig, Scalers, init_model

    cfg = get_config(system_name, protocol="paper")
    system = run.system_of(cfg)
    params, tasks = run.test_set(cfg, system)
    params, tasks = params[:n_robots], jax.tree.map(lambda x: x[:n_robots], tasks)
    mcfg = ModelConfig.for_system(system, **cfg.model_sizes())
    lo, hi = np.asarray(system.gains.low, np.float32), np.asarray(system.gains.high, np.float32)
    M, D = len(system.metric_names), system.history_dim
    scalers = Scalers(lo, hi, np.zeros(M, np.float32), np.ones(M, np.float32), np.zeros(D, np.float32),
                      np.ones(D, np.float32), np.zeros((), np.float32), np.ones((), np.float32))
    model = init_model(mcfg, scalers, jax.random.PRNGKey(0))  # untrained: the timing is the simulation's
    out = dict(devices=jax.device_count(), runs=int(params.shape[0]), trials=n_trials)
    for name, adapter in (("nominal", adapters.nominal(system)), ("occam", adapters.occam(model, cfg.search))):
        times = []
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            ep = evaluate(system, adapter, params, tasks, [0], n_trials, progress=False)
            times.append(time.perf_counter() - t0)
        out[f"{name}_s"] = float(np.median(times[1:]))
        out[f"{name}_crash_fraction"] = float(np.asarray(ep.crashed).any(-1).mean())
    return out


def _in_subprocess(devices: int, **options) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "t.json"
        cmd = [sys.executable, "-m", "experiments.bench_devices", "--here", "--out", str(path)]
        for name, value in options.items():
            cmd += [f"--{name.replace('_', '-')}", str(value)]
        flags = f"--xla_force_host_platform_device_count={devices} {os.environ.get('XLA_FLAGS', '')}"
        subprocess.run(cmd, check=True, env=dict(os.environ, XLA_FLAGS=flags.strip()))
        return json.loads(path.read_text())


def eval_devices(system: str = "quadruped", robots: int = 64, trials: int = 4, repeats: int = 2,
                 devices: int | None = None) -> dict:
    """One device against ``devices`` (default one per core): each adapter's time and the ratio."""
    n = devices or os.cpu_count() or 1
    opts = dict(system=system, robots=robots, trials=trials, repeats=repeats)
    one, many = _in_subprocess(1, **opts), _in_subprocess(n, **opts)
    out = dict(devices=n, runs=one["runs"], trials=trials)
    for name in ("nominal", "occam"):
        out[f"{name}_1_device_s"], out[f"{name}_{n}_devices_s"] = one[f"{name}_s"], many[f"{name}_s"]
        out[f"{name}_ratio"] = one[f"{name}_s"] / many[f"{name}_s"]
        out[f"{name}_same_crashes"] = one[f"{name}_crash_fraction"] == many[f"{name}_crash_fraction"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.bench_devices", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--system", default="quadruped")
    ap.add_argument("--robots", type=int, default=64)
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2, help="timed calls after the first (their median)")
    ap.add_argument("--devices", type=int, default=None, help="the many-device count (default: one per core)")
    ap.add_argument("--here", action="store_true", help="time in this process only (its device count)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.here:
        res = _time_here(args.system, args.robots, args.trials, args.repeats)
    else:
        res = eval_devices(args.system, args.robots, args.trials, args.repeats, args.devices)
    print(json.dumps(res, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
