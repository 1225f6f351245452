"""Seed batching of meta-training: wall time of S seeds in one vmapped program against one seed.

``python -m experiments.bench_train --system branin racecar`` prints, per system, the seconds of
one training run (compile excluded: the median of ``repeats`` calls after the first) for 1 and
for S seeds, and their ratio (target: 5 seeds in at most 2.5x the time of one).  The programs
timed are those ``fit_seeds`` runs (without checkpoints), on the system's training config
with every phase's epochs scaled by ``epoch_scale`` (the two phases keep their proportion, so the
ratio is that of a full run; an epoch's cost does not depend on its index).  Robots train on a
small generated dataset: the cost of one Adam step does not depend on the number of tasks, so
the ratio does not either.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.configs import get_config
from occam_jax import dataset
from occam_jax.model import ModelConfig
from occam_jax.train import fit_seeds, n_validation_tasks
from sims import get_system

# dataset sizes (tasks, points per task) used for timing when none are given
SIZES = {"branin": (1500, 64), "hartmann": (1500, 64)}
ROBOT_SIZE = (64, 64)


def bench_dataset(system_name: str, n_tasks: int, points_per_task: int, data_dir=None, progress: bool = False):
    """(system, raw dataset dict) of ``n_tasks`` x ``points_per_task``, generated once under ``data_dir``."""
    cfg = get_config(system_name)
    system = get_system(cfg.system, **dict(cfg.system_options))
    if data_dir is None:
        data_dir = Path(tempfile.gettempdir()) / "occam_jax_bench" / f"{system_name}_{n_tasks}x{points_per_task}"
    path = dataset.generate(system, data_dir, n_tasks, points_per_task, cfg.dataset_seed,
                            min(cfg.chunk_tasks, n_tasks), progress)
    return system, dataset.load(path, system)


def _time(fn, repeats: int) -> tuple[float, float]:
    """(first call incl. compile, median of ``repeats`` further calls), seconds of wall time."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    return first, float(np.median(runs))


def seed_ratio(system_name: str, n_seeds: int = 5, n_tasks: int | None = None, points_per_task: int | None = None,
               epoch_scale: float = 0.1, repeats: int = 2, data_dir=None, progress: bool = False,
               cpu_devices: int | None = None) -> dict:
    """Wall time of training ``n_seeds`` seeds in one vmapped program vs one seed, on ``system_name``.

    On a CPU the run uses ``cpu_devices`` JAX devices (default: one per core, as ``make train``);
    when that differs from this process's count it runs in a subprocess started with
    ``XLA_FLAGS=--xla_force_host_platform_device_count``.  Returns a dict: sizes, epochs,
    devices, ``t1_s`` / ``tS_s`` (median run time, compile excluded), ``t1_first_s`` /
    ``tS_first_s`` (first call, compile included), ``ratio`` = tS_s / t1_s, ``ratio_first``
    (the same with compile) and ``target`` 2.5.
    """
    if n_seeds < 2:
        raise ValueError(f"n_seeds must be >= 2 to compare with one seed, got {n_seeds}")
    want = cpu_devices or os.cpu_count() or 1
    if jax.default_backend() == "cpu" and want != jax.device_count():
        return _in_subprocess(want, system=system_name, seeds=n_seeds, n_tasks=n_tasks,
                              points_per_task=points_per_task, epoch_scale=epoch_scale, repeats=repeats,
                              data_dir=data_dir)
    default = SIZES.get(system_name, ROBOT_SIZE)
    n_tasks, points = n_tasks or default[0], points_per_task or default[1]
    cfg = get_config(system_name)
    system, raw = bench_dataset(system_name, n_tasks, points, data_dir, progress)
    raw = {k: jnp.asarray(raw[k]) for k in ("gains", "metrics", "history", "task", "valid")}
    p1, p2 = (max(1, round(e * epoch_scale)) for e in (cfg.train.phase1_epochs, cfg.train.phase2_epochs))
    tcfg = dataclasses.replace(cfg.train, phase1_epochs=p1, phase2_epochs=p2)
    n_train = n_tasks - n_validation_tasks(n_tasks, tcfg.val_fraction)
    mcfg = ModelConfig.for_system(system, **cfg.model_sizes())
    train = lambda seeds: fit_seeds(system, mcfg, tcfg, raw, seeds, progress=False)  # noqa: E731  no checkpoint I/O
    t1_first, t1 = _time(lambda: train([0]), repeats)
    tS_first, tS = _time(lambda: train(list(range(n_seeds))), repeats)
    return dict(system=system_name, n_seeds=n_seeds, n_tasks=n_tasks, points_per_task=points,
                epochs=[p1, p2], steps_per_epoch=n_train // min(tcfg.tasks_per_step, n_train),
                devices=jax.device_count(), t1_s=t1, tS_s=tS, t1_first_s=t1_first, tS_first_s=tS_first,
                ratio=tS / t1, ratio_first=tS_first / t1_first, target=2.5)


def _in_subprocess(devices: int, **options) -> dict:
    """``seed_ratio`` run by ``python -m experiments.bench_train`` on ``devices`` forced CPU devices;
    ``options``: its command-line options by name (None = the default)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ratio.json"
        cmd = [sys.executable, "-m", "experiments.bench_train", "--cpu-devices", str(devices), "--out", str(out)]
        for name, value in options.items():
            if value is not None:
                cmd += [f"--{name.replace('_', '-')}", str(value)]
        flags = f"--xla_force_host_platform_device_count={devices} {os.environ.get('XLA_FLAGS', '')}"
        subprocess.run(cmd, check=True, env=dict(os.environ, XLA_FLAGS=flags.strip()))
        return json.loads(out.read_text())[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.bench_train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--system", nargs="+", default=["branin", "racecar"])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--n-tasks", type=int, default=None)
    ap.add_argument("--points-per-task", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=2, help="timed calls after the first (their median)")
    ap.add_argument("--data-dir", default=None, help="where the timing dataset is generated (default: a temp folder)")
    ap.add_argument("--epoch-scale", type=float, default=0.1)
    ap.add_argument("--cpu-devices", type=int, default=None, help="JAX CPU devices (default: one per core)")
    ap.add_argument("--out", default=None, help="also write the results as JSON here")
    args = ap.parse_args(argv)
    rows = []
    for name in args.system:
        r = seed_ratio(name, args.seeds, n_tasks=args.n_tasks, points_per_task=args.points_per_task,
                       epoch_scale=args.epoch_scale, repeats=args.repeats, data_dir=args.data_dir,
                       cpu_devices=args.cpu_devices)
        r.update(machine=f"{platform.machine()} cores={os.cpu_count()} backend={jax.default_backend()}",
                 load_average=f"{os.getloadavg()[0]:.2f}")
        rows.append(r)
        print(f"{name:10s} {r['n_tasks']}x{r['points_per_task']} epochs {r['epochs']}, {r['devices']} device(s): 1 seed {r['t1_s']:.2f} s, "
              f"{r['n_seeds']} seeds {r['tS_s']:.2f} s, ratio {r['ratio']:.2f} (target <= {r['target']}); "
              f"with compile {r['t1_first_s']:.1f} / {r['tS_first_s']:.1f} s")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
