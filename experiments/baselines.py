"""Meta-training of the comparison baselines (Reptile; F-PACOH on gain-only systems) for the pipeline.

``python -m experiments.run train-baselines --system NAME`` trains, for every training seed of
the config in one vmapped program per method (the seed axis split over the CPU devices, as OCCAM's
training splits it), on the same training split and scalers as OCCAM, and saves
``<results>/<system>/models/seed_<k>/{reptile,fpacoh}``.  Each saved model records a fingerprint
of the dataset and the method's config; a model whose fingerprint matches is not retrained.  The
eval stage adds a table row for every baseline whose models exist.
"""
from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occam_jax import checkpoint, dataset, sharding
from occam_jax.baselines.fpacoh import FPACOHConfig, f_pacoh, make_fpacoh_train
from occam_jax.baselines.reptile import PAPER_SIZES, ReptileConfig, make_reptile_train, reptile, reptile_model_config
from occam_jax.model import Scalers
from occam_jax.train import TrainData, prepare, raw_fields, split_tasks, training_scalers


class Baseline(NamedTuple):
    """A meta-trained baseline: its table row, folder, jitted ``train(key, data, scalers) -> (model,
    losses)``, the config that defines it, and ``adapter(model, cfg) -> Adapter``."""

    row: str
    folder: str
    train: Callable
    config: object
    adapter: Callable


def baselines(cfg, system) -> dict[str, Baseline]:
    """The baselines that apply to ``system`` under experiment config ``cfg``."""
    out = {}
    if system.name in PAPER_SIZES:
        rc = ReptileConfig.for_system(system.name, **dict(cfg.reptile))
        out["reptile"] = Baseline(
            "Reptile", "reptile", make_reptile_train(rc, reptile_model_config(system), with_losses=True), rc,
            lambda model, c: reptile(model, c.search, c.n_trials, guaranteed=system.is_robot))
    if system.history_length * system.history_dim == 0 and system.task_dim == 0:
        fc = FPACOHConfig.for_system(system, **dict(cfg.fpacoh))
        out["fpacoh"] = Baseline("F-PACOH", "fpacoh", make_fpacoh_train(fc), fc,
                                 lambda model, c: f_pacoh(model, c.n_trials, c.search_for("F-PACOH")))
    return out


def training_split(cfg, system, root: Path) -> tuple[TrainData, Scalers]:
    """OCCAM's training split of the dataset under ``root`` and the scalers fitted on it."""
    raw = raw_fields(dataset.load(root / "dataset", system))
    raw = {k: jnp.asarray(v) for k, v in raw.items()}
    scalers = training_scalers(system, raw, cfg.train.val_fraction)
    train, _ = split_tasks(prepare(system, raw, scalers), cfg.train.val_fraction)
    return train, scalers


def train_seeds(b: Baseline, seeds, data: TrainData, scalers: Scalers):
    """``b``'s (models, losses) for every seed, each leaf with a leading seed axis (host numpy).

    The seeds are split over every device (``occam_jax.sharding``: padded to a multiple of the
    device count by repeating the last seed; each device trains its own seeds with the data
    replicated); on one device this is ``jax.vmap(b.train)``.  As in OCCAM's training, the last bits
    can depend on how many seeds one device holds (XLA's CPU kernels round differently at another
    batch size), so a run on another device count may give other models."""
    keys = np.stack([np.asarray(jax.random.PRNGKey(int(s))) for s in seeds])
    return sharding.map_sharded(_seed_batched(b.train), keys, shared=(data, scalers))


@functools.cache
def _seed_batched(train: Callable) -> Callable:
    """jit(fn((data, scalers), keys (S, 2)) -> train vmapped over the keys); one object per ``train``."""
    vmapped = jax.vmap(train, in_axes=(0, None, None))
    return jax.jit(lambda shared, keys: vmapped(keys, *shared))


def _fingerprint(cfg, root: Path, b: Baseline) -> str:
    from experiments.run import fingerprint  # the pipeline's hash (run imports this module)

    return fingerprint(dataset.fingerprint(root / "dataset"), cfg.train.val_fraction, b.config)


def template(b: Baseline, system):
    """The structure of ``b``'s trained model (shapes only: traced on a 2 x 4 dummy dataset, not run)."""
    G, M, T, HD = system.n_gains, system.n_metrics, system.task_dim, system.history_length * system.history_dim
    f32 = lambda *s: jax.ShapeDtypeStruct(s, jnp.float32)  # noqa: E731
    data = TrainData(gains=f32(2, 4, G), task=f32(2, 4, T), history=f32(2, 4, HD), y=f32(2, 4, M),
                     valid=jax.ShapeDtypeStruct((2, 4), jnp.bool_))
    D = system.history_dim
    scalers = Scalers(f32(G), f32(G), f32(M), f32(M), f32(D), f32(D), f32(), f32())
    return jax.eval_shape(b.train, jax.random.PRNGKey(0), data, scalers)[0]


def stage_train_baselines(cfg, root: Path, system, model_dir: Callable) -> list[Path]:
    """Train every applicable baseline for every training seed; skip those already saved.

    ``model_dir(root, seed, folder)`` names a seed's model folder (the pipeline's layout)."""
    todo = baselines(cfg, system)
    if not todo:
        print(f"[baselines] {system.name}: no meta-trained baseline applies")
        return []
    data = scalers = None
    outs = []
    for b in todo.values():
        fp = _fingerprint(cfg, root, b)
        dirs = [model_dir(root, seed, b.folder) for seed in cfg.train_seeds]
        if all(_has(d, fp) for d in dirs):
            print(f"[baselines] {b.row}: {len(dirs)} seed(s) up to date")
            outs += dirs
            continue
        if data is None:
            data, scalers = training_split(cfg, system, root)
        t0 = time.time()
        models, losses = train_seeds(b, cfg.train_seeds, data, scalers)
        for i, (seed, d) in enumerate(zip(cfg.train_seeds, dirs)):
            model = jax.tree.map(lambda x: x[i], models)
            checkpoint.save_tree(d, model, dict(system=system.name, seed=seed, config=repr(b.config),
                                                loss_first=float(losses[i, 0]), loss_last=float(losses[i, -1])), fp)
        print(f"[baselines] {b.row}: {len(dirs)} seed(s) in {time.time() - t0:.1f} s, training loss "
              f"{losses[:, 0].mean():.4f} -> {losses[:, -1].mean():.4f}")
        outs += dirs
    return outs


def _has(path: Path, fp: str) -> bool:
    try:
        return checkpoint.tree_info(path)["fingerprint"] == fp
    except (FileNotFoundError, ValueError):
        return False


def load_adapters(cfg, root: Path, system, model_dir: Callable, only=None) -> dict[str, tuple[list, list]]:
    """row -> (adapters per training seed, model fingerprints) for every baseline (of ``only``, a list
    of Baselines, if given) trained for all seeds."""
    out = {}
    for b in baselines(cfg, system).values() if only is None else only:
        dirs = [model_dir(root, seed, b.folder) for seed in cfg.train_seeds]
        if not all((d / "tree.json").exists() for d in dirs):
            continue
        shape = template(b, system)
        ads, fps = [], []
        for d in dirs:
            fp = checkpoint.tree_info(d)["fingerprint"]
            ads.append(b.adapter(checkpoint.load_tree(d, shape, fp), cfg))
            fps.append(fp)
        out[b.row] = (ads, fps)
    return out
