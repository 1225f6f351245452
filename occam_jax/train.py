"""Meta-training of the basis network, in the two phases of the paper.

Phase 1: plain regression y ~= Phi^T w_shared with one weight vector shared by all tasks.
Phase 2: per task, run the Kalman filter from the learned prior over a random subset of the
task's points in random order, then score the final weights on *all* the task's points
("filter-then-predict"); the gradient flows into the network, the prior and the noise factors.
A second phase-2 loss, ``"nll"``, is the ALPaCA-style predictive negative log-likelihood.

Epochs and the batches inside them are ``lax.scan`` loops in one jitted program; Python only
loops over chunks of epochs to show progress and write orbax checkpoints, from which an
interrupted run resumes.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from occam_jax.filter import Belief, filter_sequence
from occam_jax.model import OccamModel, reset_priors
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
    Returns (loss over all points, loss over the unseen points).
    """
    phi = task_phi(model, g, t, h)
    B = y.shape[0]
    if n_seen is None:
        k_n, k_perm = jax.random.split(key)
        n = jax.random.randint(k_n, (), 1, B)
        order = jax.random.permutation(k_perm, B)
    else:
        n, order = n_seen, jnp.arange(B)
    seen = jnp.zeros(B, bool).at[order].set(jnp.arange(B) < n)
    prior = Belief(model.prior_mean, model.prior_cov())
    post = filter_sequence(prior, phi[order], y[order], model.Q(), model.R(), (jnp.arange(B) < n) & valid[order])
    mean = jnp.einsum("pbm,b->pm", phi, post.mean)
    if kind == "mse":
        per_point = jnp.mean((mean - y) ** 2, -1)
    else:
        cov = jnp.einsum("pbm,bc,pcn->pmn", phi, post.cov, phi) + model.R()
        chol = jnp.linalg.cholesky(cov)
        r = jax.scipy.linalg.solve_triangular(chol, (y - mean)[..., None], lower=True)[..., 0]
        logdet = 2 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), -1)
        per_point = 0.5 * (jnp.sum(r**2, -1) + logdet) / y.shape[-1]
    return _masked_mean(per_point, valid), _masked_mean(per_point, valid & ~seen)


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


def make_run_epochs(phase: int, cfg: TrainConfig, optimizer) -> Callable:
    """jitted fn(model, opt_state, key, data, n_epochs) -> (model, opt_state, key, per-epoch losses)."""
    loss_fn = batch_loss(phase, cfg.phase2_loss)
    grad_fn = jax.value_and_grad(loss_fn)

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

    return jax.jit(run, static_argnames="n_epochs")


@jax.jit
def validation_losses(model: OccamModel, data: TrainData) -> dict:
    """Phase-1 MSE, and phase-2 filter-on-first-half losses (all points, unseen half)."""
    B = data.y.shape[1]
    p1 = jax.vmap(lambda *a: phase1_task_loss(model, *a))(data.gains, data.task, data.history, data.y, data.valid)
    full, unseen = jax.vmap(lambda *a: phase2_task_loss(model, *a, key=None, n_seen=B // 2))(
        data.gains, data.task, data.history, data.y, data.valid)
    return dict(phase1_mse=jnp.mean(p1), filter_mse=jnp.mean(full), filter_unseen_mse=jnp.mean(unseen))


# ---------------------------------------------------------------------------------------
def fit(model: OccamModel, train: TrainData, val: TrainData, cfg: TrainConfig, ckpt_dir=None,
        progress: bool = True, until_epoch: int | None = None):
    """Run phase 1 then phase 2, checkpointing every ``cfg.checkpoint_every`` epochs.

    Returns (final model, phase-1 model (for the no-meta ablation), log: list of dicts).
    Resumes from the latest checkpoint in ``ckpt_dir`` if there is one; ``until_epoch`` stops
    early (a time-boxed run that a later call resumes).
    """
    from tqdm.auto import tqdm

    from occam_jax import checkpoint

    opts = {1: optax.adam(cfg.phase1_lr), 2: optax.adam(cfg.phase2_lr)}
    runners = {p: make_run_epochs(p, cfg, opts[p]) for p in (1, 2)}
    total = cfg.phase1_epochs + cfg.phase2_epochs
    key = jax.random.PRNGKey(cfg.seed)
    epoch, log, phase1_model = 0, [], None
    opt_state = opts[1].init(trainable(model, 1))
    manager = checkpoint.TrainingCheckpoints(ckpt_dir) if ckpt_dir is not None else None
    if manager is not None and manager.latest() is not None:
        template = dict(model=model, phase1_model=model, opt1=opt_state,
                        opt2=opts[2].init(trainable(model, 2)), key=key)
        state, meta = manager.restore(template)
        model, key, epoch, log = state["model"], state["key"], meta["epoch"], meta["log"]
        phase1_model = state["phase1_model"] if epoch >= cfg.phase1_epochs else None
        opt_state = state["opt1"] if epoch < cfg.phase1_epochs else state["opt2"]

    stop = total if until_epoch is None else min(until_epoch, total)
    bar = tqdm(total=total, initial=epoch, desc="train", unit="epoch", disable=not progress)
    while epoch < stop:
        phase = 1 if epoch < cfg.phase1_epochs else 2
        end = cfg.phase1_epochs if phase == 1 else total
        n = min(cfg.checkpoint_every, end - epoch, stop - epoch)
        model, opt_state, key, losses = runners[phase](model, opt_state, key, train, n_epochs=n)
        epoch += n
        val_losses = {k: float(v) for k, v in validation_losses(model, val).items()}
        log.append(dict(epoch=epoch, phase=phase, train_loss=float(losses[-1]), **val_losses))
        if phase == 1 and epoch == cfg.phase1_epochs and cfg.phase2_epochs > 0:
            # the switch: keep phase 1's result (no-meta uses it), prior mean = shared weights
            phase1_model = model
            model = reset_priors(model)
            opt_state = opts[2].init(trainable(model, 2))
        bar.update(n)
        bar.set_postfix(phase=phase, loss=f"{float(losses[-1]):.4f}")
        if manager is not None:
            in_phase2 = epoch >= cfg.phase1_epochs
            manager.save(epoch, dict(model=model, phase1_model=phase1_model if in_phase2 else model,
                                     opt1=opts[1].init(trainable(model, 1)) if in_phase2 else opt_state,
                                     opt2=opt_state if in_phase2 else opts[2].init(trainable(model, 2)), key=key),
                         dict(epoch=epoch, log=log))
    bar.close()
    if phase1_model is None:  # no phase 2 (yet)
        phase1_model = model
    return model, phase1_model, log

