"""Reptile baseline: a meta-learned initialisation of a plain MLP regressor, fine-tuned online.

Model: ``y_scaled ~= f_params(g, tau, enc(h))``, an MLP of the normalised gains, the scaled task
features and (for systems with a history window) an encoder's latent of the scaled history; the
output is the M standard-scaled inverted metrics.  Data layout and scalers are OCCAM's
(:class:`occam_jax.train.TrainData`, :class:`occam_jax.model.Scalers`).

Meta-training (one jitted program, a ``lax.scan`` over epochs and meta-steps):
for each meta-step take ``tasks_per_step`` tasks (vmapped); for each task copy the meta-parameters
phi and run ``inner_steps`` Adam(``inner_lr``) steps (a ``lax.scan``, fresh Adam state per task)
on the MSE of K random valid points of the task, K ~ U{1, ..., n_valid - 2} drawn once per task
and a fresh random subset of K points drawn for every inner step.  The adapted weights W_i give
the meta-"gradient" ``phi - mean_i W_i``, which an outer Adam(``meta_lr``) applies as if it were
a loss gradient (so phi moves towards the adapted weights).

Online (:class:`ReptileAdapter`): every trial re-adapts from phi with ``inner_steps`` full-batch
Adam steps on *all* valid observations so far (a buffer of static size with a validity mask), then
proposes the uniform candidate with the highest predicted mean reward ``r . y`` (no uncertainty).
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from occam_jax.model import MLP, ModelConfig, Scalers
from occam_jax.search import AdaptInfo, SearchConfig, candidates
from occam_jax.system import Context
from occam_jax.train import TrainData

__all__ = ["PAPER_SIZES", "ReptileAdapter", "ReptileConfig", "ReptileModel", "ReptileNet", "ReptileState",
           "adapt_params", "adapted_mse", "init_params", "inner_masks", "make_meta_step", "make_reptile_train",
           "masked_mse", "reptile", "reptile_model_config", "subset_masks"]

# supp. Table 3, by system name: network sizes, meta-training epochs and inner-loop steps.
# (The history buffer length of Table 3 belongs to the system, ``System.history_length``.)
PAPER_SIZES = {
    "branin": dict(hidden=(16, 16, 16), meta_epochs=35, inner_steps=10),
    "hartmann": dict(hidden=(32, 32, 32), meta_epochs=70, inner_steps=20),
    "racecar": dict(hidden=(32, 32, 32), encoder_hidden=(32, 32), latent_dim=15, meta_epochs=70, inner_steps=10),
    "quadrotor": dict(hidden=(64, 64, 32), encoder_hidden=(64, 64), latent_dim=25, meta_epochs=25, inner_steps=20),
    "quadruped": dict(hidden=(64, 64, 64), encoder_hidden=(64, 64), latent_dim=15, meta_epochs=35, inner_steps=20),
}
_NET_KEYS = ("hidden", "encoder_hidden", "latent_dim", "activation")


@dataclasses.dataclass(frozen=True)
class ReptileConfig:
    """Meta-training and online fine-tuning settings (the learning rates are not published)."""

    meta_epochs: int = 35  # passes over the training tasks
    inner_steps: int = 10  # Adam steps per task (training) and per trial (online)
    inner_lr: float = 1e-3
    meta_lr: float = 1e-3
    tasks_per_step: int = 1  # tasks averaged per meta-step (the original: 1)

    def __post_init__(self):
        if self.meta_epochs < 0 or self.inner_steps < 0:
            raise ValueError(f"meta_epochs and inner_steps must be >= 0, got {self.meta_epochs}, {self.inner_steps}")
        if self.tasks_per_step < 1:
            raise ValueError(f"tasks_per_step must be >= 1, got {self.tasks_per_step}")
        if self.inner_lr <= 0 or self.meta_lr <= 0:
            raise ValueError(f"learning rates must be > 0, got inner {self.inner_lr}, meta {self.meta_lr}")

    @classmethod
    def for_system(cls, name: str, **overrides) -> "ReptileConfig":
        """Table-3 epochs and inner steps of system ``name`` (plus ``overrides``)."""
        if name not in PAPER_SIZES:
            raise ValueError(f"no supp. Table 3 entry for {name!r}; choose from {sorted(PAPER_SIZES)}")
        sizes = {k: v for k, v in PAPER_SIZES[name].items() if k in ("meta_epochs", "inner_steps")}
        return cls(**{**sizes, **overrides})


def reptile_model_config(system, **overrides) -> ModelConfig:
    """The system's interface sizes with its Table-3 network sizes (``n_bases`` is unused)."""
    sizes = {k: v for k, v in PAPER_SIZES.get(system.name, {}).items() if k in _NET_KEYS}
    return ModelConfig.for_system(system, **{**sizes, **overrides})


class ReptileNet(nn.Module):
    """encode(history (..., H*D)) -> latent (..., L);  head(g (..., G), tau, latent) -> y (..., M)."""

    config: ModelConfig

    def setup(self):
        c = self.config
        if c.uses_history:
            self.encoder = MLP(c.encoder_hidden, c.latent_dim, c.activation)
        self.body = MLP(c.hidden, c.n_metrics, c.activation)

    def encode(self, history_flat):
        if not self.config.uses_history:
            return jnp.zeros(history_flat.shape[:-1] + (0,), history_flat.dtype)
        return self.encoder(history_flat)

    def head(self, gains, task, latent):
        lead = gains.shape[:-1]
        task = jnp.broadcast_to(task, lead + task.shape[-1:])
        latent = jnp.broadcast_to(latent, lead + latent.shape[-1:])
        return self.body(jnp.concatenate([gains, task, latent], axis=-1))

    def __call__(self, gains, task, history_flat):
        return self.head(gains, task, self.encode(history_flat))


def init_params(config: ModelConfig, key) -> dict:
    g = jnp.zeros((config.gain_dim,))
    t = jnp.zeros((config.task_dim,))
    h = jnp.zeros((config.history_length * config.history_dim,))
    # jitted: eager flax init would compile every random draw separately
    return jax.jit(lambda k: ReptileNet(config).init(k, g, t, h)["params"])(key)


@struct.dataclass
class ReptileModel:
    """Meta-learned initialisation phi + the scalers of the data.  ``config``/``train_config`` static."""

    params: dict
    scalers: Scalers
    config: ModelConfig = struct.field(pytree_node=False)
    train_config: ReptileConfig = struct.field(pytree_node=False, default=ReptileConfig())

    @property
    def net(self) -> ReptileNet:
        return ReptileNet(self.config)

    def predict(self, params, gains_unit, task, history_flat):
        """Scaled metrics (..., M) for normalised gains (..., G) and scaled task / flat history."""
        return self.net.apply({"params": params}, gains_unit, task, history_flat)

    def scale_metrics(self, metrics_raw):
        """Raw metrics (..., M) -> inverted, standard-scaled targets (..., M) (as OccamModel)."""
        mask = jnp.asarray(self.config.invert_metrics, bool)
        return self.scalers.scale_metrics(jnp.where(mask, 1.0 / (1.0 + metrics_raw), metrics_raw))

    def scale_context(self, context: Context):
        """Raw context -> (scaled task (T,), scaled flat history (H*D,)), as OccamModel.encode."""
        s, c = self.scalers, self.config
        task = s.scale_task(context.task) if c.task_dim else jnp.asarray(context.task, jnp.float32)
        if c.uses_history:
            h = s.scale_history(context.history).reshape(-1)
        else:
            h = jnp.zeros((0,), jnp.float32)
        return task, h


# ---------------------------------------------------------------------------------------
# Losses and the inner loop
def masked_mse(net: ReptileNet, params, gains, task, history, y, mask):
    """Mean over the points with ``mask`` of the mean squared error over metrics; (P, ...) inputs."""
    pred = net.apply({"params": params}, gains, task, history)
    per_point = jnp.mean((pred - y) ** 2, -1)
    m = mask.astype(per_point.dtype)
    return jnp.sum(jnp.where(mask, per_point, 0.0)) / jnp.maximum(jnp.sum(m), 1.0)


def adapt_params(net: ReptileNet, params, gains, task, history, y, masks, lr: float):
    """Adam(lr) from ``params``, one step per row of ``masks`` (S, P) on the masked MSE.

    Points outside the mask never influence the result (their inputs are zeroed first, so even
    NaNs there are harmless).  S = 0 returns ``params`` unchanged.
    """
    keep = jnp.any(masks, 0)
    clean = lambda x: jnp.where(keep.reshape(keep.shape + (1,) * (x.ndim - 1)), jnp.nan_to_num(x), 0.0)  # noqa
    gains, task, history, y = clean(gains), clean(task), clean(history), clean(y)
    opt = optax.adam(lr)
    grad = jax.grad(masked_mse, argnums=1)

    def step(carry, mask):
        p, s = carry
        g = grad(net, p, gains, task, history, y, mask)
        u, s = opt.update(g, s, p)
        return (optax.apply_updates(p, u), s), None

    (params, _), _ = jax.lax.scan(step, (params, opt.init(params)), masks)
    return params


def subset_masks(u, scores, valid):
    """Training subsets from uniform draws: K = 1 + floor(u * max(n_valid - 2, 1)), i.e.
    K ~ U{1..max(n_valid-2, 1)} once per task, then per step the K valid points with the smallest
    ``scores``.  u (), scores (S, B) uniform in [0, 1), valid (B,) -> masks (S, B)."""
    k_max = jnp.maximum(jnp.sum(valid) - 2, 1)
    K = jnp.minimum(1 + jnp.floor(u * k_max).astype(jnp.int32), k_max)
    score = jnp.where(valid, scores, 2.0)
    rank = jnp.sum(score[..., None, :] < score[..., :, None], -1)  # (S, B); compiles faster than two sorts
    return valid & (rank < K)


def inner_masks(key, valid, n_steps: int):
    """:func:`subset_masks` with fresh draws; (S, B)."""
    k_u, k_s = jax.random.split(key)
    return subset_masks(jax.random.uniform(k_u), jax.random.uniform(k_s, (n_steps, valid.shape[0])), valid)


def make_meta_step(cfg: ReptileConfig, config: ModelConfig) -> Callable:
    """fn(phi, opt_state, batch (TrainData of n tasks), u (n,), scores (n, S, B)) -> (phi, opt_state, MSE).

    W_i = inner Adam on task i with the subsets of :func:`subset_masks` (u, scores: uniform draws);
    the outer Adam takes ``phi - mean_i W_i`` as its gradient.  MSE: before adaptation.
    """
    net = ReptileNet(config)
    meta_opt = optax.adam(cfg.meta_lr)

    def inner(phi, g, t, h, y, v, u, scores):
        return adapt_params(net, phi, g, t, h, y, subset_masks(u, scores, v), cfg.inner_lr)

    def step(phi, opt_state, batch: TrainData, u, scores):
        W = jax.vmap(inner, in_axes=(None,) + (0,) * 7)(phi, batch.gains, batch.task, batch.history, batch.y,
                                                        batch.valid, u, scores)
        meta_grad = jax.tree.map(lambda p, w: p - jnp.mean(w, 0), phi, W)
        updates, opt_state = meta_opt.update(meta_grad, opt_state, phi)
        loss = jnp.mean(jax.vmap(lambda *a: masked_mse(net, phi, *a))(batch.gains, batch.task, batch.history,
                                                                         batch.y, batch.valid))
        return optax.apply_updates(phi, updates), opt_state, loss

    return step


def make_reptile_train(cfg: ReptileConfig, config: ModelConfig, with_losses: bool = False) -> Callable:
    """Jitted ``train(key, data: TrainData, scalers) -> ReptileModel``; vmappable over ``key`` (seeds).

    One program: ``meta_epochs`` epochs, each a random order of the N tasks in meta-steps of
    ``tasks_per_step``.  With ``with_losses`` it returns ``(model, losses (meta_epochs,))``, the
    mean pre-adaptation training MSE of each epoch.
    """
    step = make_meta_step(cfg, config)
    meta_opt = optax.adam(cfg.meta_lr)

    def train(key, data: TrainData, scalers: Scalers):
        n = data.n_tasks
        tps = min(cfg.tasks_per_step, n)
        n_steps = n // tps
        k_init, k_run = jax.random.split(key)
        phi = init_params(config, k_init)

        B = data.valid.shape[1]

        def epoch(carry, k):
            phi, opt_state = carry
            # all of an epoch's random draws at once (PRNG inside the nested loops compiles slowly)
            k_perm, k_u, k_s = jax.random.split(k, 3)
            order = jax.random.permutation(k_perm, n)[: n_steps * tps].reshape(n_steps, tps)
            u = jax.random.uniform(k_u, (n_steps, tps))
            scores = jax.random.uniform(k_s, (n_steps, tps, cfg.inner_steps, B))

            def meta(c, inputs):
                idx, u, sc = inputs
                batch = jax.tree.map(lambda x: x[idx], data)
                phi, s, loss = step(*c, batch, u, sc)
                return (phi, s), loss

            carry, losses = jax.lax.scan(meta, (phi, opt_state), (order, u, scores))
            return carry, jnp.mean(losses)

        (phi, _), losses = jax.lax.scan(epoch, (phi, meta_opt.init(phi)), jax.random.split(k_run, cfg.meta_epochs))
        model = ReptileModel(params=phi, scalers=scalers, config=config, train_config=cfg)
        return (model, losses) if with_losses else model

    return jax.jit(train)


def adapted_mse(model: ReptileModel, data: TrainData, n_context: int, inner_steps: int | None = None,
                inner_lr: float | None = None):
    """Validation: per task, fine-tune on its first ``n_context`` points (as online), MSE on the rest; ()."""
    cfg = model.train_config
    steps = cfg.inner_steps if inner_steps is None else inner_steps
    lr = cfg.inner_lr if inner_lr is None else inner_lr
    B = data.y.shape[1]
    seen = jnp.arange(B) < n_context

    def one(g, t, h, y, v):
        p = adapt_params(model.net, model.params, g, t, h, y, jnp.broadcast_to(v & seen, (steps, B)), lr)
        return masked_mse(model.net, p, g, t, h, y, v & ~seen)

    return jnp.mean(jax.vmap(one)(data.gains, data.task, data.history, data.y, data.valid))


# ---------------------------------------------------------------------------------------
# Online adapter
@struct.dataclass
class ReptileState:
    """Buffer of N observations (N = the trial count) with a validity mask, and the current context."""

    gains: jax.Array  # (N, G) normalised
    task: jax.Array  # (N, T) scaled
    history: jax.Array  # (N, H*D) scaled, flat
    y: jax.Array  # (N, M) scaled inverted metrics
    valid: jax.Array  # (N,) bool
    count: jax.Array  # () int32, valid observations written so far
    trial: jax.Array  # () int32, observe() calls so far
    cur_task: jax.Array  # (T,) context of the last proposal
    cur_history: jax.Array  # (H*D,)
    previous: jax.Array  # (K, G) ring buffer of the in-box gains run so far (guaranteed candidates)
    previous_valid: jax.Array  # (K,) bool
    n_previous: jax.Array  # () int32


@struct.dataclass
class ReptileAdapter:
    """Re-adapt from the meta-initialisation on all valid data every trial; greedy mean-reward search.

    Candidates: ``search.n_samples`` uniform gains, plus (``guaranteed=True``, the authors' robot
    runners) the previous gains and ``search.n_jitter`` jittered copies of each.
    """

    model: ReptileModel
    inner_lr: jax.Array  # () traced: one compiled program serves every learning rate
    n_buffer: int = struct.field(pytree_node=False, default=20)
    inner_steps: int = struct.field(pytree_node=False, default=10)
    search: SearchConfig = struct.field(pytree_node=False, default=SearchConfig().static())  # sizes only
    guaranteed: bool = struct.field(pytree_node=False, default=False)

    def init(self, context: Context, key=None) -> ReptileState:
        del key
        c = self.model.config
        task, hist = (jnp.nan_to_num(x) for x in self.model.scale_context(context))
        N = self.n_buffer
        return ReptileState(
            gains=jnp.zeros((N, c.gain_dim)), task=jnp.zeros((N, c.task_dim)),
            history=jnp.zeros((N, hist.shape[-1])), y=jnp.zeros((N, c.n_metrics)), valid=jnp.zeros((N,), bool),
            count=jnp.zeros((), jnp.int32), trial=jnp.zeros((), jnp.int32), cur_task=task, cur_history=hist,
            previous=jnp.zeros((self.search.n_previous, c.gain_dim)),
            previous_valid=jnp.zeros((self.search.n_previous,), bool), n_previous=jnp.zeros((), jnp.int32),
        )

    def adapted_params(self, state: ReptileState):
        """The meta-initialisation fine-tuned on the buffer's valid observations."""
        masks = jnp.broadcast_to(state.valid, (self.inner_steps,) + state.valid.shape)
        return adapt_params(self.model.net, self.model.params, state.gains, state.task, state.history, state.y,
                            masks, self.inner_lr)

    def propose(self, state: ReptileState, context: Context, key):
        task, hist = self.model.scale_context(context)
        ok = jnp.all(jnp.isfinite(task)) & jnp.all(jnp.isfinite(hist))
        task = jnp.where(ok, task, state.cur_task)
        hist = jnp.where(ok, hist, state.cur_history)
        params = self.adapted_params(state)
        cands, valid = candidates(key, self.model.config.gain_dim, state.previous,
                                  state.previous_valid & self.guaranteed, self.search)
        latent = self.model.net.apply({"params": params}, hist, method=ReptileNet.encode)
        pred = self.model.net.apply({"params": params}, cands, task, latent, method=ReptileNet.head)
        reward = pred @ jnp.asarray(self.model.config.cost_weights, pred.dtype)
        reward = jnp.where(valid & jnp.isfinite(reward), reward, -jnp.inf)
        best = jnp.argmax(reward)
        z = jnp.zeros((), jnp.float32)
        info = AdaptInfo(score=reward[best], mean_reward=reward[best], std_reward=z, beta=z,
                         p_survive=jnp.ones(()), fallback=jnp.zeros((), bool))
        return cands[best], state.replace(cur_task=task, cur_history=hist), info

    def observe(self, state: ReptileState, gains_unit, metrics_raw, valid, key) -> ReptileState:
        del key
        y = self.model.scale_metrics(metrics_raw)
        g_ok = jnp.all(jnp.isfinite(gains_unit) & (gains_unit >= -1e-6) & (gains_unit <= 1 + 1e-6))
        ok = jnp.asarray(valid, bool) & g_ok & jnp.all(jnp.isfinite(y))
        slot = state.count % self.n_buffer
        g = jnp.where(g_ok, jnp.clip(gains_unit, 0.0, 1.0), 0.5)

        def put(buf, x):
            return buf.at[slot].set(jnp.where(ok, x, buf[slot]))

        k = state.n_previous % self.search.n_previous
        return state.replace(
            previous=state.previous.at[k].set(jnp.where(g_ok, g, state.previous[k])),
            previous_valid=state.previous_valid.at[k].set(state.previous_valid[k] | g_ok),
            n_previous=state.n_previous + g_ok.astype(jnp.int32),
            gains=put(state.gains, g),
            task=put(state.task, state.cur_task),
            history=put(state.history, state.cur_history),
            y=put(state.y, jnp.nan_to_num(y)),
            valid=state.valid.at[slot].set(state.valid[slot] | ok),
            count=state.count + ok.astype(jnp.int32),
            trial=state.trial + 1,
        )


def reptile(model: ReptileModel, search_cfg: SearchConfig = SearchConfig(), n_trials: int = 20, *,
            inner_steps: int | None = None, inner_lr: float | None = None, guaranteed: bool = False) -> ReptileAdapter:
    """The Reptile adapter: a buffer of ``n_trials`` observations and ``search_cfg``'s candidate sizes
    (its beta and survival settings do not apply: the score is the mean reward); inner steps and
    learning rate default to the model's training settings.  ``guaranteed=True`` adds the previous
    gains and jittered copies to the candidates (the authors' robot runners; their benchmark
    runners searched uniform candidates only)."""
    if n_trials < 1:
        raise ValueError(f"n_trials must be >= 1, got {n_trials}")
    cfg = model.train_config
    steps = cfg.inner_steps if inner_steps is None else inner_steps
    if steps < 0:
        raise ValueError(f"inner_steps must be >= 0, got {steps}")
    return ReptileAdapter(model=model, n_buffer=n_trials, inner_steps=steps, search=search_cfg.static(),
                          guaranteed=guaranteed,
                          inner_lr=jnp.asarray(cfg.inner_lr if inner_lr is None else inner_lr, jnp.float32))
