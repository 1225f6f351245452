"""The OCCAM model: a basis network Phi(g, tau, history) and a Gaussian belief over its last layer.

``y_scaled ~= Phi(g, tau, h)^T w`` with Phi of shape (B, M) (B = n_bases, M = n_metrics).
The history window goes through an optional encoder once per context; the candidate gains
then only pass through the main MLP, so a search over thousands of gains encodes the
context once.

Everything a deployed model needs travels in one pytree, :class:`OccamModel`: network
parameters, the learned prior mean/covariance factor, the noise factors Q and R, the shared
phase-1 weights and the data scalers.  Its static part, :class:`ModelConfig`, is hashable.
"""
from __future__ import annotations

import dataclasses
import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from occam_jax.system import Context, System

_ACTIVATIONS = {"relu": nn.relu, "sigmoid": nn.sigmoid, "tanh": nn.tanh, "swish": nn.swish}


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Network sizes (supp. Table 2) and the system's interface sizes."""

    gain_dim: int
    n_metrics: int
    hidden: tuple[int, ...] = (16, 16, 16)
    n_bases: int = 5
    activation: str = "relu"
    history_length: int = 0
    history_dim: int = 0
    task_dim: int = 0
    encoder_hidden: tuple[int, ...] = ()
    latent_dim: int = 0
    cost_weights: tuple[float, ...] = ()
    invert_metrics: tuple[bool, ...] = ()
    survival_metric: int | None = None  # index of the system's 0/1 "survived" metric, if any

    def __post_init__(self):
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}; choose from {sorted(_ACTIVATIONS)}")
        if self.uses_history and self.latent_dim <= 0:
            raise ValueError("a model with a history window needs latent_dim > 0")

    @property
    def uses_history(self) -> bool:
        return self.history_length * self.history_dim > 0

    @classmethod
    def for_system(cls, system: System, **sizes) -> "ModelConfig":
        return cls(
            gain_dim=system.n_gains,
            n_metrics=system.n_metrics,
            history_length=system.history_length,
            history_dim=system.history_dim,
            task_dim=system.task_dim,
            cost_weights=tuple(system.cost_weights),
            invert_metrics=tuple(system.invert_metrics),
            survival_metric=system.survival_metric,
            **sizes,
        )


class MLP(nn.Module):
    """Dense layers with ``activation`` between them and a linear output of size ``out``."""

    hidden: tuple[int, ...]
    out: int
    activation: str = "relu"

    @nn.compact
    def __call__(self, x):
        dense = lambda n: nn.Dense(  # noqa: E731
            n, kernel_init=nn.initializers.xavier_uniform(), bias_init=nn.initializers.constant(0.01))
        for n in self.hidden:
            x = _ACTIVATIONS[self.activation](dense(n)(x))
        return dense(self.out)(x)


class BasisNet(nn.Module):
    """encode(history (H*D,)) -> latent (L,);  phi(g (G,), tau (T,), latent (L,)) -> (B, M)."""

    config: ModelConfig

    def setup(self):
        c = self.config
        if c.uses_history:
            self.encoder = MLP(c.encoder_hidden, c.latent_dim, c.activation)
        self.body = MLP(c.hidden, c.n_bases * c.n_metrics, c.activation)

    def encode(self, history_flat):
        if not self.config.uses_history:
            return jnp.zeros(history_flat.shape[:-1] + (0,), history_flat.dtype)
        return self.encoder(history_flat)

    def phi(self, gains, task, latent):
        c = self.config
        lead = gains.shape[:-1]
        task = jnp.broadcast_to(task, lead + task.shape[-1:])
        latent = jnp.broadcast_to(latent, lead + latent.shape[-1:])
        x = jnp.concatenate([gains, task, latent], axis=-1)
        return self.body(x).reshape(x.shape[:-1] + (c.n_bases, c.n_metrics))

    def __call__(self, gains, task, history_flat):
        return self.phi(gains, task, self.encode(history_flat))


@struct.dataclass
class Scalers:
    """Data normalisation, fitted on training data and stored with the model.

    gains: min-max over the system's gain box; metrics: standard scaling of the inverted
    metrics; history: per-feature min-max (no clipping: out-of-distribution contexts
    extrapolate); task: one scalar min-max with clipping (as the original).
    """

    gain_low: jax.Array  # (G,)
    gain_high: jax.Array  # (G,)
    metric_mean: jax.Array  # (M,)
    metric_std: jax.Array  # (M,)
    history_min: jax.Array  # (D,)
    history_max: jax.Array  # (D,)
    task_min: jax.Array  # ()
    task_max: jax.Array  # ()

    def gains_to_unit(self, g):
        return (g - self.gain_low) / (self.gain_high - self.gain_low)

    def gains_from_unit(self, u):
        return self.gain_low + u * (self.gain_high - self.gain_low)

    def scale_metrics(self, y_inverted):
        return (y_inverted - self.metric_mean) / self.metric_std

    def unscale_metrics(self, z):
        return z * self.metric_std + self.metric_mean

    def scale_history(self, h):
        return (h - self.history_min) / jnp.maximum(self.history_max - self.history_min, 1e-8)

    def scale_task(self, t):
        return jnp.clip((t - self.task_min) / jnp.maximum(self.task_max - self.task_min, 1e-8), 0.0, 1.0)


def fit_scalers(system: System, metrics_inverted, histories, tasks) -> Scalers:
    """Fit scalers on training arrays: metrics (..., M), histories (..., H, D), tasks (..., T)."""
    m = metrics_inverted.reshape(-1, system.n_metrics)
    D = system.history_dim
    h = histories.reshape(-1, D) if D else jnp.zeros((1, 0))
    t = tasks.reshape(-1) if system.task_dim else jnp.zeros((1,))
    low, high = system.gains.arrays()
    return Scalers(
        gain_low=low,
        gain_high=high,
        metric_mean=jnp.mean(m, 0),
        metric_std=jnp.maximum(jnp.std(m, 0), 1e-6),
        history_min=jnp.min(h, 0) if D else jnp.zeros((0,)),
        history_max=jnp.max(h, 0) if D else jnp.zeros((0,)),
        task_min=jnp.min(t) if system.task_dim else jnp.zeros(()),
        task_max=jnp.max(t) if system.task_dim else jnp.ones(()),
    )


@struct.dataclass
class OccamModel:
    """A trained (or untrained) OCCAM model.  Pure pytree; ``config`` is static."""

    params: dict
    last_layer: jax.Array  # (B,) shared weights of phase 1
    prior_mean: jax.Array  # (B,)
    prior_chol: jax.Array  # (B, B)  Sigma0 = L L^T
    q_chol: jax.Array  # (B, B)  Q = Lq Lq^T
    r_chol: jax.Array  # (M, M)  R = Lr Lr^T (+ a small floor)
    scalers: Scalers
    config: ModelConfig = struct.field(pytree_node=False)

    @property
    def net(self) -> BasisNet:
        return BasisNet(self.config)

    # -- noise and prior ------------------------------------------------------------------
    def prior_cov(self):
        L = jnp.tril(self.prior_chol)
        return L @ L.T

    def Q(self):
        L = jnp.tril(self.q_chol)
        return L @ L.T

    def R(self):
        L = jnp.tril(self.r_chol)
        return L @ L.T + 1e-4 * jnp.eye(self.config.n_metrics)

    def scale_metrics(self, metrics_raw):
        """Raw metrics (..., M) -> inverted, standard-scaled targets (..., M)."""
        mask = jnp.asarray(self.config.invert_metrics, bool)
        return self.scalers.scale_metrics(jnp.where(mask, 1.0 / (1.0 + metrics_raw), metrics_raw))

    # -- features -------------------------------------------------------------------------
    def encode(self, context: Context):
        """Scaled task (T,) and history latent (L,) of one raw context (batched: vmap it)."""
        s = self.scalers
        task = s.scale_task(context.task) if self.config.task_dim else context.task
        if self.config.uses_history:
            h = s.scale_history(context.history).reshape(-1)
        else:
            h = jnp.zeros((0,), jnp.float32)
        latent = self.net.apply({"params": self.params}, h, method=BasisNet.encode)
        return task, latent

    def phi_unit(self, gains_unit, task, latent):
        """Phi (..., B, M) for normalised gains (..., G) and one encoded context."""
        return self.net.apply({"params": self.params}, gains_unit, task, latent, method=BasisNet.phi)


def init_model(config: ModelConfig, scalers: Scalers, key) -> OccamModel:
    """Fresh model: Xavier weights, zero shared layer, identity prior and noise factors."""
    net = BasisNet(config)
    g = jnp.zeros((config.gain_dim,))
    t = jnp.zeros((config.task_dim,))
    h = jnp.zeros((config.history_length * config.history_dim,))
    params = net.init(key, g, t, h)["params"]
    B, M = config.n_bases, config.n_metrics
    return OccamModel(
        params=params,
        last_layer=jnp.zeros((B,)),
        prior_mean=jnp.zeros((B,)),
        prior_chol=jnp.eye(B),
        q_chol=jnp.eye(B),
        r_chol=jnp.eye(M),
        scalers=scalers,
        config=config,
    )


def reset_priors(model: OccamModel) -> OccamModel:
    """Phase 1 -> phase 2 switch (and no-meta): prior mean = shared weights, identity factors."""
    B, M = model.config.n_bases, model.config.n_metrics
    return model.replace(prior_mean=model.last_layer, prior_chol=jnp.eye(B), q_chol=jnp.eye(B), r_chol=jnp.eye(M))
