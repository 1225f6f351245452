"""Meta-training datasets: N tasks (one theta each) x B points of (gains, context, metrics).

Per point: a random training task, a random initial gain run for one segment (this produces
the history context), then a random test gain run from where that segment ended; its raw
metrics are recorded.  Points whose initial segment crashed are kept with ``valid=False``
(static shapes); training ignores them.

Generation is one jitted, vmapped program per chunk of tasks, sharded over devices; chunks are
written as ``chunk_XXXXX.npz`` so an interrupted run resumes where it stopped, and are merged
into ``dataset.npz`` at the end.

Arrays (``N`` tasks, ``B`` points):
  params (N, P), gains (N, B, G) raw, metrics (N, B, M) raw (not inverted),
  history (N, B, H, D) raw, task (N, B, T) raw, valid (N, B) bool.
"""
from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from occam_jax.sharding import map_sharded
from occam_jax.system import System

FIELDS = ("params", "gains", "metrics", "history", "task", "valid")


def make_task_generator(system: System, points_per_task: int):
    """Returns a jitted fn(keys (n,2)) -> dict of arrays for n tasks."""

    def point(params, key):
        k_task, k_init, k_g0, k_g1, k_s0, k_s1 = jax.random.split(key, 6)
        task = system.sample_task(k_task)
        state = system.init_state(params, task, k_init)
        g0 = system.sample_gains(k_g0)
        g1 = system.sample_gains(k_g1)
        first = system.run_initial(params, g0, task, state, k_s0)
        second = system.run_segment(params, g1, task, first.state, k_s1)
        return dict(
            gains=g1,
            metrics=second.metrics,
            history=first.context.history,
            task=first.context.task,
            valid=~first.crashed & jnp.all(jnp.isfinite(second.metrics)),
        )

    def one_task(key):
        k_theta, k_points = jax.random.split(key)
        params = system.params.sample_train(k_theta)
        points = jax.vmap(point, in_axes=(None, 0))(params, jax.random.split(k_points, points_per_task))
        return dict(params=params, **points)

    return jax.jit(jax.vmap(one_task))


def generate(system: System, out_dir, n_tasks: int, points_per_task: int, seed: int, chunk_tasks: int = 100,
             progress: bool = True) -> Path:
    """Generate (or resume) a dataset under ``out_dir``; returns the path of ``dataset.npz``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    final = out_dir / "dataset.npz"
    meta = dict(system=system.name, n_tasks=n_tasks, points_per_task=points_per_task, seed=seed)
    if final.exists():
        found = read_meta(out_dir)
        if found == meta:
            return final
        raise ValueError(f"{final} exists with different settings {found}; remove it or use another folder")
    chunk_dir = out_dir / "chunks"
    chunk_dir.mkdir(exist_ok=True)
    meta_file = chunk_dir / "meta.json"
    if meta_file.exists() and json.loads(meta_file.read_text()) != meta:
        raise ValueError(f"{chunk_dir} holds chunks of a different dataset ({meta_file.read_text()}); remove it")
    meta_file.write_text(json.dumps(meta))

    gen = make_task_generator(system, points_per_task)
    keys = jax.random.split(jax.random.PRNGKey(seed), n_tasks)
    starts = list(range(0, n_tasks, chunk_tasks))
    bar = _progress(len(starts), f"dataset {system.name}", progress)
    for start in starts:
        path = chunk_dir / f"chunk_{start:06d}.npz"
        if not _readable(path):
            arrays = map_sharded(gen, keys[start : start + chunk_tasks])
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, **arrays)
            os.replace(tmp, path)  # atomic: a chunk is either complete or absent
        bar.update(1)
    bar.close()
    parts = [dict(np.load(chunk_dir / f"chunk_{s:06d}.npz")) for s in starts]
    merged = {k: np.concatenate([p[k] for p in parts]) for k in FIELDS}
    tmp = out_dir / "dataset.tmp.npz"
    np.savez(tmp, **merged)
    os.replace(tmp, final)
    (out_dir / "dataset.json").write_text(json.dumps(meta))
    return final


def read_meta(out_dir) -> dict:
    path = Path(out_dir) / "dataset.json"
    if not path.exists():
        return {}
    return json.loads(path.read_text())


def load(path, system: System) -> dict:
    """Load a dataset file and check it against ``system``; clear errors for missing/corrupt files."""
    path = Path(path)
    if path.is_dir():
        path = path / "dataset.npz"
    if not path.exists():
        raise FileNotFoundError(f"dataset not found: {path} (run `make dataset SYSTEM={system.name}` first)")
    try:
        with np.load(path) as f:
            data = {k: f[k] for k in FIELDS}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as err:
        raise ValueError(f"dataset {path} is corrupt or unreadable ({err}); delete it and regenerate") from err
    except KeyError as err:
        raise ValueError(f"dataset {path} lacks field {err}; expected {FIELDS}") from err
    validate(data, system, str(path))
    return data


def validate(data: dict, system: System, where: str = "dataset") -> None:
    N, B = data["gains"].shape[:2]
    expect = dict(
        params=(N, system.params.dim),
        gains=(N, B, system.n_gains),
        metrics=(N, B, system.n_metrics),
        history=(N, B, system.history_length, system.history_dim),
        task=(N, B, system.task_dim),
        valid=(N, B),
    )
    for k, shape in expect.items():
        if data[k].shape != shape:
            raise ValueError(f"{where}: field {k!r} has shape {data[k].shape}, expected {shape} for {system.name}")
    good = data["valid"]
    for k in ("gains", "metrics", "history", "task"):
        if not np.all(np.isfinite(data[k][good])):
            raise ValueError(f"{where}: field {k!r} has NaN/inf in points marked valid")
    if good.mean() < 0.05:
        raise ValueError(f"{where}: only {good.mean():.1%} of points are valid (initial segment survived); "
                         "check the system's gain box and task distribution")


def _readable(path: Path) -> bool:
    if not path.exists():
        return False
    try:
        with np.load(path) as f:
            return all(k in f for k in FIELDS)
    except Exception:  # a chunk torn by an interruption: regenerate it
        return False


def _progress(total: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, unit="chunk")
