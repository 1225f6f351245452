"""Meta-training of the basis network, in the two phases of the paper, as one pure program.

Phase 1: plain regression y ~= Phi^T w_shared with one weight vector shared by all tasks.
Phase 2: per task, run the Kalman filter from the learned prior over a random subset of the
task's points in random order, then score the final weights on *all* the task's points
("filter-then-predict"); the gradient flows into the network, the prior and the noise factors.
A second phase-2 loss, ``"nll"``, is the ALPaCA-style predictive negative log-likelihood.

:func:`make_train` builds ``train(key, raw) -> TrainResult``, a pure function: scaler fitting
(training tasks only), phase 1, the switch (priors reset, fresh Adam), phase 2 and the validation
losses of every checkpoint chunk, all inside jitted code (``fori_loop``/``scan``), no Python
loop.  It vmaps over seeds::

    trainer = make_train(train_cfg, model_cfg, system)
    results = jax.vmap(trainer.train, in_axes=(0, None))(keys, raw)   # S seeds, one compile

:func:`fit_seeds` runs the same compiled program from Python one chunk of ``checkpoint_every``
epochs at a time, writing the whole vmapped train state (models, both Adam states, keys, logs)
to orbax checkpoints, so an interrupted run resumes bit-identically.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from occam_jax.filter import Belief, filter_sequence
from occam_jax.model import ModelConfig, OccamModel, Scalers, init_model, reset_priors
from occam_jax.system import System


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    phase1_epochs: int = 50
    phase2_epochs: int = 45
    phase1_lr: float = 1e-3
    phase2_lr: float = 1e-3
    tasks_per_step: int = 8
    phase2_loss: str = "mse"  # "mse" (filter-then-predict, the paper) or "nll" (ALPaCA)
    val_fraction: float = 0.05
    checkpoint_every: int = 5
    seed: int = 0

    def __post_init__(self):
        if self.phase2_loss not in ("mse", "nll"):
            raise ValueError(f"phase2_loss must be 'mse' or 'nll', got {self.phase2_loss!r}")
        if self.phase1_epochs < 0 or self.phase2_epochs < 0 or self.phase1_epochs + self.phase2_epochs == 0:
            raise ValueError(f"epochs must be >= 0 and not both 0, got {self.phase1_epochs}, {self.phase2_epochs}")
        if self.checkpoint_every < 1 or self.tasks_per_step < 1:
            raise ValueError(f"checkpoint_every and tasks_per_step must be >= 1, got {self.checkpoint_every}, "
                             f"{self.tasks_per_step}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must lie in (0, 1), got {self.val_fraction}")

    @property
    def total_epochs(self) -> int:
        return self.phase1_epochs + self.phase2_epochs


@struct.dataclass
class TrainData:
    """Model-ready arrays: N tasks x B points."""

    gains: jax.Array  # (N, B, G) in [0, 1]
    task: jax.Array  # (N, B, T) scaled
    history: jax.Array  # (N, B, H*D) scaled
    y: jax.Array  # (N, B, M) scaled inverted metrics
    valid: jax.Array  # (N, B) bool

    @property
    def n_tasks(self) -> int:
        return self.gains.shape[0]


def prepare(system: System, data: dict, scalers) -> TrainData:
    """Raw dataset dict -> scaled TrainData (NaNs of invalid points replaced by zeros)."""
    valid = jnp.asarray(data["valid"], bool)
    clean = lambda x: jnp.where(valid.reshape(valid.shape + (1,) * (x.ndim - 2)), jnp.nan_to_num(x), 0.0)  # noqa
    N, B = valid.shape
    y = scalers.scale_metrics(system.invert(clean(jnp.asarray(data["metrics"], jnp.float32))))
    hist = scalers.scale_history(clean(jnp.asarray(data["history"], jnp.float32))).reshape(N, B, -1)
    task = clean(jnp.asarray(data["task"], jnp.float32))
    if system.task_dim:
        task = scalers.scale_task(task)
    return TrainData(
        gains=scalers.gains_to_unit(clean(jnp.asarray(data["gains"], jnp.float32))),
        task=task,
        history=hist,
        y=jnp.where(valid[..., None], y, 0.0),
        valid=valid,
    )


def n_validation_tasks(n_tasks: int, val_fraction: float) -> int:
    return max(1, int(round(val_fraction * n_tasks)))


def split_tasks(data: TrainData, val_fraction: float) -> tuple[TrainData, TrainData]:
    """Split by task: the last ``val_fraction`` of tasks validate (scalers are fitted on the rest)."""
    cut = data.n_tasks - n_validation_tasks(data.n_tasks, val_fraction)
    return jax.tree.map(lambda x: x[:cut], data), jax.tree.map(lambda x: x[cut:], data)


RAW_FIELDS = ("gains", "metrics", "history", "task", "valid")


def raw_fields(raw: dict) -> dict:
    """The dataset fields training reads (a clear error when one is missing)."""
    missing = [k for k in RAW_FIELDS if k not in raw]
    if missing:
        raise ValueError(f"dataset dict lacks {missing}; expected the fields of occam_jax.dataset.load {RAW_FIELDS}")
    return {k: raw[k] for k in RAW_FIELDS}


def training_scalers(system: System, raw: dict, val_fraction: float) -> Scalers:
    """Scalers fitted on the valid points of the training tasks only (jittable).

    The same statistics as ``model.fit_scalers`` on ``raw[k][:n_train][raw["valid"][:n_train]]``,
    computed with masks so that shapes stay static; the validation tasks (the last
    ``val_fraction``, see :func:`split_tasks`) are sliced off before anything is computed.
    """
    N = raw["valid"].shape[0]
    cut = N - n_validation_tasks(N, val_fraction)
    if cut < 1:
        raise ValueError(f"{N} tasks leave no training task after holding out {val_fraction:.0%} for validation")
    valid = jnp.asarray(raw["valid"][:cut], bool)  # (n, B)
    w = valid.astype(jnp.float32)
    count = jnp.maximum(jnp.sum(w), 1.0)
    m = system.invert(jnp.asarray(raw["metrics"][:cut], jnp.float32))
    m = jnp.where(valid[..., None], m, 0.0)
    mean = jnp.sum(m, (0, 1)) / count
    var = jnp.sum(jnp.where(valid[..., None], (m - mean) ** 2, 0.0), (0, 1)) / count
    low, high = system.gains.arrays()
    D = system.history_dim
    if D:
        h = jnp.asarray(raw["history"][:cut], jnp.float32)  # (n, B, H, D)
        ok = valid[..., None, None]
        h_min = jnp.min(jnp.where(ok, h, jnp.inf), (0, 1, 2))
        h_max = jnp.max(jnp.where(ok, h, -jnp.inf), (0, 1, 2))
    else:
        h_min = h_max = jnp.zeros((0,), jnp.float32)
    if system.task_dim:
        t = jnp.asarray(raw["task"][:cut], jnp.float32)  # (n, B, T)
        t_min = jnp.min(jnp.where(valid[..., None], t, jnp.inf))
        t_max = jnp.max(jnp.where(valid[..., None], t, -jnp.inf))
    else:
        t_min, t_max = jnp.zeros(()), jnp.ones(())
    return Scalers(gain_low=low, gain_high=high, metric_mean=mean, metric_std=jnp.maximum(jnp.sqrt(var), 1e-6),
                   history_min=h_min, history_max=h_max, task_min=t_min, task_max=t_max)


# ---------------------------------------------------------------------------------------
# Losses for one task (B points)
def task_phi(model: OccamModel, gains, task, history):
    """Phi for the B points of one task: (B, n_bases, M)."""

    def one(g, t, h):
        latent = model.net.apply({"params": model.params}, h, method=type(model.net).encode)
        return model.phi_unit(g, t, latent)

    return jax.vmap(one)(gains, task, history)


def _masked_mean(x, mask):
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def phase1_task_loss(model: OccamModel, g, t, h, y, valid):
    phi = task_phi(model, g, t, h)
    pred = jnp.einsum("pbm,b->pm", phi, model.last_layer)
    return _masked_mean(jnp.mean((pred - y) ** 2, -1), valid)


def phase2_task_loss(model: OccamModel, g, t, h, y, valid, key, kind: str = "mse", n_seen=None):
    """Filter on a random subset (random size 1..B-1, random order), loss on all points.

    With ``n_seen`` given (validation), the subset is the first ``n_seen`` points in order.
    Returns (loss over all points, loss over the unseen points).  The points are permuted
    before the network sees them (the losses are means over all points, so order-free).
    """
    B = y.shape[0]
    if n_seen is None:
        k_n, k_perm = jax.random.split(key)
        n = jax.random.randint(k_n, (), 1, B)
        order = jax.random.permutation(k_perm, B)
        g, t, h, y, valid = (x[order] for x in (g, t, h, y, valid))
    else:
        n = n_seen
    seen = jnp.arange(B) < n
    phi = task_phi(model, g, t, h)
    prior = Belief(model.prior_mean, model.prior_cov())
    post = filter_sequence(prior, phi, y, model.Q(), model.R(), seen & valid)
    if kind == "mse":
        per_point = jnp.mean((jnp.einsum("pbm,b->pm", phi, post.mean) - y) ** 2, -1)
    else:
        r, logdet = _whitened_residuals(model, phi, post, y)
        per_point = 0.5 * (jnp.sum(r**2, -1) + logdet) / y.shape[-1]
    return _masked_mean(per_point, valid), _masked_mean(per_point, valid & ~seen)


def _whitened_residuals(model: OccamModel, phi, post: Belief, y):
    """Residuals of y (P, M) whitened by the predictive covariance Phi^T Sigma Phi + R, and its log-det:
    ((P, M), (P,))."""
    mean = jnp.einsum("pbm,b->pm", phi, post.mean)
    cov = jnp.einsum("pbm,bc,pcn->pmn", phi, post.cov, phi) + model.R()
    chol = jnp.linalg.cholesky(cov)
    r = jax.scipy.linalg.solve_triangular(chol, (y - mean)[..., None], lower=True)[..., 0]
    return r, 2 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), -1)


# ---------------------------------------------------------------------------------------
# Uncertainty calibration after training
@jax.jit
def whitened_error(model: OccamModel, data: TrainData, n_seen) -> jax.Array:
    """() mean squared whitened residual per metric of the points after the first ``n_seen`` of every
    task, the filter having seen those first points: 1 when the predictive variance matches the errors."""
    B = data.y.shape[1]
    seen = jnp.arange(B) < n_seen

    def one(g, t, h, y, valid):
        phi = task_phi(model, g, t, h)
        post = filter_sequence(Belief(model.prior_mean, model.prior_cov()), phi, y, model.Q(), model.R(), seen & valid)
        r, _ = _whitened_residuals(model, phi, post, y)
        unseen = valid & ~seen
        return jnp.sum(jnp.where(unseen[:, None], r**2, 0.0)), jnp.sum(unseen) * y.shape[-1]

    total, count = jax.vmap(one)(data.gains, data.task, data.history, data.y, data.valid)
    return jnp.sum(total) / jnp.maximum(jnp.sum(count), 1)


def scale_uncertainty(model: OccamModel, c) -> OccamModel:
    """Sigma0, Q and R times ``c`` (> 0): the posterior mean stays (the Kalman gain is scale-free),
    every covariance the filter gives is ``c`` times larger (up to R's fixed floor)."""
    root = jnp.sqrt(jnp.asarray(c, jnp.float32))
    return model.replace(prior_chol=model.prior_chol * root, q_chol=model.q_chol * root, r_chol=model.r_chol * root)


def calibrate_uncertainty(model: OccamModel, data: TrainData, n_seen: int | None = None,
                          iters: int = 3) -> tuple[OccamModel, float]:
    """The model whose predictive variance matches its errors on ``data`` (validation tasks): Sigma0, Q and R
    scaled by the maximum-likelihood factor of one variance scale, the mean squared whitened residual
    (``iters`` fixed-point steps absorb R's floor).  With the filter-then-predict MSE loss the common scale
    of the three is not learned, so beta and the safe mode's kappas mean different things per training
    seed without this.  ``n_seen``: points filtered per task (default half).  Returns (model, total factor)."""
    n_seen = data.y.shape[1] // 2 if n_seen is None else int(n_seen)
    if not 0 < n_seen < data.y.shape[1]:
        raise ValueError(f"n_seen must lie in 1..{data.y.shape[1] - 1}, got {n_seen}")
    total = 1.0
    for _ in range(iters):
        c = float(whitened_error(model, data, n_seen))
        if not np.isfinite(c) or c <= 0:
            raise ValueError(f"calibration factor {c} is not a positive number: are the validation tasks valid?")
        model, total = scale_uncertainty(model, c), total * c
    return model, total


# ---------------------------------------------------------------------------------------
PHASE_FIELDS = {1: ("params", "last_layer"), 2: ("params", "prior_mean", "prior_chol", "q_chol", "r_chol")}


def trainable(model: OccamModel, phase: int) -> dict:
    return {k: getattr(model, k) for k in PHASE_FIELDS[phase]}


def batch_loss(phase: int, kind: str):
    """Mean loss over a batch of tasks: fn(trainable, model, batch, key) -> scalar."""

    def fn(theta, model, batch: TrainData, key):
        m = model.replace(**theta)
        if phase == 1:
            losses = jax.vmap(lambda *a: phase1_task_loss(m, *a))(batch.gains, batch.task, batch.history, batch.y,
                                                                   batch.valid)
        else:
            keys = jax.random.split(key, batch.n_tasks)
            losses, _ = jax.vmap(lambda *a: phase2_task_loss(m, *a, kind=kind))(
                batch.gains, batch.task, batch.history, batch.y, batch.valid, keys)
        return jnp.mean(losses)

    return fn


def _epochs_fn(phase: int, cfg: TrainConfig, optimizer) -> Callable:
    """Pure fn(model, opt_state, key, data, n_epochs) -> (model, opt_state, key, per-epoch losses (n,))."""
    grad_fn = jax.value_and_grad(batch_loss(phase, cfg.phase2_loss))

    def epoch(carry, _, data: TrainData):
        model, opt_state, key = carry
        key, k_perm, k_steps = jax.random.split(key, 3)
        tps = min(cfg.tasks_per_step, data.n_tasks)
        steps = data.n_tasks // tps
        order = jax.random.permutation(k_perm, data.n_tasks)[: steps * tps].reshape(steps, tps)

        def step(c, inputs):
            model, opt_state = c
            idx, k = inputs
            batch = jax.tree.map(lambda x: x[idx], data)
            theta = trainable(model, phase)
            loss, grads = grad_fn(theta, model, batch, k)
            updates, opt_state = optimizer.update(grads, opt_state, theta)
            return (model.replace(**optax.apply_updates(theta, updates)), opt_state), loss

        (model, opt_state), losses = jax.lax.scan(step, (model, opt_state), (order, jax.random.split(k_steps, steps)))
        return (model, opt_state, key), jnp.mean(losses)

    def run(model, opt_state, key, data, n_epochs: int):
        (model, opt_state, key), losses = jax.lax.scan(lambda c, x: epoch(c, x, data), (model, opt_state, key), None,
                                                       length=n_epochs)
        return model, opt_state, key, losses

    return run


def make_run_epochs(phase: int, cfg: TrainConfig, optimizer) -> Callable:
    """jitted fn(model, opt_state, key, data, n_epochs) -> (model, opt_state, key, per-epoch losses)."""
    return jax.jit(_epochs_fn(phase, cfg, optimizer), static_argnames="n_epochs")


@jax.jit
def validation_losses(model: OccamModel, data: TrainData) -> dict:
    """Phase-1 MSE, and phase-2 filter-on-first-half losses (all points, unseen half)."""
    B = data.y.shape[1]
    p1 = jax.vmap(lambda *a: phase1_task_loss(model, *a))(data.gains, data.task, data.history, data.y, data.valid)
    full, unseen = jax.vmap(lambda *a: phase2_task_loss(model, *a, key=None, n_seen=B // 2))(
        data.gains, data.task, data.history, data.y, data.valid)
    return dict(phase1_mse=jnp.mean(p1), filter_mse=jnp.mean(full), filter_unseen_mse=jnp.mean(unseen))


# ---------------------------------------------------------------------------------------
# The training program
class Chunk(NamedTuple):
    """One checkpoint chunk: ``n_epochs`` epochs of ``phase`` starting after ``start`` epochs."""

    index: int
    phase: int
    start: int
    n_epochs: int

    @property
    def end(self) -> int:
        return self.start + self.n_epochs


def schedule(cfg: TrainConfig) -> tuple[Chunk, ...]:
    """Chunks of ``checkpoint_every`` epochs; a phase's last chunk may be shorter."""
    chunks = []
    for phase, lo, hi in ((1, 0, cfg.phase1_epochs), (2, cfg.phase1_epochs, cfg.total_epochs)):
        for start in range(lo, hi, cfg.checkpoint_every):
            chunks.append(Chunk(len(chunks), phase, start, min(cfg.checkpoint_every, hi - start)))
    return tuple(chunks)


LOG_FIELDS = ("train_loss", "phase1_mse", "filter_mse", "filter_unseen_mse")


@struct.dataclass
class TrainLog:
    """Per chunk C: epochs done at its end, phase, last-epoch train loss, validation losses; per epoch E."""

    epoch: jax.Array  # (C,) int32
    phase: jax.Array  # (C,) int32
    train_loss: jax.Array  # (C,) mean batch loss of the chunk's last epoch
    phase1_mse: jax.Array  # (C,) validation, shared weights
    filter_mse: jax.Array  # (C,) validation, filter on the first half, all points
    filter_unseen_mse: jax.Array  # (C,) validation, filter on the first half, the other half
    epoch_loss: jax.Array  # (E,) mean batch loss of every epoch

    def records(self, epochs_done: int | None = None) -> list[dict]:
        """The chunks finished (``epoch <= epochs_done``) as a list of dicts (one seed's log)."""
        ep = np.asarray(self.epoch)
        if ep.ndim != 1:
            raise ValueError(f"records() takes one seed's log, got epochs of shape {ep.shape}")
        keep = ep <= (ep[-1] if epochs_done is None else epochs_done)
        cols = {k: np.asarray(getattr(self, k)) for k in LOG_FIELDS}
        return [dict(epoch=int(ep[i]), phase=int(self.phase[i]), **{k: float(cols[k][i]) for k in LOG_FIELDS})
                for i in np.flatnonzero(keep)]


@struct.dataclass
class TrainState:
    """Everything a training run carries from chunk to chunk (vmapped: a leading seed axis)."""

    model: OccamModel
    phase1_model: OccamModel  # the latest phase-1 model (no-meta uses the final one)
    opt1: Any  # Adam state of phase 1's trainables
    opt2: Any  # Adam state of phase 2's trainables (fresh at the switch)
    key: jax.Array
    epoch: jax.Array  # () int32 epochs done
    log: TrainLog


@struct.dataclass
class Prepared:
    """A dataset ready to train on: the scalers (training tasks only) and the two task sets."""

    scalers: Scalers
    train: TrainData
    val: TrainData


class TrainResult(NamedTuple):
    model: OccamModel
    phase1_model: OccamModel
    log: TrainLog


class Trainer(NamedTuple):
    """Pure pieces of one training program (see :func:`make_train`)."""

    chunks: tuple[Chunk, ...]
    prepare: Callable  # raw -> Prepared
    init: Callable  # (key, Prepared) -> TrainState
    run_chunk: Callable  # (TrainState, Prepared, index, *, phase) -> TrainState
    switch: Callable  # TrainState -> TrainState (phase 1 -> 2: priors reset, fresh Adam)
    finish: Callable  # TrainState -> TrainResult
    start: Callable  # jitted (key, raw) -> (TrainState, Prepared)
    resume: Callable  # jitted (TrainState, Prepared, lo, hi) -> TrainState after chunks lo..hi-1
    train: Callable  # (key, raw) -> TrainResult = finish(resume(*start(key, raw), 0, C))


@functools.lru_cache(maxsize=16)
def make_train(cfg: TrainConfig, model_cfg: ModelConfig, system: System) -> Trainer:
    """Build the training program for one config: ``Trainer.train(key, raw) -> TrainResult``.

    ``raw`` is the dataset dict of :func:`occam_jax.dataset.load` (gains (N, B, G), metrics
    (N, B, M), history (N, B, H, D), task (N, B, T), valid (N, B); other keys are ignored);
    the last ``cfg.val_fraction`` of its tasks only validate.  ``key`` splits into the model's
    init key and the training key.  ``train`` is pure: two jitted programs, ``start`` (scalers,
    scaling, init) and ``resume`` (every chunk: phase 1, the switch, phase 2, each chunk's
    validation losses, in one ``fori_loop``); ``jax.jit(train)`` is one program and
    ``jax.vmap(train, in_axes=(0, None))(keys, raw)`` trains one model per key in one compiled
    program per piece (every output gains a leading seed axis).  :func:`fit_seeds` calls the
    same vmapped ``resume`` one chunk at a time, so the driver and ``vmap(train)`` share their
    compiled code.  Trainers are cached per config.
    """
    chunks = schedule(cfg)
    starts = np.asarray([c.start for c in chunks], np.int32)
    ends = np.asarray([c.end for c in chunks], np.int32)
    phases = np.asarray([c.phase for c in chunks], np.int32)
    switch_after = [c.index for c in chunks if ends_phase1(cfg, c)]
    opts = {1: optax.adam(cfg.phase1_lr), 2: optax.adam(cfg.phase2_lr)}
    epochs = {p: _epochs_fn(p, cfg, opts[p]) for p in (1, 2)}

    def prepare_fn(raw: dict) -> Prepared:
        raw = raw_fields(raw)
        scalers = training_scalers(system, raw, cfg.val_fraction)
        train, val = split_tasks(prepare(system, raw, scalers), cfg.val_fraction)
        return Prepared(scalers, train, val)

    def init(key, data: Prepared) -> TrainState:
        k_init, k_train = jax.random.split(key)
        model = init_model(model_cfg, data.scalers, k_init)
        nan = jnp.full((len(chunks),), jnp.nan, jnp.float32)
        log = TrainLog(epoch=jnp.asarray(ends), phase=jnp.asarray(phases), train_loss=nan, phase1_mse=nan,
                       filter_mse=nan, filter_unseen_mse=nan,
                       epoch_loss=jnp.full((cfg.total_epochs,), jnp.nan, jnp.float32))
        return TrainState(model=model, phase1_model=model, opt1=opts[1].init(trainable(model, 1)),
                          opt2=opts[2].init(trainable(model, 2)), key=k_train, epoch=jnp.zeros((), jnp.int32),
                          log=log)

    def run_chunk(state: TrainState, data: Prepared, index, *, phase: int) -> TrainState:
        """The epochs of chunk ``index`` (an int or a traced int32 (); unbatched) in ``phase``."""
        opt_name = f"opt{phase}"

        def epoch(e, s: TrainState) -> TrainState:
            model, opt, key, loss = epochs[phase](s.model, getattr(s, opt_name), s.key, data.train, 1)
            log = s.log.replace(epoch_loss=jax.lax.dynamic_update_slice(s.log.epoch_loss, loss, (e,)))
            return s.replace(model=model, key=key, epoch=s.epoch + 1, log=log, **{opt_name: opt})

        state = jax.lax.fori_loop(jnp.asarray(starts)[index], jnp.asarray(ends)[index], epoch, state)
        return state.replace(phase1_model=state.model) if phase == 1 else state

    def switch(state: TrainState) -> TrainState:
        model = reset_priors(state.model)
        return state.replace(model=model, opt2=opts[2].init(trainable(model, 2)))

    def finish(state: TrainState) -> TrainResult:
        return TrainResult(state.model, state.phase1_model, state.log)

    def chunk_step(i, state: TrainState, data: Prepared) -> TrainState:
        """Chunk ``i`` of either phase (``i`` unbatched, so the conds stay conds under vmap)."""
        branches = [functools.partial(run_chunk, data=data, index=i, phase=p) for p in (1, 2)]
        state = jax.lax.cond(jnp.asarray(phases)[i] == 1, branches[0], branches[1], state)
        log = state.log
        row = dict(validation_losses(state.model, data.val), train_loss=log.epoch_loss[jnp.asarray(ends)[i] - 1])
        state = state.replace(log=log.replace(**{k: getattr(log, k).at[i].set(row[k]) for k in LOG_FIELDS}))
        if switch_after:
            state = jax.lax.cond(i == switch_after[0], switch, lambda s: s, state)
        return state

    @jax.jit
    def start(key, raw: dict):
        data = prepare_fn(raw)
        return _along(init(key, data), key), data

    @jax.jit
    def resume(state: TrainState, data: Prepared, lo, hi) -> TrainState:
        return jax.lax.fori_loop(lo, hi, lambda i, s: chunk_step(i, s, data), state)

    def train(key, raw: dict) -> TrainResult:
        state, data = start(key, raw_fields(raw))
        return finish(resume(state, data, jnp.int32(0), jnp.int32(len(chunks))))

    return Trainer(chunks=chunks, prepare=prepare_fn, init=init, run_chunk=run_chunk, switch=switch, finish=finish,
                   start=start, resume=resume, train=train)


def _along(tree, key):
    """``tree`` unchanged, every leaf made to depend on ``key``: under vmap, all leaves get the key's axis.

    So ``vmap(train)`` hands ``resume`` the same all-batched state as :func:`fit_seeds` does, and
    the two share one compiled program.
    """
    true = jnp.ravel(key)[0] == jnp.ravel(key)[0]
    return jax.tree.map(lambda x: jax.lax.select(jnp.broadcast_to(true, x.shape), x, x), tree)


def ends_phase1(cfg: TrainConfig, chunk: Chunk) -> bool:
    """The phase-1 chunk after which the switch to phase 2 happens."""
    return chunk.phase == 1 and chunk.end == cfg.phase1_epochs and cfg.phase2_epochs > 0


# ---------------------------------------------------------------------------------------
# The resumable driver
def setup_fingerprint(cfg: TrainConfig, model_cfg: ModelConfig, system: System, seeds) -> str:
    """Hash of what shapes a training run besides the data: configs, system name, seeds."""
    train = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "seed"}
    blob = json.dumps(dict(train=train, model=dataclasses.asdict(model_cfg), system=system.name,
                           seeds=[int(s) for s in seeds]), sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def fit_seeds(system: System, model_cfg: ModelConfig, cfg: TrainConfig, raw: dict, seeds, ckpt_dir=None,
              fingerprint: str = "", progress: bool = True, until_epoch: int | None = None) -> list[tuple]:
    """Train one model per seed (``jax.random.PRNGKey(seed)``), all seeds in one vmapped call per chunk.

    The seed axis is split over every device of every process (``occam_jax.sharding``: padded
    to a multiple of the device count by repeating the last seed, the copies dropped), the
    dataset replicated; on one device this is ``jax.vmap(train)``.  Python loops only over the
    chunks of ``cfg.checkpoint_every`` epochs; after each, the vmapped :class:`TrainState` of
    the real seeds is gathered and saved under ``ckpt_dir`` (if given), tagged with
    ``fingerprint`` (the caller's hash of config and data) and the setup (configs, seeds), so a
    checkpoint does not depend on the device count.  A later call resumes from the latest
    checkpoint and gives bit-identical results; a checkpoint from other inputs raises
    :class:`occam_jax.checkpoint.StaleOutputError`.  ``until_epoch`` stops after the last chunk
    that ends at or before it (a time-boxed run that a later call resumes).  Returns
    ``[(model, phase1_model, log), ...]`` per seed, ``log`` a list of per-chunk dicts (epoch,
    phase, train_loss, phase1_mse, filter_mse, filter_unseen_mse); every process gets all seeds.
    """
    from tqdm.auto import tqdm

    from occam_jax import checkpoint, sharding

    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("fit_seeds needs at least one seed")
    n = len(seeds)
    trainer = make_train(cfg, model_cfg, system)
    keys = np.stack([np.asarray(jax.random.PRNGKey(s)) for s in seeds])
    if jax.device_count() > 1:
        place = lambda tree: sharding.shard_leading(tree)[0]  # noqa: E731
        raw = sharding.replicate(raw_fields(raw))
    else:  # plain arrays: the very program jax.vmap(trainer.train) compiles
        place = lambda tree: jax.tree.map(jnp.asarray, tree)  # noqa: E731
        raw = raw_fields(raw)
    step = jax.vmap(trainer.resume, in_axes=(0, None, None, None))  # the program vmap(train) runs
    meta = dict(fingerprint=fingerprint, setup=setup_fingerprint(cfg, model_cfg, system, seeds), seeds=seeds)
    stop = cfg.total_epochs if until_epoch is None else min(int(until_epoch), cfg.total_epochs)
    manager = checkpoint.TrainingCheckpoints(ckpt_dir) if ckpt_dir is not None else None
    real = lambda tree: jax.tree.map(lambda x: x[:n], sharding.gather(tree))  # noqa: E731  host, real seeds
    bar = None
    try:
        resuming = manager is not None and manager.latest() is not None
        if resuming:  # refuse stale output before any compile
            found = manager.read_meta()
            for k, v in meta.items():
                checkpoint.check_fingerprint(manager.directory, found.get(k), v, f"a training checkpoint ({k})")
        state, data = jax.vmap(trainer.start, in_axes=(0, None), out_axes=(0, None))(place(keys), raw)
        done = 0
        if resuming:
            host, found = manager.restore(real(state), expect=meta)
            state, done = place(host), int(found["epoch"])
        bar = tqdm(total=cfg.total_epochs, initial=done, desc=f"train x{n}", unit="epoch",
                   disable=not progress or jax.process_index() != 0)
        for chunk in trainer.chunks:
            if chunk.start < done:
                continue
            if chunk.end > stop:
                break
            state = step(state, data, jnp.int32(chunk.index), jnp.int32(chunk.index + 1))
            done = chunk.end
            if manager is not None:
                manager.save(done, real(state), dict(meta, epoch=done))
            bar.update(chunk.n_epochs)
            loss = real(state.log.train_loss)[:, chunk.index]
            bar.set_postfix(phase=chunk.phase, loss=f"{loss.mean():.4f}")
    finally:
        if bar is not None:
            bar.close()
        if manager is not None:
            manager.close()
    host = real(trainer.finish(state))
    out = []
    for i in range(n):
        model, phase1, log = jax.tree.map(lambda x: jnp.asarray(x[i]), host)
        out.append((model, phase1, log.records(done)))
    return out
