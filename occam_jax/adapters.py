"""Every method the paper compares, behind one interface, so one evaluation loop serves all.

An adapter is a pytree (its model's arrays are leaves; its settings are static) with three pure
functions over a state pytree:

* ``init(context, key) -> state``         ``context``: the raw :class:`Context` before trial 0;
* ``propose(state, context, key) -> (gains_unit (G,), state, SearchInfo)``: choose gains for the
  current context (the state remembers the context they were chosen in);
* ``observe(state, gains_unit, y_scaled (M,), valid (), key) -> state``: learn from the result
  of running those gains (``valid=False`` or non-finite ``y`` leaves the belief unchanged).

Implemented here: OCCAM, OCCAM context-only (``adapt=False``), OCCAM no-meta (an OCCAM adapter
on the phase-1 model with identity prior and noise, see ``model.reset_priors``) and Nominal.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from occam_jax.filter import Belief, masked_update
from occam_jax.model import OccamModel
from occam_jax.search import SearchConfig, SearchInfo, reward_moments, search
from occam_jax.system import Context


@struct.dataclass
class OccamState:
    """Online state of one robot.  B bases, M metrics, G gains, K previous optima, R replay."""

    belief: Belief
    trial: jax.Array  # () int32, number of observations so far
    task: jax.Array  # (T,) scaled task features of the last proposal's context
    latent: jax.Array  # (L,) encoded history of the last proposal's context
    previous: jax.Array  # (K, G) ring buffer of previously chosen normalised gains
    previous_valid: jax.Array  # (K,) bool
    replay_phi: jax.Array  # (R, B, M) features of past observations (for replay)
    replay_y: jax.Array  # (R, M)
    replay_valid: jax.Array  # (R,) bool


@struct.dataclass
class OccamAdapter:
    model: OccamModel
    search: SearchConfig = struct.field(pytree_node=False, default=SearchConfig())
    adapt: bool = struct.field(pytree_node=False, default=True)  # False: context-only
    n_replay: int = struct.field(pytree_node=False, default=0)  # extra replay updates per observation
    replay_size: int = struct.field(pytree_node=False, default=0)
    # (G,) normalised gains run at trial 0 instead of searching (e.g. the nominal gains the robot
    # launched with): the first search then starts from one real observation of this robot
    first_gains: jax.Array | None = None

    def init(self, context: Context, key=None) -> OccamState:
        del key
        c = self.model.config
        task, latent = self.model.encode(context)
        R = max(self.replay_size, 1)
        K = self.search.n_previous
        return OccamState(
            belief=Belief(self.model.prior_mean, self.model.prior_cov()),
            trial=jnp.zeros((), jnp.int32),
            task=task,
            latent=latent,
            previous=jnp.zeros((K, c.gain_dim)),
            previous_valid=jnp.zeros((K,), bool),
            replay_phi=jnp.zeros((R, c.n_bases, c.n_metrics)),
            replay_y=jnp.zeros((R, c.n_metrics)),
            replay_valid=jnp.zeros((R,), bool),
        )

    def beta(self, state: OccamState):
        return self.search.beta0 + self.search.beta_step * state.trial.astype(jnp.float32)

    def propose(self, state: OccamState, context: Context, key):
        task, latent = self.model.encode(context)
        gains, info = search(self.model, state.belief, task, latent, state.previous, state.previous_valid,
                             self.beta(state), key, self.search)
        if self.first_gains is not None:
            first = state.trial == 0
            g0 = jnp.asarray(self.first_gains, gains.dtype)
            mean, std = reward_moments(self.model, state.belief, task, latent, g0[None])
            gains = jnp.where(first, g0, gains)
            info = info._replace(mean_reward=jnp.where(first, mean[0], info.mean_reward),
                                 std_reward=jnp.where(first, std[0], info.std_reward))
        return gains, state.replace(task=task, latent=latent), info

    def observe(self, state: OccamState, gains_unit, y_scaled, valid, key) -> OccamState:
        m = self.model
        valid = jnp.asarray(valid, bool) & jnp.all(jnp.isfinite(y_scaled))
        y = jnp.where(jnp.isfinite(y_scaled), y_scaled, 0.0)
        phi = m.phi_unit(gains_unit, state.task, state.latent)
        belief = state.belief
        if self.adapt:
            belief = masked_update(belief, phi, y, m.Q(), m.R(), valid)
            if self.n_replay > 0 and self.replay_size > 0:
                belief = self._replay(belief, state, key)
        K = self.search.n_previous
        slot = state.trial % K
        previous = state.previous.at[slot].set(gains_unit)
        previous_valid = state.previous_valid.at[slot].set(True)
        r_slot = state.trial % state.replay_y.shape[0]
        return state.replace(
            belief=belief,
            trial=state.trial + 1,
            previous=previous,
            previous_valid=previous_valid,
            replay_phi=state.replay_phi.at[r_slot].set(jnp.where(valid, phi, state.replay_phi[r_slot])),
            replay_y=state.replay_y.at[r_slot].set(jnp.where(valid, y, state.replay_y[r_slot])),
            replay_valid=state.replay_valid.at[r_slot].set(state.replay_valid[r_slot] | valid),
        )

    def _replay(self, belief, state: OccamState, key):
        """Extra Kalman steps on random *past* observations (before this one)."""
        m = self.model
        n_past = jnp.sum(state.replay_valid)
        idx = jax.random.randint(key, (self.n_replay,), 0, jnp.maximum(n_past, 1))

        def step(b, i):
            return masked_update(b, state.replay_phi[i], state.replay_y[i], m.Q(), m.R(), n_past > 0), None

        belief, _ = jax.lax.scan(step, belief, idx)
        return belief


@struct.dataclass
class NominalState:
    trial: jax.Array


@struct.dataclass
class NominalAdapter:
    """Fixed gains every trial (the system's nominal gains, normalised)."""

    gains_unit: jax.Array  # (G,)

    def init(self, context: Context, key=None) -> NominalState:
        del context, key
        return NominalState(jnp.zeros((), jnp.int32))

    def propose(self, state, context, key):
        del context, key
        z = jnp.zeros((), jnp.float32)
        return self.gains_unit, state, SearchInfo(z, z, z, z)

    def observe(self, state, gains_unit, y_scaled, valid, key):
        del gains_unit, y_scaled, valid, key
        return NominalState(state.trial + 1)
