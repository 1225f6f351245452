"""Every method the paper compares is an :class:`Adapter` value; one evaluation loop runs them all.

An adapter is a pytree (a ``flax.struct`` dataclass: its arrays are leaves, its sizes and
switches are static), so ``jax.jit`` compiles once per adapter *kind* and re-uses that program
for every trained seed and every traced search setting.  It offers three pure functions over
its own state pytree:

* ``init(context, key) -> state``: ``context`` is the raw :class:`Context` before trial 0;
* ``propose(state, context, key) -> (gains_unit (G,), state, AdaptInfo)``: gains for the current
  context, normalised in the system's gain box (the state remembers the context they were
  chosen in);
* ``observe(state, gains_unit (G,), metrics_raw (M,), valid (), key) -> state``: learn from the
  raw metrics measured with those gains.  ``valid=False``, non-finite metrics and non-finite or
  out-of-box gains leave what was learned unchanged; such gains never enter the memory of
  previous optima.

Factories: :func:`occam`, :func:`context_only`, :func:`no_meta`, :func:`nominal`.
``occam_jax.adapt_gains`` is exactly one ``observe`` and one ``propose`` of :func:`occam`.
"""
from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from occam_jax.filter import Belief, innovation_distance, masked_update
from occam_jax.model import OccamModel, reset_priors
from occam_jax.search import AdaptInfo, SearchConfig, SearchHyper, best_centred, check_survival, reward_moments, search
from occam_jax.system import Context

__all__ = ["AdaptInfo", "Adapter", "NominalAdapter", "OccamAdapter", "OccamState", "context_only", "gains_in_box",
           "no_meta", "nominal", "occam"]


class Adapter(Protocol):
    """The interface every method implements (see the module docstring)."""

    def init(self, context: Context, key) -> Any: ...

    def propose(self, state, context: Context, key) -> tuple[jax.Array, Any, AdaptInfo]: ...

    def observe(self, state, gains_unit, metrics_raw, valid, key) -> Any: ...


def gains_in_box(gains_unit, tol: float = 1e-6):
    """() bool: every normalised gain finite and inside [0, 1] (up to ``tol``)."""
    return jnp.all(jnp.isfinite(gains_unit) & (gains_unit >= -tol) & (gains_unit <= 1.0 + tol))


def _all_finite(*arrays):
    return jnp.all(jnp.asarray([jnp.all(jnp.isfinite(a)) for a in arrays]))


@struct.dataclass
class OccamState:
    """Online state of one robot.  B bases, M metrics, G gains, K previous optima, R replay."""

    belief: Belief
    trial: jax.Array  # () int32, number of observations so far
    task: jax.Array  # (T,) scaled task features of the last proposal's context
    latent: jax.Array  # (L,) encoded history of the last proposal's context
    previous: jax.Array  # (K, G) ring buffer of previously run normalised gains
    previous_valid: jax.Array  # (K,) bool
    previous_safe: jax.Array  # (K,) bool: those gains ran without a crash (the safe set's centres)
    previous_reward: jax.Array  # (K,) measured reward r . y_scaled of those gains
    n_previous: jax.Array  # () int32, gains written into the ring buffer so far
    replay_phi: jax.Array  # (R, B, M) features of past observations (for replay)
    replay_y: jax.Array  # (R, M)
    replay_valid: jax.Array  # (R,) bool


@struct.dataclass
class OccamAdapter:
    """OCCAM: Kalman filter on the basis weights + uncertainty-aware search (and its ablations)."""

    model: OccamModel
    hyper: SearchHyper  # traced search numbers (beta schedule, survival weight, safe-mode constraints)
    # (G,) normalised gains run at trial 0 instead of searching (e.g. the nominal gains the robot
    # launched with): the first search then starts from one real observation of this robot
    first_gains: jax.Array | None = None
    # observations whose innovation distance (chi^2 with M dof under the model) exceeds this are
    # skipped as outliers; inf = off
    innovation_gate: jax.Array = struct.field(default_factory=lambda: jnp.asarray(jnp.inf, jnp.float32))
    search: SearchConfig = struct.field(pytree_node=False, default=SearchConfig())  # sizes only
    adapt: bool = struct.field(pytree_node=False, default=True)  # False: context-only
    n_replay: int = struct.field(pytree_node=False, default=0)  # extra replay updates per observation
    replay_size: int = struct.field(pytree_node=False, default=0)

    def init(self, context: Context, key=None) -> OccamState:
        del key
        c = self.model.config
        task, latent = (jnp.nan_to_num(x) for x in self.model.encode(context))
        R, K = max(self.replay_size, 1), self.search.n_previous
        return OccamState(
            belief=Belief(self.model.prior_mean, self.model.prior_cov()),
            trial=jnp.zeros((), jnp.int32),
            task=task,
            latent=latent,
            previous=jnp.zeros((K, c.gain_dim)),
            previous_valid=jnp.zeros((K,), bool),
            previous_safe=jnp.zeros((K,), bool),
            previous_reward=jnp.zeros((K,)),
            n_previous=jnp.zeros((), jnp.int32),
            replay_phi=jnp.zeros((R, c.n_bases, c.n_metrics)),
            replay_y=jnp.zeros((R, c.n_metrics)),
            replay_valid=jnp.zeros((R,), bool),
        )

    def encode(self, state: OccamState, context: Context):
        """Scaled task and latent of ``context``; a non-finite context keeps the state's last good ones."""
        task, latent = self.model.encode(context)
        ok = _all_finite(task, latent)
        return jnp.where(ok, task, state.task), jnp.where(ok, latent, state.latent), ok

    def propose(self, state: OccamState, context: Context, key):
        task, latent, _ = self.encode(state, context)
        beta = self.hyper.beta(state.trial)
        previous_valid, anchor_ok = best_centred(state.previous_valid, state.previous_safe, state.previous_reward,
                                                 self.hyper.best_margin)
        anchors = state.previous
        if self.first_gains is not None:  # the warm-start gains are a safe-set centre too
            anchors = jnp.concatenate([anchors, jnp.asarray(self.first_gains, anchors.dtype)[None]])
            anchor_ok = jnp.concatenate([anchor_ok, jnp.ones((1,), bool)])
        gains, info = search(self.model, state.belief, task, latent, state.previous, previous_valid, beta,
                             key, self.search, self.hyper, anchors, anchor_ok, state.previous_safe)
        if self.first_gains is not None:
            first = state.trial == 0
            g0 = jnp.asarray(self.first_gains, gains.dtype)
            mean, std = reward_moments(self.model, state.belief, task, latent, g0[None])
            gains = jnp.where(first, g0, gains)
            info = info._replace(mean_reward=jnp.where(first, mean[0], info.mean_reward),
                                 std_reward=jnp.where(first, std[0], info.std_reward),
                                 fallback=info.fallback & ~first)
        info = info._replace(weights=state.belief.mean)
        return gains, state.replace(task=task, latent=latent), info

    def observe(self, state: OccamState, gains_unit, metrics_raw, valid, key) -> OccamState:
        m = self.model
        gains_ok = gains_in_box(gains_unit)
        g = jnp.where(gains_ok, jnp.clip(gains_unit, 0.0, 1.0), 0.5)
        y = m.scale_metrics(metrics_raw)
        phi = m.phi_unit(g, state.task, state.latent)
        ok = jnp.asarray(valid, bool) & gains_ok & _all_finite(y, phi)
        survived = ok & self._survived(metrics_raw)
        y = jnp.where(jnp.isfinite(y), y, 0.0)
        measured = jnp.dot(jnp.asarray(m.config.cost_weights, y.dtype), y)
        phi = jnp.where(jnp.isfinite(phi), phi, 0.0)
        ok = ok & (innovation_distance(state.belief, phi, y, m.Q(), m.R()) <= self.innovation_gate)
        belief = state.belief
        if self.adapt:
            belief = masked_update(belief, phi, y, m.Q(), m.R(), ok)
            if self.n_replay > 0 and self.replay_size > 0:
                belief = self._replay(belief, state, key)
        slot = state.n_previous % self.search.n_previous
        r_slot = state.trial % state.replay_y.shape[0]
        return state.replace(
            belief=belief,
            trial=state.trial + 1,
            previous=state.previous.at[slot].set(jnp.where(gains_ok, g, state.previous[slot])),
            previous_valid=state.previous_valid.at[slot].set(state.previous_valid[slot] | gains_ok),
            previous_safe=state.previous_safe.at[slot].set(jnp.where(gains_ok, survived, state.previous_safe[slot])),
            previous_reward=state.previous_reward.at[slot].set(
                jnp.where(gains_ok, measured, state.previous_reward[slot])),
            n_previous=state.n_previous + gains_ok.astype(jnp.int32),
            replay_phi=state.replay_phi.at[r_slot].set(jnp.where(ok, phi, state.replay_phi[r_slot])),
            replay_y=state.replay_y.at[r_slot].set(jnp.where(ok, y, state.replay_y[r_slot])),
            replay_valid=state.replay_valid.at[r_slot].set(state.replay_valid[r_slot] | ok),
        )

    def _survived(self, metrics_raw):
        """() bool: the interval ended without a crash (the survival metric, when the system has one)."""
        k = self.model.config.survival_metric
        return jnp.asarray(True) if k is None else metrics_raw[k] >= 0.5

    def _replay(self, belief, state: OccamState, key):
        """Extra Kalman steps on random *past* observations (before this one)."""
        m = self.model
        n_past = jnp.sum(state.replay_valid)
        idx = jax.random.randint(key, (self.n_replay,), 0, jnp.maximum(n_past, 1))

        def step(b, i):
            return masked_update(b, state.replay_phi[i], state.replay_y[i], m.Q(), m.R(), n_past > 0), None

        belief, _ = jax.lax.scan(step, belief, idx)
        return belief


def occam(model: OccamModel, search: SearchConfig = SearchConfig(), *, adapt: bool = True, n_replay: int = 0,
          replay_size: int = 32, first_gains=None, innovation_gate: float = float("inf")) -> OccamAdapter:
    """The OCCAM adapter; ``search``'s beta schedule and survival settings become traced values.

    ``first_gains`` (G,) normalised gains to run at trial 0; ``innovation_gate``: skip observations
    whose squared innovation distance exceeds it (e.g. the chi^2 99.9 % quantile; off by default).
    """
    check_survival(model, search)
    if not innovation_gate > 0:
        raise ValueError(f"innovation_gate must be > 0 (inf = off), got {innovation_gate}")
    return OccamAdapter(model=model, hyper=search.hyper(), search=search.static(), adapt=adapt, n_replay=n_replay,
                        replay_size=replay_size if n_replay else 0,
                        first_gains=None if first_gains is None else jnp.asarray(first_gains, jnp.float32),
                        innovation_gate=jnp.asarray(innovation_gate, jnp.float32))


def context_only(model: OccamModel, search: SearchConfig = SearchConfig(), **options) -> OccamAdapter:
    """Ablation: the meta-learned prior conditioned on the context, never updated online."""
    return occam(model, search, adapt=False, **options)


def no_meta(phase1_model: OccamModel, search: SearchConfig = SearchConfig(), **options) -> OccamAdapter:
    """Ablation: the phase-1 network with identity prior and noise (no phase-2 meta-learning)."""
    return occam(reset_priors(phase1_model), search, **options)


@struct.dataclass
class NominalState:
    trial: jax.Array


@struct.dataclass
class NominalAdapter:
    """Fixed gains every trial (normalised)."""

    gains_unit: jax.Array  # (G,)

    def init(self, context: Context, key=None) -> NominalState:
        del context, key
        return NominalState(jnp.zeros((), jnp.int32))

    def propose(self, state, context, key):
        del context, key
        z = jnp.zeros((), jnp.float32)
        return self.gains_unit, state, AdaptInfo(z, z, z, z, jnp.ones(()), jnp.zeros((), bool))

    def observe(self, state, gains_unit, metrics_raw, valid, key):
        del gains_unit, metrics_raw, valid, key
        return NominalState(state.trial + 1)


def nominal(system) -> NominalAdapter:
    """The system's nominal gains, every trial."""
    return NominalAdapter(system.gains.normalise(jnp.asarray(system.nominal_gains, jnp.float32)))
