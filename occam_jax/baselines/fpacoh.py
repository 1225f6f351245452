"""F-PACOH (MAP): a GP prior with a neural mean and a neural feature-map kernel, meta-learned with a
functional KL to a hyper-prior GP (Rothfuss et al.; supp. Table 4 for Branin and Hartmann).

Prior: ``f ~ GP(m(x), k(x, x'))`` with ``m`` an MLP (tanh, ``mean_hidden``) and
``k(x, x') = s * exp(-|(h(x) - h(x')) / l|^2 / 2)``, ``h`` an MLP (tanh, ``kernel_hidden``) to
``feature_dim`` features, ARD lengthscales ``l``; Gaussian likelihood with noise >= 1e-3.
Inputs are the normalised gains standardised with the meta-training statistics; the target is the
reward ``r . y_scaled``, standardised the same way.

Meta-objective per step, over ``task_batch`` tasks drawn with replacement from the n training
tasks, each with m valid points::

    sum_tasks  -MLL_avg / B  +  prior_factor * (1/sqrt(n) + 1/(n m)) * KL / B

``MLL_avg`` is the task's exact log marginal likelihood divided by m, divided by m once more with
``mll_divide_twice`` (the default, as the reference implementation the paper used), and ``KL`` is
``KL(prior at X || hyper-prior at X)`` on a measurement set X of ``n_kl`` points: up to half of
them drawn (without replacement) from the task's inputs, the rest uniform over the gain box.  The
hyper-prior is a zero-mean GP with squared-exponential kernel, lengthscale 0.2 and output scale
2.0 in the standardised inputs, plus 1e-3 on the diagonal.  Optimiser: AdamW with the weight
decay on every parameter, ``n_steps`` steps, all in one ``lax.scan``.

Online: the exact GP posterior of the learned prior on all valid points so far (padded, masked),
acquisition ``mean + beta_t * std`` of the predictive reward over uniform candidates.  The posterior
is kept as an inverse Cholesky factor that grows by one row per observation (:func:`gp.append`), so a
trial costs one (N, N) x (N, K) matmul over the K candidates instead of a factorisation and a
triangular solve.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from occam_jax.baselines.gp import (Whitened, append, condition, gaussian_kl, log_marginal, predict, rbf, rbf_matmul,
                                  whitened_empty, whitened_predict)
from occam_jax.baselines.lkgp import adapt_info, gains_ok, ring_push
from occam_jax.model import Scalers
from occam_jax.search import SearchConfig, candidates
from occam_jax.system import Context

__all__ = ["FPACOHAdapter", "FPACOHConfig", "FPACOHModel", "FPACOHState", "TABLE4", "f_pacoh", "functional_kl",
           "make_fpacoh_train"]

# supp. Table 4 (layers (32, 32, 32) and 2500 fitting iterations for both)
TABLE4 = {
    "branin": dict(weight_decay=3e-5, prior_factor=0.06, feature_dim=5),
    "hartmann": dict(weight_decay=0.03, prior_factor=0.23, feature_dim=6),
}


@dataclasses.dataclass(frozen=True)
class FPACOHConfig:
    gain_dim: int
    cost_weights: tuple[float, ...]
    invert_metrics: tuple[bool, ...]
    mean_hidden: tuple[int, ...] = (32, 32, 32)
    kernel_hidden: tuple[int, ...] = (32, 32, 32)
    feature_dim: int = 5
    n_steps: int = 2500
    lr: float = 1e-3
    weight_decay: float = 3e-5
    prior_factor: float = 0.06
    task_batch: int = 5
    n_kl: int = 20
    train_data_in_kl: bool = True
    prior_lengthscale: float = 0.2
    prior_outputscale: float = 2.0
    prior_jitter: float = 1e-3
    kl_jitter: float = 1e-4  # added to the learned prior's covariance at the measurement set (float32)
    noise_floor: float = 1e-3
    # True (the reference implementation the paper's authors ran): the per-point log-likelihood is
    # divided by m once more, -MLL / (B m^2); False: the F-PACOH objective's -MLL / (B m)
    mll_divide_twice: bool = True

    def __post_init__(self):
        if len(self.cost_weights) != len(self.invert_metrics) or not self.cost_weights:
            raise ValueError("FPACOHConfig: cost_weights and invert_metrics need one entry per metric")
        if min(self.gain_dim, self.feature_dim, self.n_kl, self.task_batch) < 1 or self.n_steps < 0:
            raise ValueError("FPACOHConfig: gain_dim, feature_dim, n_kl, task_batch must be >= 1, n_steps >= 0")

    @classmethod
    def for_system(cls, system, **overrides) -> "FPACOHConfig":
        """Table 4's values for Branin / Hartmann (Branin's for other gain-only systems)."""
        if system.history_length * system.history_dim > 0 or system.task_dim > 0:
            raise ValueError(f"F-PACOH models f(gains) only; {system.name} has a history or task context")
        base = dict(TABLE4.get(system.name, TABLE4["branin"]))
        base.update(overrides)
        return cls(gain_dim=system.n_gains, cost_weights=tuple(system.cost_weights),
                   invert_metrics=tuple(system.invert_metrics), **base)


def _torch_uniform(key, shape, dtype=jnp.float32):
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)) with fan_in = shape[0] (PyTorch's Linear default)."""
    return jax.random.uniform(key, shape, dtype, -1.0, 1.0) / math.sqrt(shape[0])


class _MLP(nn.Module):
    """tanh hidden layers, linear output, PyTorch's default initialisation."""

    hidden: tuple[int, ...]
    out: int

    @nn.compact
    def __call__(self, x):
        sizes = self.hidden + (self.out,)
        fan_in = x.shape[-1]
        for i, n in enumerate(sizes):
            b = 1.0 / math.sqrt(fan_in)
            x = nn.Dense(n, kernel_init=_torch_uniform,
                         bias_init=lambda k, s, d=jnp.float32, b=b: jax.random.uniform(k, s, d, -b, b))(x)
            if i < len(sizes) - 1:
                x = jnp.tanh(x)
            fan_in = n
        return x


@struct.dataclass
class FPACOHModel:
    """A meta-learned GP prior.  ``config`` is static."""

    mean_params: dict
    kernel_params: dict
    raw_lengthscale: jax.Array  # (F,)
    raw_outputscale: jax.Array  # ()
    raw_noise: jax.Array  # ()
    x_mean: jax.Array  # (G,) statistics of the normalised gains in the meta-training data
    x_std: jax.Array  # (G,)
    t_mean: jax.Array  # () statistics of the reward r . y_scaled
    t_std: jax.Array  # ()
    scalers: Scalers  # the metric scaling y_scaled of the meta-training data
    config: FPACOHConfig = struct.field(pytree_node=False)

    # -- prior ---------------------------------------------------------------------------
    def mean_fn(self, xn):
        """Prior mean (N,) at standardised inputs (N, G)."""
        return _MLP(self.config.mean_hidden, 1).apply({"params": self.mean_params}, xn)[..., 0]

    def feature_fn(self, xn):
        return _MLP(self.config.kernel_hidden, self.config.feature_dim).apply({"params": self.kernel_params}, xn)

    def kernel(self, fa, fb):
        """(N, K) kernel of features (N, F), (K, F); a matmul (:func:`gp.rbf_matmul`)."""
        return rbf_matmul(fa, fb, jax.nn.softplus(self.raw_lengthscale), jax.nn.softplus(self.raw_outputscale))

    def noise(self):
        return jax.nn.softplus(self.raw_noise) + self.config.noise_floor

    def outputscale(self):
        return jax.nn.softplus(self.raw_outputscale)

    # -- data ----------------------------------------------------------------------------
    def standardise(self, gains_unit):
        return (gains_unit - self.x_mean) / self.x_std

    def target(self, metrics_raw):
        """Standardised reward () of raw metrics (M,)."""
        mask = jnp.asarray(self.config.invert_metrics, bool)
        y = self.scalers.scale_metrics(jnp.where(mask, 1.0 / (1.0 + metrics_raw), metrics_raw))
        t = y @ jnp.asarray(self.config.cost_weights, jnp.float32)
        return (t - self.t_mean) / self.t_std

    def posterior_predict(self, x_train, t_train, mask, x_test):
        """Predictive mean and std (with noise) of the reward at standardised x_test (K, G), in reward units."""
        f_tr, f_te = self.feature_fn(x_train), self.feature_fn(x_test)
        post = condition(self.kernel(f_tr, f_tr), t_train - self.mean_fn(x_train), self.noise(), mask)
        res, var = predict(post, self.kernel(f_tr, f_te), jnp.full((x_test.shape[0],), self.outputscale()))
        return self._reward_units(self.mean_fn(x_test) + res, var)

    def whitened_predict(self, feats, post: Whitened, x_test):
        """:meth:`posterior_predict` from an incremental posterior: ``feats`` (N, F) the features of its
        points, ``post`` built by :func:`gp.append` with :meth:`kernel`."""
        res, var = whitened_predict(post, self.kernel(feats, self.feature_fn(x_test)),
                                    jnp.full((x_test.shape[0],), self.outputscale()))
        return self._reward_units(self.mean_fn(x_test) + res, var)

    def _reward_units(self, mean, var):
        """Standardised latent mean and variance -> predictive mean and std (with noise) of the reward."""
        return mean * self.t_std + self.t_mean, jnp.sqrt(var + self.noise()) * self.t_std


# ---------------------------------------------------------------------------------------
# Meta-training
def functional_kl(mean_q, cov_q, x_kl, lengthscale: float, outputscale: float, jitter: float):
    """KL( N(mean_q, cov_q) || hyper-prior N(0, SE(x_kl) + jitter I) ).  ()."""
    K_p = rbf(x_kl, x_kl, jnp.full((x_kl.shape[-1],), lengthscale), outputscale)
    K_p = K_p + jitter * jnp.eye(x_kl.shape[0])
    return gaussian_kl(mean_q, cov_q, jnp.zeros_like(mean_q), K_p)


def _measurement_set(key, x, mask, cfg: FPACOHConfig, x_mean, x_std):
    """(n_kl, G) standardised points: up to n_kl // 2 of the task's valid inputs, the rest uniform."""
    k_pick, k_u = jax.random.split(key)
    n_half = cfg.n_kl // 2 if cfg.train_data_in_kl else 0
    uniform = (jax.random.uniform(k_u, (cfg.n_kl, cfg.gain_dim)) - x_mean) / x_std
    if n_half == 0:
        return uniform
    n_half = min(n_half, x.shape[0])
    score = jnp.where(mask, jax.random.gumbel(k_pick, mask.shape), -jnp.inf)
    _, idx = jax.lax.top_k(score, n_half)
    picked = jnp.where(mask[idx][:, None], x[idx], uniform[:n_half])
    return jnp.concatenate([picked, uniform[n_half:]], 0)


def _init_model(key, cfg: FPACOHConfig, stats, scalers) -> FPACOHModel:
    k_m, k_k = jax.random.split(key)
    x0 = jnp.zeros((1, cfg.gain_dim))
    z = jnp.zeros((), jnp.float32)
    return FPACOHModel(
        mean_params=_MLP(cfg.mean_hidden, 1).init(k_m, x0)["params"],
        kernel_params=_MLP(cfg.kernel_hidden, cfg.feature_dim).init(k_k, x0)["params"],
        raw_lengthscale=jnp.zeros((cfg.feature_dim,)), raw_outputscale=z, raw_noise=z,
        scalers=scalers, config=cfg, **stats)


_TRAINABLE = ("mean_params", "kernel_params", "raw_lengthscale", "raw_outputscale", "raw_noise")


def task_loss(model: FPACOHModel, x, t, mask, key, n_tasks: int):
    """One task's term of the meta-objective (x (P, G) standardised, t (P,), mask (P,))."""
    cfg = model.config
    P = x.shape[0]
    m = jnp.maximum(jnp.sum(mask), 1).astype(jnp.float32)
    x_kl = _measurement_set(key, x, mask, cfg, model.x_mean, model.x_std)
    x_all = jnp.concatenate([x, x_kl], 0)  # one pass of each network over both point sets
    mean_all, f_all = model.mean_fn(x_all), model.feature_fn(x_all)
    K_all = model.kernel(f_all, f_all)
    lml = log_marginal(K_all[:P, :P], t - mean_all[:P], model.noise(), mask)
    cov_q = K_all[P:, P:] + cfg.kl_jitter * jnp.eye(cfg.n_kl)
    kl = functional_kl(mean_all[P:], cov_q, x_kl, cfg.prior_lengthscale, cfg.prior_outputscale, cfg.prior_jitter)
    B = cfg.task_batch
    mll = lml / m  # per-point average
    if cfg.mll_divide_twice:
        mll = mll / m
    return -mll / B + cfg.prior_factor * (1.0 / math.sqrt(n_tasks) + 1.0 / (n_tasks * m)) * kl / B


def make_fpacoh_train(cfg: FPACOHConfig) -> Callable:
    """``train(key, data, scalers) -> (FPACOHModel, losses (n_steps,))``, one jitted program.

    ``data``: a :class:`occam_jax.train.TrainData` (gains (N, P, G) in [0, 1], y (N, P, M) scaled
    metrics, valid (N, P)); ``scalers``: the Scalers that produced y (kept for online scaling).
    vmap over keys for several seeds: ``jax.vmap(train, in_axes=(0, None, None))``.
    """
    c = jnp.asarray(cfg.cost_weights, jnp.float32)
    opt = optax.adamw(cfg.lr, weight_decay=cfg.weight_decay)

    def train(key, data, scalers):
        gains, y = data.gains, data.y
        mask = jnp.asarray(data.valid, bool) & jnp.all(jnp.isfinite(y), -1) & jnp.all(jnp.isfinite(gains), -1)
        t = jnp.where(mask, jnp.nan_to_num(y) @ c, 0.0)
        w = mask[..., None].astype(jnp.float32)
        n_valid = jnp.maximum(jnp.sum(w), 1.0)
        x_mean = jnp.sum(gains * w, (0, 1)) / n_valid
        x_std = jnp.sqrt(jnp.sum((gains - x_mean) ** 2 * w, (0, 1)) / n_valid)
        x_std = jnp.maximum(x_std, 1e-6)
        t_mean = jnp.sum(t * mask) / n_valid
        t_std = jnp.maximum(jnp.sqrt(jnp.sum((t - t_mean) ** 2 * mask) / n_valid), 1e-6)
        xn = jnp.where(mask[..., None], (jnp.nan_to_num(gains) - x_mean) / x_std, 0.0)
        tn = jnp.where(mask, (t - t_mean) / t_std, 0.0)
        n_tasks = gains.shape[0]
        k_init, k_loop = jax.random.split(key)
        model = _init_model(k_init, cfg, dict(x_mean=x_mean, x_std=x_std, t_mean=t_mean, t_std=t_std), scalers)
        theta = {k: getattr(model, k) for k in _TRAINABLE}

        def loss_fn(theta, key):
            mdl = model.replace(**theta)
            k_idx, k_kl = jax.random.split(key)
            idx = jax.random.randint(k_idx, (cfg.task_batch,), 0, n_tasks)
            losses = jax.vmap(lambda i, k: task_loss(mdl, xn[i], tn[i], mask[i], k, n_tasks))(
                idx, jax.random.split(k_kl, cfg.task_batch))
            return jnp.sum(losses)

        def step(carry, key):
            theta, s = carry
            loss, g = jax.value_and_grad(loss_fn)(theta, key)
            finite = jnp.isfinite(loss) & jnp.all(jnp.asarray([jnp.all(jnp.isfinite(a)) for a in jax.tree.leaves(g)]))
            upd, s_new = opt.update(g, s, theta)
            theta_new = optax.apply_updates(theta, upd)
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)  # noqa: E731
            return (keep(theta_new, theta), keep(s_new, s)), loss

        (theta, _), losses = jax.lax.scan(step, (theta, opt.init(theta)), jax.random.split(k_loop, cfg.n_steps))
        return model.replace(**theta), losses

    return jax.jit(train)


# ---------------------------------------------------------------------------------------
# Online adapter
@struct.dataclass
class FPACOHState:
    trial: jax.Array  # () int32
    feats: jax.Array  # (N, F) kernel features of the valid observations' standardised gains
    post: Whitened  # the GP posterior on them (N slots, filled in order)
    n_obs: jax.Array  # ()
    previous: jax.Array  # (K, G)
    previous_valid: jax.Array  # (K,)
    n_previous: jax.Array  # ()

    @property
    def mask(self):
        """(N,) bool: the slots that hold an observation."""
        return self.post.mask


@struct.dataclass
class FPACOHAdapter:
    """The posterior grows by one point per valid observation (:func:`gp.append`, O(N^2)); a
    proposal is one (N, N) x (N, K) matmul over the candidates.  The first ``n_trials`` valid
    observations are kept (the evaluation loop runs exactly ``n_trials`` trials)."""

    model: FPACOHModel
    beta0: jax.Array
    beta_step: jax.Array
    search: SearchConfig = struct.field(pytree_node=False, default=SearchConfig())
    n_trials: int = struct.field(pytree_node=False, default=20)
    guaranteed: bool = struct.field(pytree_node=False, default=False)  # the original: uniform candidates only

    def init(self, context: Context, key=None) -> FPACOHState:
        del context, key
        cfg, N, K = self.model.config, self.n_trials, self.search.n_previous
        return FPACOHState(trial=jnp.zeros((), jnp.int32), feats=jnp.zeros((N, cfg.feature_dim)),
                           post=whitened_empty(N), n_obs=jnp.zeros((), jnp.int32),
                           previous=jnp.zeros((K, cfg.gain_dim)), previous_valid=jnp.zeros((K,), bool),
                           n_previous=jnp.zeros((), jnp.int32))

    def propose(self, state: FPACOHState, context: Context, key):
        del context
        pts, valid = candidates(key, self.model.config.gain_dim, state.previous,
                                state.previous_valid & self.guaranteed, self.search)
        mean, std = self.model.whitened_predict(state.feats, state.post, self.model.standardise(pts))
        beta = self.beta0 + self.beta_step * state.trial.astype(jnp.float32)
        score = jnp.where(valid & jnp.isfinite(mean + std), mean + beta * std, -jnp.inf)
        best = jnp.argmax(score)
        return pts[best], state, adapt_info(score[best], mean[best], std[best], beta)

    def observe(self, state: FPACOHState, gains_unit, metrics_raw, valid, key) -> FPACOHState:
        del key
        m = self.model
        g_ok = gains_ok(gains_unit)
        g = jnp.where(g_ok, jnp.clip(gains_unit, 0.0, 1.0), 0.5)
        t = m.target(metrics_raw)
        ok = jnp.asarray(valid, bool) & g_ok & jnp.isfinite(t) & (state.n_obs < self.n_trials)
        xn = m.standardise(g)[None]
        f = m.feature_fn(xn)
        slot = jnp.minimum(state.n_obs, self.n_trials - 1)
        post = append(state.post, slot, m.kernel(state.feats, f)[:, 0], m.outputscale(),
                      t - m.mean_fn(xn)[0], m.noise(), ok)
        previous, previous_valid, n_previous = ring_push(state.previous, state.previous_valid, state.n_previous,
                                                         g, g_ok)
        return state.replace(
            trial=state.trial + 1,
            feats=state.feats.at[slot].set(jnp.where(ok, f[0], state.feats[slot])),
            post=post,
            n_obs=state.n_obs + ok.astype(jnp.int32),
            previous=previous, previous_valid=previous_valid, n_previous=n_previous)


def f_pacoh(model: FPACOHModel, n_trials: int, search: SearchConfig = SearchConfig(), *,
            guaranteed: bool = False) -> FPACOHAdapter:
    """The online F-PACOH adapter; ``search`` gives the candidate count and the beta schedule."""
    if not isinstance(model, FPACOHModel):
        raise ValueError(f"f_pacoh needs an FPACOHModel (from make_fpacoh_train), got {type(model).__name__}")
    if n_trials < 1:
        raise ValueError(f"n_trials must be >= 1, got {n_trials}")
    return FPACOHAdapter(model=model, beta0=jnp.asarray(search.beta0, jnp.float32),
                         beta_step=jnp.asarray(search.beta_step, jnp.float32), search=search.static(),
                         n_trials=n_trials, guaranteed=guaranteed)
