"""Meta-training datasets: N tasks (one theta each) x B points of (gains, context, metrics).

Per point: a random training task, a random initial gain run for one segment (this produces
the history context), then a random test gain run from where that segment ended; its raw
metrics are recorded.  Points whose initial segment crashed are kept with ``valid=False``
(static shapes); training ignores them.

Keys: task ``i`` draws everything from ``fold_in(PRNGKey(seed), i)``, so the first N tasks of
a larger dataset are exactly a smaller dataset of N tasks.

Generation runs in chunks of tasks.  Each chunk is one jitted program with its task axis split
over every device of every process (``occam_jax.sharding``; each device simulates its own
rows, ``shard_map``), padded to one size so it compiles once.  In a multi-process run
(``occam_jax.distributed``) process 0 decides which chunks are missing, every process computes
its rows, **process 0 gathers** the chunk and writes it; the others wait at a barrier.  A
chunk is written atomically as ``chunks/chunk_XXXXXX.npz``, so an interrupted run resumes where
it stopped; the chunks are merged into ``dataset.npz`` at the end.  ``chunks/meta.json`` records
the chunk size, and a resumed run keeps the size its folder was started with (whatever
``chunk_tasks`` it is given), so chunks of two sizes are never mixed; the merge checks that every
chunk holds exactly its tasks.

Fingerprint: a hash of what made the dataset (the point recipe version, the system's name and
all its options, N, B and the seed), recorded in ``dataset.json`` and ``chunks/meta.json``.
A folder whose recorded fingerprint differs from the requested one raises
:class:`StaleOutputError` (one line: the folder and the fix, ``--fresh``) instead of being
reused or mixed.  A complete ``dataset.npz`` whose ``dataset.json`` is missing (killed between
the two writes) is healed: it is rebuilt from its chunks, whose fingerprint is checked.

A system may offer ``run_points(params, gains0, gains1, tasks, states, keys0, keys1)`` (leading
axis J on every argument) returning ``dict(history, task, crashed, metrics)`` equal to running
``run_initial`` then ``run_segment`` per row; generation then uses it (the race car does, to keep
its vmapped lanes busy).

Arrays (``N`` tasks, ``B`` points):
  params (N, P), gains (N, B, G) raw, metrics (N, B, M) raw (not inverted),
  history (N, B, H, D) raw, task (N, B, T) raw, valid (N, B) bool.
"""
from __future__ import annotations

import hashlib
import json
import os
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from occam_jax import distributed
from occam_jax.sharding import map_sharded, padded_size, per_device
from occam_jax.system import System, kept_fields

try:  # one stale-output error type for every stage, where the checkpoint module defines it
    from occam_jax.checkpoint import StaleOutputError
except ImportError:  # pragma: no cover - depends on the checkpoint module's version
    class StaleOutputError(ValueError):
        """A folder holds output made from other inputs; rerun with ``--fresh``."""

FIELDS = ("params", "gains", "metrics", "history", "task", "valid")
RECIPE = 2  # version of the point recipe and key scheme; part of the fingerprint


# -- fingerprints ---------------------------------------------------------------------------
def _spec_value(value):
    """A NamedTuple option as the list of its :func:`~occam_jax.system.kept_fields`' values, each field
    added later (kept only off its default) as a ``{name: value}`` entry, so that two such fields set to
    the same value cannot give the same list; any other value unchanged."""
    if isinstance(value, tuple) and hasattr(value, "_fields"):
        later = getattr(value, "_later_fields", ())
        return [{k: v} if k in later else v for k, v in kept_fields(value).items()]
    return value


def system_spec(system: System) -> dict:
    """Every option of a system (:func:`~occam_jax.system.kept_fields`), as plain JSON values."""
    options = {k: _spec_value(v) for k, v in kept_fields(system).items()}
    return json.loads(json.dumps(options, sort_keys=True, default=repr))


def spec(system: System, n_tasks: int, points_per_task: int, seed: int) -> dict:
    """What makes a dataset (hashed into its fingerprint)."""
    return dict(recipe=RECIPE, system=system.name, options=system_spec(system), n_tasks=int(n_tasks),
                points_per_task=int(points_per_task), seed=int(seed))


def make_fingerprint(system: System, n_tasks: int, points_per_task: int, seed: int) -> str:
    """The fingerprint a dataset made with these settings records (16 hex digits)."""
    text = json.dumps(spec(system, n_tasks, points_per_task, seed), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def fingerprint(path) -> str:
    """The fingerprint recorded with the dataset at ``path`` (its folder or ``dataset.npz``)."""
    folder = _folder(path)
    meta = read_meta(folder)
    if not meta:
        raise FileNotFoundError(f"no dataset.json in {folder} (run the dataset stage to make or heal it)")
    if "fingerprint" not in meta:
        raise StaleOutputError(f"{folder} was made without a fingerprint; rerun the dataset stage with --fresh")
    return meta["fingerprint"]


def read_meta(out_dir) -> dict:
    path = _folder(out_dir) / "dataset.json"
    if not path.exists():
        return {}
    return json.loads(path.read_text())


def _folder(path) -> Path:
    path = Path(path)
    return path.parent if path.suffix == ".npz" else path


# -- generation -----------------------------------------------------------------------------
def task_keys(seed: int, start: int, stop: int) -> np.ndarray:
    """(stop - start, 2) uint32 keys of tasks start .. stop-1: ``fold_in(PRNGKey(seed), i)``."""
    return np.asarray(_fold_in(jax.random.PRNGKey(seed), np.arange(start, stop, dtype=np.uint32)))


_fold_in = jax.jit(jax.vmap(jax.random.fold_in, in_axes=(None, 0)))


def _run_points_vmapped(system: System, params, g0, g1, tasks, states, k0, k1) -> dict:
    def one(p, a, b, task, state, ka, kb):
        first = system.run_initial(p, a, task, state, ka)
        second = system.run_segment(p, b, task, first.state, kb)
        return dict(history=first.context.history, task=first.context.task, crashed=first.crashed,
                    metrics=second.metrics)

    return jax.vmap(one)(params, g0, g1, tasks, states, k0, k1)


def make_points(system: System, points_per_task: int):
    """fn(keys (n, 2)) -> dict of arrays for n tasks (not jitted; one device's work)."""
    run_points = getattr(system, "run_points", None) or (lambda *a: _run_points_vmapped(system, *a))

    def draw(params, key):
        k_task, k_init, k_g0, k_g1, k_s0, k_s1 = jax.random.split(key, 6)
        task = system.sample_task(k_task)
        return dict(params=params, task=task, state=system.init_state(params, task, k_init),
                    g0=system.sample_gains(k_g0), g1=system.sample_gains(k_g1), k0=k_s0, k1=k_s1)

    def one_task(key):
        k_theta, k_points = jax.random.split(key)
        params = system.params.sample_train(k_theta)
        return jax.vmap(draw, in_axes=(None, 0))(params, jax.random.split(k_points, points_per_task))

    def fn(keys):
        n = keys.shape[0]
        d = jax.vmap(one_task)(keys)
        flat = jax.tree.map(lambda x: x.reshape((n * points_per_task,) + x.shape[2:]), d)
        out = run_points(flat["params"], flat["g0"], flat["g1"], flat["task"], flat["state"], flat["k0"], flat["k1"])
        out = jax.tree.map(lambda x: x.reshape((n, points_per_task) + x.shape[1:]), out)
        valid = ~out["crashed"] & jnp.all(jnp.isfinite(out["metrics"]), axis=-1)
        return dict(params=d["params"][:, 0], gains=d["g1"], metrics=out["metrics"], history=out["history"],
                    task=out["task"], valid=valid)

    return fn


_GENERATORS: dict = {}  # (system, points_per_task, devices) -> jitted generator


def make_task_generator(system: System, points_per_task: int):
    """Returns a jitted fn(keys (n, 2)) -> dict of arrays for n tasks; the task axis is split
    over all devices (n a multiple of ``jax.device_count()``), each device computing its rows.
    Cached per (system, points_per_task), so resuming or regenerating compiles once."""
    cache_key = (system, points_per_task, tuple(d.id for d in jax.devices()))
    try:
        if cache_key in _GENERATORS:
            return _GENERATORS[cache_key]
    except TypeError:  # an unhashable system: no cache
        return _make_task_generator(system, points_per_task)
    _GENERATORS[cache_key] = fn = _make_task_generator(system, points_per_task)
    return fn


def _make_task_generator(system: System, points_per_task: int):
    return per_device(jax.jit(make_points(system, points_per_task)))


def _chunk_size_found(chunk_dir: Path, n_tasks: int) -> int | None:
    """The chunk size of a folder whose meta.json predates the record: the task count of its first
    chunk (or of the gap between its first two); None without a readable chunk."""
    starts = sorted(int(p.stem.split("_")[1]) for p in chunk_dir.glob("chunk_[0-9]*.npz") if ".tmp" not in p.name)
    if len(starts) >= 2 and starts[0] == 0:
        return starts[1]
    for start in starts:
        path = chunk_dir / f"chunk_{start:06d}.npz"
        if _readable(path):
            with np.load(path) as f:
                k = int(f["params"].shape[0])
            return k if start + k < n_tasks else None  # the last chunk may be short: no size to read
    return None


def _plan(out_dir: Path, fp: str, meta: dict, n_tasks: int, chunk_tasks: int) -> dict:
    """Process 0's look at the folder: {"done"} / {"error": msg} / {"todo": missing chunk starts,
    "chunk_tasks": the folder's chunk size}."""
    final = out_dir / "dataset.npz"
    chunk_dir = out_dir / "chunks"
    meta_file = chunk_dir / "meta.json"
    found = read_meta(out_dir)
    if final.exists() and found:
        if found.get("fingerprint") == fp:
            return dict(done=True)
        return dict(error=f"{out_dir} holds a dataset made with other settings ({_describe(found)}); "
                          "rerun with --fresh to regenerate it")
    chunk_meta = json.loads(meta_file.read_text()) if meta_file.exists() else None
    if chunk_meta is not None and chunk_meta.get("fingerprint") != fp:
        return dict(error=f"{chunk_dir} holds chunks of a dataset made with other settings "
                          f"({_describe(chunk_meta)}); rerun with --fresh to regenerate it")
    if final.exists() and chunk_meta is None:
        return dict(error=f"{final} has no dataset.json and no chunks to heal it from; rerun with --fresh")
    chunk_dir.mkdir(parents=True, exist_ok=True)
    if chunk_meta is None:
        meta_file.write_text(json.dumps(dict(meta, chunk_tasks=chunk_tasks)))
    else:
        chunk_tasks = chunk_meta.get("chunk_tasks") or _chunk_size_found(chunk_dir, n_tasks) or chunk_tasks
    starts = range(0, n_tasks, chunk_tasks)
    return dict(todo=[s for s in starts if not _readable(chunk_dir / f"chunk_{s:06d}.npz")], chunk_tasks=chunk_tasks)


def _describe(meta: dict) -> str:
    keys = ("system", "n_tasks", "points_per_task", "seed", "fingerprint")
    return ", ".join(f"{k}={meta.get(k)}" for k in keys if k in meta) or "no fingerprint"


def generate(system: System, out_dir, n_tasks: int, points_per_task: int, seed: int, chunk_tasks: int = 100,
             progress: bool = True) -> Path:
    """Generate (or resume, or heal) a dataset under ``out_dir``; returns the path of ``dataset.npz``.

    Raises StaleOutputError if the folder holds a dataset (or chunks) of other settings.  In a
    multi-process run every process calls this with the same arguments; process 0 writes.
    """
    if n_tasks < 1 or points_per_task < 1 or chunk_tasks < 1:
        raise ValueError(f"n_tasks, points_per_task and chunk_tasks must be >= 1, got "
                         f"{n_tasks}, {points_per_task}, {chunk_tasks}")
    out_dir = Path(out_dir)
    final = out_dir / "dataset.npz"
    fp = make_fingerprint(system, n_tasks, points_per_task, seed)
    meta = dict(spec(system, n_tasks, points_per_task, seed), fingerprint=fp)
    if distributed.is_main():
        out_dir.mkdir(parents=True, exist_ok=True)
        plan = _plan(out_dir, fp, meta, n_tasks, chunk_tasks)
    else:
        plan = None
    plan = distributed.broadcast(plan)
    if "error" in plan:
        raise StaleOutputError(plan["error"])
    if plan.get("done"):
        return final
    chunk_tasks = int(plan["chunk_tasks"])
    starts = list(range(0, n_tasks, chunk_tasks))

    chunk_dir = out_dir / "chunks"
    gen = make_task_generator(system, points_per_task)
    size = padded_size(min(chunk_tasks, n_tasks))
    bar = _progress(len(starts), f"dataset {system.name}", progress and distributed.is_main())
    bar.update(len(starts) - len(plan["todo"]))
    for start in plan["todo"]:
        arrays = map_sharded(gen, task_keys(seed, start, min(start + chunk_tasks, n_tasks)), size=size)
        if distributed.is_main():
            path = chunk_dir / f"chunk_{start:06d}.npz"
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, **arrays)
            os.replace(tmp, path)  # atomic: a chunk is either complete or absent
        bar.update(1)
    bar.close()
    if distributed.is_main():
        parts = [dict(np.load(chunk_dir / f"chunk_{s:06d}.npz")) for s in starts]
        for start, part in zip(starts, parts):
            want = min(start + chunk_tasks, n_tasks) - start
            if part["params"].shape[0] != want:
                raise StaleOutputError(f"{chunk_dir / f'chunk_{start:06d}.npz'} holds {part['params'].shape[0]} "
                                       f"tasks where {want} belong; rerun with --fresh to regenerate the dataset")
        merged = {k: np.concatenate([p[k] for p in parts]) for k in FIELDS}
        tmp = out_dir / "dataset.tmp.npz"
        np.savez(tmp, **merged)
        os.replace(tmp, final)
        tmp = out_dir / "dataset.tmp.json"
        tmp.write_text(json.dumps(meta))
        os.replace(tmp, out_dir / "dataset.json")
    distributed.barrier("occam_jax.dataset.generate")
    return final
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
