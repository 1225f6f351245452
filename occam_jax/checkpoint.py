"""Orbax checkpoints: resumable training state, and the deployable model bundle.

A model checkpoint is a folder holding the arrays (orbax ``StandardSave`` of the model's state
dict) and ``model.json`` with the static :class:`ModelConfig`, so :func:`load_model` needs
nothing but the path.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp
from flax import serialization, traverse_util

from occam_jax.model import ModelConfig, OccamModel, Scalers, init_model

_FORMAT = "occam-jax-model/1"


def _to_tree(x) -> dict:
    """Flat {path: array} state dict without zero-size leaves (orbax cannot store them)."""
    flat = traverse_util.flatten_dict(serialization.to_state_dict(x), sep="/")
    return {k: v for k, v in flat.items() if getattr(v, "size", 0) > 0}


def _from_tree(template, tree: dict):
    """Inverse of ``_to_tree``: zero-size leaves come from ``template``."""
    flat = traverse_util.flatten_dict(serialization.to_state_dict(template), sep="/", keep_empty_nodes=True)
    flat.update(tree)
    return serialization.from_state_dict(template, traverse_util.unflatten_dict(flat, sep="/"))


class TrainingCheckpoints:
    """Keeps the last few training states under ``directory``; each step = epochs done."""

    def __init__(self, directory, max_to_keep: int = 2):
        self.directory = Path(directory).absolute()
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        )

    def latest(self):
        return self.manager.latest_step()

    def save(self, step: int, state: dict, meta: dict) -> None:
        self.manager.save(
            step, args=ocp.args.Composite(state=ocp.args.StandardSave(_to_tree(state)), meta=ocp.args.JsonSave(meta))
        )
        self.manager.wait_until_finished()

    def restore(self, template: dict):
        step = self.latest()
        try:
            out = self.manager.restore(
                step,
                args=ocp.args.Composite(state=ocp.args.StandardRestore(_to_tree(template)), meta=ocp.args.JsonRestore()),
            )
        except Exception as err:
            raise ValueError(f"training checkpoint {self.directory}/{step} is corrupt ({err}); delete it") from err
        return _from_tree(template, out["state"]), out["meta"]


def save_model(path, model: OccamModel, extra: dict | None = None) -> Path:
    """Write ``model`` to the folder ``path`` (overwriting)."""
    path = Path(path).absolute()
    path.mkdir(parents=True, exist_ok=True)
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(path / "arrays", _to_tree(model), force=True)
    info = dict(format=_FORMAT, config=dataclasses.asdict(model.config), extra=extra or {})
    (path / "model.json").write_text(json.dumps(info, indent=1))
    return path


def _template(config: ModelConfig) -> OccamModel:
    G, M, D = config.gain_dim, config.n_metrics, config.history_dim
    z = lambda *s: jnp.zeros(s, jnp.float32)  # noqa: E731
    scalers = Scalers(z(G), z(G) + 1, z(M), z(M) + 1, z(D), z(D) + 1, z(), z() + 1)
    return init_model(config, scalers, jax.random.PRNGKey(0))


def load_model(path) -> OccamModel:
    """Load a model saved by :func:`save_model`; clear errors when missing or corrupt."""
    path = Path(path).absolute()
    meta = path / "model.json"
    if not meta.exists():
        raise FileNotFoundError(f"no OCCAM model at {path} (missing model.json); train one with `make train`")
    try:
        info = json.loads(meta.read_text())
        if info.get("format") != _FORMAT:
            raise ValueError(f"unknown format {info.get('format')!r}")
        cfg = info["config"]
        config = ModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"model checkpoint {path} has a corrupt model.json: {err}") from err
    template = _template(config)
    try:
        with ocp.StandardCheckpointer() as ckptr:
            tree = ckptr.restore(path / "arrays", _to_tree(template))
    except Exception as err:
        raise ValueError(f"model checkpoint {path} is corrupt or incomplete: {err}") from err
    return _from_tree(template, tree)

