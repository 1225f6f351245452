"""LK-GP: an exact GP on the frozen phase-1 OCCAM network's predicted metrics (supp. Table 11).

Features: for gains g in context (task, latent), the phase-1 prediction
``f(g) = Phi(g, task, latent)^T w_shared`` (M scaled metrics), min-max scaled (one min and one max
over all entries of the observed features) to [-0.95, 0.95], the range GPyTorch's
``ScaleToBounds(-1, 1)`` gives.  GP: constant mean, Matern-5/2 ARD kernel on those M features with
Gamma(3, 6) lengthscale and Gamma(2, 0.15) outputscale priors, Gaussian likelihood.  Target: the
reward ``r . y_scaled`` of each observation.  After every observation the hyperparameters are refit
from their initial values by ``fit_steps`` Adam steps on the MAP objective over all valid data so
far; the data live in a buffer padded to ``n_trials`` rows with a mask (static shapes).

Acquisition over the candidates (uniform draws, plus the previous optima and jittered copies when
``guaranteed``): the network's mean reward ``r . f(g)`` for the first ``n_explore`` trials, then
``GP mean + beta_t * GP std`` (``uncertainty="variance"`` uses the variance, as the authors' code
did), with ``beta_t = beta0 + beta_step * t``.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from occam_jax.baselines.gp import GammaPriors, MaternGP, fit_map, matern_posterior, matern_predict
from occam_jax.model import OccamModel
from occam_jax.search import AdaptInfo, SearchConfig, candidates
from occam_jax.system import Context

__all__ = ["LKGPAdapter", "LKGPConfig", "LKGPState", "lk_gp"]


def adapt_info(score, mean, std, beta):
    """The evaluation loop's info tuple: predicted survival 1, no fallback (the GP has no safe mode)."""
    return AdaptInfo(score, mean, std, beta, jnp.ones(()), jnp.zeros((), bool))


def gains_ok(gains_unit, tol: float = 1e-6):
    """() bool: finite and inside [0, 1]."""
    return jnp.all(jnp.isfinite(gains_unit) & (gains_unit >= -tol) & (gains_unit <= 1.0 + tol))


def ring_push(previous, previous_valid, n_previous, g, ok):
    """Write ``g`` into the ring buffer of previous gains when ``ok``."""
    slot = n_previous % previous.shape[0]
    return (previous.at[slot].set(jnp.where(ok, g, previous[slot])),
            previous_valid.at[slot].set(previous_valid[slot] | ok),
            n_previous + ok.astype(jnp.int32))


@dataclasses.dataclass(frozen=True)
class LKGPConfig:
    n_trials: int  # rows of the padded data buffer (>= observations per run; older ones are overwritten)
    n_explore: int = 1  # trials that use the network's mean instead of the GP
    fit_steps: int = 100  # Adam steps per refit
    lr: float = 1e-2
    uncertainty: str = "std"  # "std" or "variance"
    guaranteed: bool = True  # previous optima and jittered copies among the candidates
    priors: GammaPriors = GammaPriors()
    noise_floor: float = 1e-4

    def __post_init__(self):
        if self.n_trials < 1 or self.n_explore < 0 or self.fit_steps < 0:
            raise ValueError(f"LKGPConfig needs n_trials >= 1, n_explore >= 0, fit_steps >= 0; got {self.n_trials}, "
                             f"{self.n_explore}, {self.fit_steps}")
        if self.uncertainty not in ("std", "variance"):
            raise ValueError(f"uncertainty must be 'std' or 'variance', got {self.uncertainty!r}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")


@struct.dataclass
class LKGPState:
    """N = n_trials buffer rows, M metrics, G gains, K previous optima."""

    trial: jax.Array  # () int32, observations offered so far
    task: jax.Array  # (T,) scaled task of the last proposal's context
    latent: jax.Array  # (L,) encoded history of the last proposal's context
    feats: jax.Array  # (N, M) network-predicted metrics of the observed gains (unscaled features)
    target: jax.Array  # (N,) observed rewards r . y_scaled
    mask: jax.Array  # (N,) bool, valid rows
    n_obs: jax.Array  # () int32, valid observations so far
    gp: MaternGP  # hyperparameters fitted on the valid rows
    previous: jax.Array  # (K, G)
    previous_valid: jax.Array  # (K,)
    n_previous: jax.Array  # ()


def feature_bounds(feats, mask):
    """(low, scale) mapping the valid features' overall [min, max] onto [-0.95, 0.95]."""
    any_valid = jnp.any(mask)
    lo = jnp.min(jnp.where(mask[:, None], feats, jnp.inf))
    hi = jnp.max(jnp.where(mask[:, None], feats, -jnp.inf))
    diff = hi - lo
    good = any_valid & (diff > 1e-6)
    return jnp.where(any_valid, lo, 0.0), jnp.where(good, 1.9 / jnp.where(good, diff, 1.0), 1.0)


@struct.dataclass
class LKGPAdapter:
    model: OccamModel  # the frozen phase-1 network (its shared last layer gives the features)
    beta0: jax.Array  # () uncertainty weight at trial 0
    beta_step: jax.Array  # () added per trial
    search: SearchConfig = struct.field(pytree_node=False, default=SearchConfig())
    config: LKGPConfig = struct.field(pytree_node=False, default=LKGPConfig(n_trials=20))

    # -- helpers ---------------------------------------------------------------------------
    def features(self, gains_unit, task, latent):
        """Phase-1 metric prediction (..., M) for gains (..., G)."""
        phi = self.model.phi_unit(gains_unit, task, latent)
        return jnp.einsum("...bm,b->...m", phi, self.model.last_layer)

    def _scaled(self, state: LKGPState, feats):
        lo, scale = feature_bounds(state.feats, state.mask)
        return (feats - lo) * scale - 0.95

    def _fit(self, state: LKGPState) -> MaternGP:
        c = self.config
        return fit_map(self._scaled(state, state.feats), state.target, state.mask, c.fit_steps, c.lr, c.priors,
                       noise_floor=c.noise_floor)

    def gp_moments(self, state: LKGPState, feats):
        """GP posterior mean and latent variance of the reward at features (K, M)."""
        xs = self._scaled(state, state.feats)
        post = matern_posterior(state.gp, xs, state.target, state.mask, self.config.noise_floor)
        return matern_predict(state.gp, post, xs, self._scaled(state, feats))

    # -- protocol ----------------------------------------------------------------------------
    def init(self, context: Context, key=None) -> LKGPState:
        del key
        mc = self.model.config
        task, latent = (jnp.nan_to_num(x) for x in self.model.encode(context))
        N, K = self.config.n_trials, self.search.n_previous
        return LKGPState(
            trial=jnp.zeros((), jnp.int32), task=task, latent=latent,
            feats=jnp.zeros((N, mc.n_metrics)), target=jnp.zeros((N,)), mask=jnp.zeros((N,), bool),
            n_obs=jnp.zeros((), jnp.int32), gp=MaternGP.init(mc.n_metrics),
            previous=jnp.zeros((K, mc.gain_dim)), previous_valid=jnp.zeros((K,), bool),
            n_previous=jnp.zeros((), jnp.int32))

    def propose(self, state: LKGPState, context: Context, key):
        task, latent = self.model.encode(context)
        ok = jnp.all(jnp.isfinite(task)) & jnp.all(jnp.isfinite(latent))
        task, latent = jnp.where(ok, task, state.task), jnp.where(ok, latent, state.latent)
        prev_valid = state.previous_valid & self.config.guaranteed
        pts, valid = candidates(key, self.model.config.gain_dim, state.previous, prev_valid, self.search)
        feats = self.features(pts, task, latent)
        c = jnp.asarray(self.model.config.cost_weights, jnp.float32)
        net_mean = feats @ c
        gp_mean, gp_var = self.gp_moments(state, feats)
        u = jnp.sqrt(gp_var) if self.config.uncertainty == "std" else gp_var
        beta = self.beta0 + self.beta_step * state.trial.astype(jnp.float32)
        explore = (state.trial < self.config.n_explore) | (state.n_obs == 0)
        score = jnp.where(explore, net_mean, gp_mean + beta * u)
        score = jnp.where(valid & jnp.isfinite(score), score, -jnp.inf)
        best = jnp.argmax(score)
        mean = jnp.where(explore, net_mean[best], gp_mean[best])
        std = jnp.where(explore, 0.0, jnp.sqrt(gp_var[best]))
        info = adapt_info(score[best], mean, std, jnp.where(explore, 0.0, beta))
        return pts[best], state.replace(task=task, latent=latent), info

    def observe(self, state: LKGPState, gains_unit, metrics_raw, valid, key) -> LKGPState:
        del key
        g_ok = gains_ok(gains_unit)
        g = jnp.where(g_ok, jnp.clip(gains_unit, 0.0, 1.0), 0.5)
        y = self.model.scale_metrics(metrics_raw)
        target = y @ jnp.asarray(self.model.config.cost_weights, jnp.float32)
        f = self.features(g, state.task, state.latent)
        ok = jnp.asarray(valid, bool) & g_ok & jnp.isfinite(target) & jnp.all(jnp.isfinite(f))
        slot = state.n_obs % self.config.n_trials
        new = state.replace(
            feats=state.feats.at[slot].set(jnp.where(ok, f, state.feats[slot])),
            target=state.target.at[slot].set(jnp.where(ok, target, state.target[slot])),
            mask=state.mask.at[slot].set(state.mask[slot] | ok),
            n_obs=state.n_obs + ok.astype(jnp.int32))
        gp = jax.tree.map(lambda a, b: jnp.where(ok, a, b), self._fit(new), state.gp)
        previous, previous_valid, n_previous = ring_push(state.previous, state.previous_valid, state.n_previous,
                                                         g, g_ok)
        return new.replace(trial=state.trial + 1, gp=gp, previous=previous, previous_valid=previous_valid,
                           n_previous=n_previous)


def lk_gp(phase1_model: OccamModel, n_trials: int, search: SearchConfig = SearchConfig(), *, n_explore: int = 1,
          fit_steps: int = 100, lr: float = 1e-2, uncertainty: str = "std", guaranteed: bool = True) -> LKGPAdapter:
    """The LK-GP adapter on a phase-1 model; ``search`` gives the candidate sizes and beta schedule."""
    if not isinstance(phase1_model, OccamModel):
        raise ValueError(f"lk_gp needs an OccamModel (the phase-1 network), got {type(phase1_model).__name__}")
    cfg = LKGPConfig(n_trials=n_trials, n_explore=n_explore, fit_steps=fit_steps, lr=lr, uncertainty=uncertainty,
                     guaranteed=guaranteed)
    return LKGPAdapter(model=phase1_model, beta0=jnp.asarray(search.beta0, jnp.float32),
                       beta_step=jnp.asarray(search.beta_step, jnp.float32), search=search.static(), config=cfg)
