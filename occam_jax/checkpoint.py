"""Orbax checkpoints: resumable training state, and the deployable model bundle.

A model checkpoint is a folder holding the arrays (orbax ``StandardSave`` of the model's state
dict) and ``model.json`` with the static :class:`ModelConfig` and the fingerprint of what made
the model, so :func:`load_model` needs nothing but the path.

A training checkpoint (:class:`TrainingCheckpoints`) is one orbax step per finished chunk: the
whole train state as arrays, plus JSON metadata (epochs done, the caller's fingerprint, the
setup hash).  Output made from other inputs than the current ones is never reused silently: it
raises :class:`StaleOutputError`, whose message names the folder and the fix.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization, traverse_util

from occam_jax.model import ModelConfig, OccamModel, Scalers, init_model

_FORMAT = "occam-jax-model/1"


class StaleOutputError(ValueError):
    """Stored output (a checkpoint, a model) was made from other inputs than the current ones."""


def _short(err: BaseException) -> str:
    """First line of an exception message (orbax errors can span pages)."""
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}"[:300]


def check_fingerprint(folder, found, expected, what: str = "output") -> None:
    """Raise :class:`StaleOutputError` unless ``found == expected`` (None found = made before fingerprints)."""
    if found != expected:
        raise StaleOutputError(f"{folder} holds {what} made from other inputs (fingerprint {found!r}, expected "
                               f"{expected!r}); delete it or rerun with --fresh")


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
    """The last few training states under ``directory``; each step = epochs done.

    Use as a context manager (or call :meth:`close`): it owns orbax's background threads.
    """

    def __init__(self, directory, max_to_keep: int = 2):
        self.directory = Path(directory).absolute()
        if self.directory.exists() and not self.directory.is_dir():
            raise ValueError(f"training checkpoint folder {self.directory} is a file; delete it")
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        )

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        self.manager.close()

    def latest(self):
        return self.manager.latest_step()

    def save(self, step: int, state, meta: dict) -> None:
        self.manager.save(
            step, args=ocp.args.Composite(state=ocp.args.StandardSave(_to_tree(state)), meta=ocp.args.JsonSave(meta))
        )
        self.manager.wait_until_finished()

    def read_meta(self, step: int | None = None) -> dict:
        """The JSON metadata of ``step`` (default: the latest) without reading its arrays."""
        step = self.latest() if step is None else step
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
            meta = out["meta"]
            if not isinstance(meta, dict):
                raise ValueError(f"metadata is a {type(meta).__name__}, not a dict")
        except Exception as err:
            raise ValueError(f"training checkpoint {self.directory / str(step)} is corrupt ({_short(err)}); "
                             "delete the folder or rerun with --fresh") from None
        return meta

    def restore(self, template, expect: dict | None = None):
        """(state shaped like ``template``, meta) of the latest step.

        ``expect``: metadata entries (e.g. ``fingerprint``, ``setup``) that must match, else
        :class:`StaleOutputError`; checked before the arrays are read.
        """
        step = self.latest()
        if step is None:
            raise FileNotFoundError(f"no training checkpoint in {self.directory}")
        meta = self.read_meta(step)
        for k, v in (expect or {}).items():
            check_fingerprint(self.directory, meta.get(k), v, f"a training checkpoint ({k})")
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(_to_tree(template))))
            # host round trip: plain (uncommitted) device arrays, as a fresh state has, so that the
            # caller's jitted programs are reused instead of compiled again for committed inputs
            state = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), _from_tree(template, out["state"]))
        except Exception as err:
            raise ValueError(f"training checkpoint {self.directory / str(step)} is corrupt or incomplete "
                             f"({_short(err)}); delete the folder or rerun with --fresh") from None
        return state, meta


def _write_bundle(path, tree, meta_name: str, info: dict) -> Path:
    """The arrays of ``tree`` under ``path/arrays`` (orbax) and ``info`` as ``path/meta_name``.

    In a multi-process run every process calls it with the same host values; process 0 writes.
    """
    path = Path(path).absolute()
    path.mkdir(parents=True, exist_ok=True)
    with ocp.StandardCheckpointer() as ckptr:  # host arrays: orbax writes them from process 0
        ckptr.save(path / "arrays", jax.tree.map(np.asarray, _to_tree(tree)), force=True)
    if jax.process_index() == 0:
        (path / meta_name).write_text(json.dumps(info, indent=1))
    return path


def _read_info(path: Path, meta_name: str, fmt: str, missing: str) -> dict:
    """The JSON ``path/meta_name`` of format ``fmt`` (FileNotFoundError ``missing``; ValueError if corrupt)."""
    meta = path / meta_name
    if not meta.exists():
        raise FileNotFoundError(missing)
    try:
        info = json.loads(meta.read_text())
    except ValueError as err:
        raise ValueError(f"{path} has a corrupt {meta_name}: {err}") from None
    if not isinstance(info, dict) or info.get("format") != fmt:
        raise ValueError(f"{path} has a corrupt {meta_name}: unknown format "
                         f"{info.get('format') if isinstance(info, dict) else info!r}")
    info.setdefault("fingerprint", None)
    return info


def _restore_bundle(path: Path, template):
    """The arrays under ``path/arrays`` in ``template``'s structure (ValueError if corrupt)."""
    try:
        with ocp.StandardCheckpointer() as ckptr:
            tree = ckptr.restore(path / "arrays", _to_tree(template))
    except Exception as err:
        raise ValueError(f"{path} is corrupt or incomplete: {_short(err)}") from None
    return jax.tree.map(jnp.asarray, _from_tree(template, tree))


def save_model(path, model: OccamModel, extra: dict | None = None, fingerprint: str | None = None) -> Path:
    """Write ``model`` to the folder ``path`` (overwriting); ``fingerprint`` = hash of what made it."""
    info = dict(format=_FORMAT, config=dataclasses.asdict(model.config), fingerprint=fingerprint, extra=extra or {})
    return _write_bundle(path, model, "model.json", info)


def _template(config: ModelConfig) -> OccamModel:
    """A zero model of ``config``'s shapes (traced, not run: no compile, no op-by-op init)."""
    G, M, D = config.gain_dim, config.n_metrics, config.history_dim
    z = lambda *s: jnp.zeros(s, jnp.float32)  # noqa: E731
    shapes = jax.eval_shape(
        lambda: init_model(config, Scalers(z(G), z(G), z(M), z(M), z(D), z(D), z(), z()), jax.random.PRNGKey(0)))
    return jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), shapes)


def model_info(path) -> dict:
    """The ``model.json`` of a saved model: format, config, fingerprint (None if not recorded), extra."""
    path = Path(path).absolute()
    info = _read_info(path, "model.json", _FORMAT,
                      f"no OCCAM model at {path} (missing model.json); train one with `make train`")
    try:
        cfg = info["config"]
        info["config"] = ModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()})
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise ValueError(f"{path} has a corrupt model.json: {err}") from None
    return info


def model_fingerprint(path) -> str | None:
    """The fingerprint recorded by :func:`save_model` (None for a model saved without one)."""
    return model_info(path)["fingerprint"]


def load_model(path, fingerprint: str | None = None) -> OccamModel:
    """Load a model saved by :func:`save_model`; clear errors when missing or corrupt.

    With ``fingerprint`` given, a model recorded with another one raises :class:`StaleOutputError`.
    """
    path = Path(path).absolute()
    info = model_info(path)
    if fingerprint is not None:
        check_fingerprint(path, info["fingerprint"], fingerprint, "a model")
    return _restore_bundle(path, _template(info["config"]))


# ---------------------------------------------------------------------------------------
# Any other trained pytree (the baselines' models): arrays through orbax, the rest rebuilt
_TREE_FORMAT = "occam-jax-tree/1"


def save_tree(path, tree, extra: dict | None = None, fingerprint: str | None = None) -> Path:
    """Write the arrays of pytree ``tree`` (e.g. a Reptile or F-PACOH model) to the folder ``path``.

    Static fields (configs) are not stored: :func:`load_tree` takes a template of the same
    structure, e.g. ``jax.eval_shape`` of the training program that made ``tree``.
    """
    info = dict(format=_TREE_FORMAT, type=type(tree).__name__, fingerprint=fingerprint, extra=extra or {})
    return _write_bundle(path, tree, "tree.json", info)


def tree_info(path) -> dict:
    """The ``tree.json`` of a folder written by :func:`save_tree`."""
    path = Path(path).absolute()
    return _read_info(path, "tree.json", _TREE_FORMAT, f"no saved model at {path} (missing tree.json)")


def load_tree(path, template, fingerprint: str | None = None):
    """The pytree saved at ``path``, with ``template``'s structure and static fields.

    ``template``'s leaves may be arrays or ``jax.ShapeDtypeStruct``; a stored array of another
    shape, a missing or corrupt folder, or (with ``fingerprint`` given) another fingerprint
    raise a clear error.
    """
    path = Path(path).absolute()
    info = tree_info(path)
    if fingerprint is not None:
        check_fingerprint(path, info["fingerprint"], fingerprint, "a model")
    if type(template).__name__ != info["type"]:
        raise ValueError(f"{path} holds a {info['type']}, expected a {type(template).__name__}")
    return _restore_bundle(path, jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), template))
