"""Uncertainty-aware gain search over the normalised gain box [0, 1]^G.

score(g) = c . mu(g) + beta * sqrt(c^T S(g) c),  with  mu = Phi(g)^T w,  S = Phi(g)^T Sigma Phi(g)
and c = r + survival_weight * std_s * e_s  (r = the system's cost weights; beta > 0 explores,
beta < 0 is risk-averse).  The second term values the predicted probability of finishing the
interval without a crash (the system's ``survival_metric`` s, a 0/1 metric with standard
deviation std_s in the training data) at ``survival_weight`` reward units.

Safe mode (``min_survival > 0``, robots): a chance constraint.  Only candidates whose
predicted survival probability, lower-bounded by ``survival_kappa`` posterior standard
deviations, is at least ``min_survival`` are eligible; when none is, the search falls back to
the safest *known* gains: of the previous gains that ran without a crash, the one with the highest
lower bound (``fallback`` in the info); with no such gains yet, the candidate with the highest lower
bound.  With the improvement or the survival-drop constraint on (below), the fallback is their
incumbent instead.  :meth:`SearchConfig.paper` is the same search with the safe mode off (the paper's method).

Improvement constraint (``improve_kappa`` finite, robots): the incumbent is the known-safe gains
(previous gains that ran without a crash) with the highest posterior mean objective.  A candidate
is eligible only when its predicted improvement over the incumbent, c . (Phi(g) - Phi(g_inc))^T w,
is positive at ``improve_kappa`` posterior standard deviations of that difference (the difference's
own std, so the uncertainty the two share cancels); when none is, the incumbent is run again
(``fallback``).  A robot that starts from gains it trusts (the warm start) thus leaves them only
for gains the posterior says are better, and returns to them when an excursion disappoints.
``improve_kappa = -inf`` switches it off; with no known-safe gains yet it is inactive.

Survival-drop constraint (``survival_drop`` finite): a candidate is eligible only when its predicted
survival probability is at most ``survival_drop`` below the incumbent's, at ``survival_kappa``
posterior stds of that difference (again the difference's own std).  The incumbent ran without a
crash, so a robot leaves it only for gains the posterior says are about as safe; when none is, the
incumbent runs again.  ``survival_drop = inf`` switches it off.

Safe set (``trust_radius < 1``): the uniform candidates are drawn inside L-inf balls of that
radius around gains already run without a crash (and the warm-start gains), so the explored set
starts at known-safe gains and grows with every safe observation; with no safe gains yet they
cover the whole box.

Best-measured centre (``best_margin`` finite, with the safe set): the safe set's centres and the previous
optima among the candidates are only the gains that ran without a crash and whose *measured* reward
(r . y of the metrics observed with them) lies within ``best_margin`` of the best measured so far (with
a warm start, the warm-start gains stay a centre).  Without it the safe set grows from every gain run
without a crash, so a model that keeps predicting improvements in one direction can walk the gains
step by step away from what worked, each step measured worse than the last; with it every proposal
stays within the trust radius of what the robot measured best (a trust region re-centred on the best
observation).  ``best_margin = inf`` switches it off; with nothing survived yet it is inactive.

Candidates are ``n_samples`` uniform draws plus the previous optima and jittered copies of them
(a fixed-size ring buffer keeps shapes static).  Optionally the best ``refine_top_k`` candidates
are refined by projected gradient ascent on the same score through the differentiable model.

Shared candidates (``shared_candidates``): under ``jax.vmap`` every robot of the batch draws the
uniform candidates from the first robot's key (its own previous optima and jitter stay its own;
the safe set, which samples around each robot's own gains, is off in this mode).
Where the basis does not depend on the robot (no task features, no history), the basis network
then evaluates them once for the whole batch instead of once per robot; the uniform block and the
robot's own block are scored separately for that reason.  Unbatched, the option changes nothing.

The numbers that a sensitivity grid varies (``beta0``, ``beta_step``, ``survival_weight``,
``min_survival``, ``survival_kappa``, ``trust_radius``, ``improve_kappa``, ``survival_drop``,
``best_margin``) travel as traced arrays (:class:`SearchHyper`), so one compiled program serves a whole
grid; the sizes stay static (:class:`SearchConfig`).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from occam_jax.filter import Belief
from occam_jax.model import OccamModel

_HYPER_FIELDS = ("beta0", "beta_step", "survival_weight", "min_survival", "survival_kappa", "trust_radius",
                 "improve_kappa", "survival_drop", "best_margin")


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    n_samples: int = 2048  # uniform candidates (the original's num_search_samples hint)
    n_previous: int = 32  # ring buffer of previous optima (>= the number of trials keeps all)
    n_jitter: int = 5  # jittered copies per previous optimum (car runner: 5 copies, sigma 0.03)
    jitter_std: float = 0.03
    beta0: float = 0.0  # uncertainty weight at trial 0
    beta_step: float = 0.0  # added per trial: beta_t = beta0 + t * beta_step
    refine_top_k: int = 0  # 0 = random search only
    refine_steps: int = 10
    refine_step_size: float = 0.05
    survival_weight: float = 0.0  # reward units per unit of survival probability (robots)
    min_survival: float = 0.0  # safe mode: chance-constraint threshold on P(survive); 0 = off
    survival_kappa: float = 0.0  # safe mode: posterior stds subtracted from P(survive)
    trust_radius: float = 1.0  # safe set: uniform candidates within this L-inf radius of gains run safely; 1 = off
    improve_kappa: float = -math.inf  # safe mode: posterior stds by which a candidate must beat the incumbent
    survival_drop: float = math.inf  # safe mode: most P(survive) a candidate may lose against the incumbent; inf = off
    best_margin: float = math.inf  # safe set: centres only within this measured reward of the best measured; inf = off
    shared_candidates: bool = False  # under vmap: the batch's first key draws everyone's uniform candidates
    score_chunk: int = 256  # uniform candidates scored per step of a loop (0 = all at once)

    def __post_init__(self):
        if self.n_samples < 1 or self.n_previous < 1 or self.score_chunk < 0:
            raise ValueError(f"SearchConfig needs n_samples >= 1, n_previous >= 1 and score_chunk >= 0, got "
                             f"{self.n_samples}, {self.n_previous}, {self.score_chunk}")
        if not 0.0 <= self.min_survival <= 1.0:
            raise ValueError(f"min_survival must lie in [0, 1], got {self.min_survival}")
        if math.isnan(self.improve_kappa) or self.improve_kappa == math.inf:
            raise ValueError(f"improve_kappa must be a number or -inf (off), got {self.improve_kappa}")
        if math.isnan(self.survival_drop) or self.survival_drop < 0.0:
            raise ValueError(f"survival_drop must be >= 0 or inf (off), got {self.survival_drop}")
        if math.isnan(self.best_margin) or self.best_margin < 0.0:
            raise ValueError(f"best_margin must be >= 0 or inf (off), got {self.best_margin}")
        if not 0.0 < self.trust_radius <= 1.0:
            raise ValueError(f"trust_radius must lie in (0, 1], got {self.trust_radius}")
        if self.shared_candidates and self.trust_radius < 1.0:
            raise ValueError("shared_candidates draws plain uniform candidates; the safe set (trust_radius < 1) "
                             "draws them around each robot's own safe gains")

    @property
    def safe_mode(self) -> bool:
        """Whether the chance constraint, an incumbent constraint, the safe set or its best-measured centre is on."""
        return bool(_safe_mode(self))

    def paper(self) -> "SearchConfig":
        """The same search with the safe mode off: the paper's method (every constraint and the safe set off)."""
        return dataclasses.replace(self, min_survival=0.0, survival_kappa=0.0, trust_radius=1.0,
                                   improve_kappa=-math.inf, survival_drop=math.inf, best_margin=math.inf)

    @property
    def n_candidates(self) -> int:
        return self.n_samples + self.n_previous * (1 + self.n_jitter)

    def hyper(self) -> "SearchHyper":
        return SearchHyper(**{k: jnp.asarray(getattr(self, k), jnp.float32) for k in _HYPER_FIELDS})

    def static(self) -> "SearchConfig":
        """The same sizes with the traced numbers at their defaults (one jit cache entry per size setting)."""
        defaults = {f.name: f.default for f in dataclasses.fields(self) if f.name in _HYPER_FIELDS}
        return dataclasses.replace(self, **defaults)


@struct.dataclass
class SearchHyper:
    """The traced search numbers, each a () float array (see the module docstring)."""

    beta0: jax.Array
    beta_step: jax.Array
    survival_weight: jax.Array
    min_survival: jax.Array
    survival_kappa: jax.Array
    trust_radius: jax.Array
    improve_kappa: jax.Array
    survival_drop: jax.Array
    best_margin: jax.Array

    @property
    def safe_mode(self) -> jax.Array:
        """() bool, traced: :attr:`SearchConfig.safe_mode` for these numbers."""
        return _safe_mode(self)

    def beta(self, trial):
        return self.beta0 + self.beta_step * jnp.asarray(trial, jnp.float32)


def _safe_mode(h):
    """Whether any constraint or the safe set is on, for a :class:`SearchConfig` (Python floats: a bool)
    or a :class:`SearchHyper` (traced: a () bool array)."""
    return ((h.min_survival > 0.0) | (h.trust_radius < 1.0) | (h.improve_kappa > -math.inf)
            | (h.survival_drop < math.inf) | (h.best_margin < math.inf))


class AdaptInfo(NamedTuple):
    """What an adapter reports about the gains it proposed (every field a () array)."""

    score: jax.Array  # () acquisition value of the chosen gains
    mean_reward: jax.Array  # () predicted r . mu
    std_reward: jax.Array  # () predicted std of r . y
    beta: jax.Array  # () uncertainty weight used
    p_survive: jax.Array  # () predicted survival probability of the chosen gains (1 without a survival metric)
    fallback: jax.Array  # () bool: no candidate met the safe mode's constraints
    weights: Any = None  # (B,) belief mean before the trial, for adapters that keep one


def check_survival(model: OccamModel, cfg: SearchConfig) -> None:
    """Raise ValueError when the config values survival but the model's system has no survival metric."""
    if ((cfg.survival_weight != 0.0 or cfg.min_survival > 0.0 or cfg.survival_drop < math.inf)
            and model.config.survival_metric is None):
        raise ValueError("survival_weight / min_survival / survival_drop need a model of a system with a survival "
                         "metric")


def objective_weights(model: OccamModel, survival_weight):
    """(M,) weights c of the search objective c . y_scaled (see the module docstring)."""
    c = jnp.asarray(model.config.cost_weights, jnp.float32)
    k = model.config.survival_metric
    if k is None:
        return c
    return c.at[k].add(survival_weight * model.scalers.metric_std[k])


def _moments(phi, belief: Belief, c):
    """Mean and std of c . y for Phi (N, B, M): ((N,), (N,)).

    The contractions over the tiny B and M axes are written out as scalar-weighted sums, so XLA
    fuses them into one loop over the candidates (a batched dot per robot costs ~10x more).
    """
    n_bases, n_metrics = phi.shape[-2:]
    c = c.astype(phi.dtype)
    v = [sum(phi[:, b, m] * c[m] for m in range(n_metrics)) for b in range(n_bases)]  # B x (N,)
    mean = sum(v[b] * belief.mean[b] for b in range(n_bases))
    var = sum(v[b] * sum(belief.cov[b, k] * v[k] for k in range(n_bases)) for b in range(n_bases))
    return mean, jnp.sqrt(jnp.maximum(var, 0.0) + 1e-12)


def reward_moments(model: OccamModel, belief: Belief, task, latent, gains_unit):
    """Predicted reward r . y mean and std for candidate gains (N, G) -> ((N,), (N,))."""
    phi = model.phi_unit(gains_unit, task, latent)  # (N, B, M)
    return _moments(phi, belief, jnp.asarray(model.config.cost_weights))


def _survival_moments(model: OccamModel, belief: Belief, phi):
    """Mean and std of the survival metric in probability units *without* its offset, each (N,), for the basis
    (or basis differences) ``phi`` (N, B, M); the offset (the metric's mean) cancels in a difference."""
    k = model.config.survival_metric
    e = jnp.zeros((model.config.n_metrics,)).at[k].set(1.0)
    m, s = _moments(phi, belief, e)
    sd = model.scalers.metric_std[k]
    return m * sd, s * sd


def survival_bound(model: OccamModel, belief: Belief, phi, kappa):
    """(P(survive) mean, lower bound mean - kappa * std), each (N,), in probability units, clipped to [0, 1].

    Without a survival metric every candidate survives with probability 1.
    """
    k = model.config.survival_metric
    n = phi.shape[0]
    if k is None:
        return jnp.ones((n,)), jnp.ones((n,))
    m, s = _survival_moments(model, belief, phi)
    p = m + model.scalers.metric_mean[k]
    return jnp.clip(p, 0.0, 1.0), jnp.clip(p - kappa * s, 0.0, 1.0)


def survival_margin(model: OccamModel, belief: Belief, d_phi, hyper: SearchHyper):
    """(N,) ``survival_drop`` plus the lower bound (``survival_kappa`` stds) of the change in P(survive) from the
    incumbent to each candidate, for basis differences ``d_phi`` (N, B, M); >= 0 where the candidate loses at
    most ``survival_drop``.  +inf without a survival metric or with the constraint off.
    """
    if model.config.survival_metric is None:
        return jnp.full(d_phi.shape[:1], jnp.inf)
    d_mean, d_std = _survival_moments(model, belief, d_phi)
    return jnp.where(hyper.survival_drop < jnp.inf, d_mean - hyper.survival_kappa * d_std + hyper.survival_drop,
                     jnp.inf)


def _score(model, belief, task, latent, beta, gains_unit, hyper: SearchHyper, inc=None):
    """(score, reward mean, reward std, survival lower bound, survival mean, improvement bound), each (N,).

    ``inc`` (the incumbent's Phi (B, M), () bool active) or None: the improvement bound is the objective's predicted
    gain over the incumbent minus ``improve_kappa`` stds of that gain; +inf where the constraint is inactive.
    """
    return _score_phi(model, belief, beta, model.phi_unit(gains_unit, task, latent), hyper, inc)


def _score_phi(model, belief, beta, phi, hyper: SearchHyper, inc=None):
    """``_score`` of candidates whose basis Phi (N, B, M) is already computed."""
    c = objective_weights(model, hyper.survival_weight)
    mean, std = _moments(phi, belief, jnp.asarray(model.config.cost_weights))
    o_mean, o_std = _moments(phi, belief, c)
    p, p_low = survival_bound(model, belief, phi, hyper.survival_kappa)
    inactive = jnp.full(mean.shape, jnp.inf, mean.dtype)
    if inc is None:
        return o_mean + beta * o_std, mean, std, p_low, p, inactive
    phi_inc, active = inc

    def bound(phi):
        d_mean, d_std = _moments(phi - phi_inc, belief, c)
        return jnp.minimum(d_mean - hyper.improve_kappa * d_std, survival_margin(model, belief, phi - phi_inc, hyper))

    imp = jax.lax.cond(active, bound, lambda _: inactive, phi)
    return o_mean + beta * o_std, mean, std, p_low, p, imp


def _score_chunked(model, belief, task, latent, beta, gains_unit, hyper: SearchHyper, chunk: int, inc=None):
    """``_score`` of (N, G) candidates in a loop over blocks of ``chunk`` rows (the rest scored at once).

    Under vmap over many robots a block's network activations stay in cache, where scoring all
    candidates at once streams them through memory layer by layer (about 1.5x slower on a CPU).
    """
    n = gains_unit.shape[0]
    n_blocks = n // chunk if chunk else 0
    if n_blocks < 2:
        return _score(model, belief, task, latent, beta, gains_unit, hyper, inc)

    def block(i):
        pts = jax.lax.dynamic_slice_in_dim(gains_unit, i * chunk, chunk)
        return _score(model, belief, task, latent, beta, pts, hyper, inc)

    out = [o.reshape(-1) for o in jax.lax.map(block, jnp.arange(n_blocks))]
    if n_blocks * chunk < n:
        rest = _score(model, belief, task, latent, beta, gains_unit[n_blocks * chunk:], hyper, inc)
        out = [jnp.concatenate([o, r]) for o, r in zip(out, rest)]
    return tuple(out)


def near_best(measured, known, margin):
    """(K,) bool: the ``known`` (K,) previous gains whose measured reward ``measured`` (K,) lies within ``margin``
    of the best known one (every known gain when ``margin`` is inf)."""
    best = jnp.max(jnp.where(known, measured, -jnp.inf))
    return known & (measured >= best - margin)


def best_centred(previous_valid, previous_safe, measured, margin):
    """The previous gains the search may use with the best-measured centre (``margin``, see the module docstring):
    (candidate validity (K,), safe-set centres (K,)).  Unchanged when ``margin`` is inf or nothing survived yet."""
    known = previous_valid & previous_safe
    near = near_best(measured, known, margin)
    restrict = jnp.any(known) & (margin < jnp.inf)
    return jnp.where(restrict, near, previous_valid), jnp.where(restrict, near, previous_safe)


def incumbent(model, belief, phi_previous, known, hyper: SearchHyper):
    """The improvement constraint's incumbent among the previous gains (basis ``phi_previous`` (K, B, M)),
    ``known`` (K,) to have run without a crash: (index (), Phi (B, M), active ()).  Active when the improvement
    or the survival-drop constraint is on and one is known.  The incumbent has the highest posterior mean of
    the objective c . y.
    """
    m, _ = _moments(phi_previous, belief, objective_weights(model, hyper.survival_weight))
    i = jnp.argmax(jnp.where(known, m, -jnp.inf))
    on = (hyper.improve_kappa > -jnp.inf) | (hyper.survival_drop < jnp.inf)
    return i, phi_previous[i], on & jnp.any(known)


_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _threefry2x32(k0, k1, x0, x1):
    """The Threefry-2x32 hash (20 rounds) of the counter words (x0, x1) under the key words (k0, k1), unrolled."""
    ks = (k0, k1, k0 ^ k1 ^ jnp.uint32(0x1BD11BDA))
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x0 = x0 + x1
            x1 = x0 ^ ((x1 << jnp.uint32(r)) | (x1 >> jnp.uint32(32 - r)))
        x0, x1 = x0 + ks[(i + 1) % 3], x1 + ks[(i + 2) % 3] + jnp.uint32(i + 1)
    return x0, x1


def _threefry_key_data(key):
    """The (2,) uint32 words of a threefry2x32 key (typed or raw), or None for another PRNG or setting."""
    if jax.config.jax_enable_x64 or not jax.config.jax_threefry_partitionable:
        return None
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key) if str(jax.random.key_impl(key)) == "threefry2x32" else None
    return key if jax.config.jax_default_prng_impl == "threefry2x32" and key.shape == (2,) else None


def uniform_draws(key, shape):
    """``jax.random.uniform(key, shape)`` bit for bit: float32 draws in [0, 1) of shape ``shape``.

    With the default PRNG (threefry2x32, partitionable counters: element i hashes the 64-bit counter i)
    the hash is written out here, so XLA fuses it into one elementwise pass; the CPU lowering of
    ``jax.random.uniform`` loops over the rounds with whole arrays as loop state (about 8x slower).
    Other PRNGs or settings, and more than 2^32 elements, go to ``jax.random.uniform``.
    """
    words = _threefry_key_data(key)
    size = math.prod(shape)
    if words is None or size >= 2 ** 32:
        return jax.random.uniform(key, shape)
    i = jax.lax.iota(jnp.uint32, size)
    b0, b1 = _threefry2x32(words[0], words[1], jnp.zeros_like(i), i)
    mantissa = ((b0 ^ b1) >> jnp.uint32(9)) | jnp.uint32(0x3F800000)
    return (jax.lax.bitcast_convert_type(mantissa, jnp.float32) - 1.0).reshape(shape)


def safe_samples(key, n: int, anchors, anchor_ok, radius):
    """``n`` points (n, G): each uniform in the L-inf ball of ``radius`` around a random valid anchor
    (anchors (K, G), anchor_ok (K,)), clipped to [0, 1]; uniform in the box when no anchor is valid.

    The anchor draw (a Gumbel draw per point and anchor) runs under ``lax.cond`` on ``radius < 1``:
    with the safe set off and ``radius`` not batched (one traced radius for a vmapped batch) it is skipped.
    """
    k_a, k_u = jax.random.split(key)
    u = uniform_draws(k_u, (n, anchors.shape[-1]))

    def local(u):
        logits = jnp.where(anchor_ok, 0.0, -jnp.inf)
        idx = jax.random.categorical(k_a, jnp.where(jnp.any(anchor_ok), logits, 0.0), shape=(n,))
        near = jnp.clip(anchors[idx] + radius * (2.0 * u - 1.0), 0.0, 1.0)
        return jnp.where(jnp.any(anchor_ok), near, u)

    return jax.lax.cond(jnp.asarray(radius) < 1.0, local, lambda u: u, u)


@jax.custom_batching.custom_vmap
def share_first(key):
    """``key`` itself; under ``jax.vmap`` the first batch element's key, unbatched (one for every robot)."""
    return key


@share_first.def_vmap
def _share_first_vmap(axis_size, in_batched, key):
    del axis_size
    return (key[0] if in_batched[0] else key), False


def candidate_blocks(key, gain_dim: int, previous, previous_valid, cfg: SearchConfig, safe_anchors=None,
                     safe_ok=None, radius=1.0):
    """The candidates in two blocks: uniform (or safe-set) samples (S, G) and the previous optima
    followed by their jittered copies (K (1 + J), G) with their validity (K (1 + J),)."""
    k_u, k_j = jax.random.split(key)
    if cfg.shared_candidates:
        uniform = uniform_draws(share_first(k_u), (cfg.n_samples, gain_dim))
    elif safe_anchors is None:
        uniform = uniform_draws(k_u, (cfg.n_samples, gain_dim))
    else:
        uniform = safe_samples(k_u, cfg.n_samples, safe_anchors, safe_ok, radius)
    jitter = previous[:, None, :] + cfg.jitter_std * jax.random.normal(k_j, (cfg.n_previous, cfg.n_jitter, gain_dim))
    jitter = jnp.clip(jitter, 0.0, 1.0).reshape(-1, gain_dim)
    local = jnp.concatenate([previous, jitter], 0)
    return uniform, local, jnp.concatenate([previous_valid, jnp.repeat(previous_valid, cfg.n_jitter)], 0)


def candidates(key, gain_dim: int, previous, previous_valid, cfg: SearchConfig, safe_anchors=None, safe_ok=None,
               radius=1.0):
    """Uniform (or safe-set) samples + previous optima + jittered copies: ((N, G), valid (N,))."""
    uniform, local, local_valid = candidate_blocks(key, gain_dim, previous, previous_valid, cfg, safe_anchors,
                                                   safe_ok, radius)
    return (jnp.concatenate([uniform, local], 0),
            jnp.concatenate([jnp.ones(cfg.n_samples, bool), local_valid], 0))


def take_rows(blocks, idx):
    """Rows ``idx`` (...,) of the concatenation of ``blocks`` (each (N_i, G)), without building it."""
    out, start = blocks[0][jnp.clip(idx, 0, blocks[0].shape[0] - 1)], blocks[0].shape[0]
    for block in blocks[1:]:
        n = block.shape[0]
        out = jnp.where((idx >= start)[..., None], block[jnp.clip(idx - start, 0, n - 1)], out)
        start += n
    return out


def _unbatched_if_empty(x):
    """A zero-size context part as a fresh constant, so that under vmap it does not batch the network."""
    return jnp.zeros(x.shape, x.dtype) if x.size == 0 else x


def refine(model, belief, task, latent, beta, starts, cfg: SearchConfig, hyper: SearchHyper):
    """Projected gradient ascent from ``starts`` (K, G); returns the refined points (K, G)."""

    def total(g):
        return jnp.sum(_score(model, belief, task, latent, beta, g, hyper)[0])

    grad = jax.grad(total)

    def step(g, i):
        d = grad(g)
        d = d / (jnp.linalg.norm(d, axis=-1, keepdims=True) + 1e-8)
        size = cfg.refine_step_size * (1.0 - i / cfg.refine_steps)
        return jnp.clip(g + size * d, 0.0, 1.0), None

    out, _ = jax.lax.scan(step, starts, jnp.arange(cfg.refine_steps, dtype=jnp.float32))
    return out


def select(score, valid, p_low, min_survival, known_safe=None, improve=None, incumbent_index=None):
    """Index of the best eligible candidate and whether the fallback was used.

    Eligible: ``valid``, ``p_low >= min_survival`` and (with ``improve`` given) ``improve >= 0``.  When no
    candidate is eligible, the fallback is ``incumbent_index`` where that is >= 0 (the improvement or the
    survival-drop constraint is active), else the safest known gains: of the ``known_safe`` candidates (gains that
    already ran without a crash), the one with the highest ``p_low``; when there are none, the valid
    candidate with the highest ``p_low``.
    """
    safe = valid & (p_low >= min_survival)
    if improve is not None:
        safe = safe & (improve >= 0.0)
    fallback = ~jnp.any(safe)
    best = jnp.argmax(jnp.where(safe, score, -jnp.inf))
    pool = valid if known_safe is None else jnp.where(jnp.any(valid & known_safe), valid & known_safe, valid)
    safest = jnp.argmax(jnp.where(pool, p_low, -jnp.inf))
    if incumbent_index is not None:
        safest = jnp.where(incumbent_index >= 0, incumbent_index, safest)
    return jnp.where(fallback, safest, best), fallback


def search(model: OccamModel, belief: Belief, task, latent, previous, previous_valid, beta, key,
           cfg: SearchConfig, hyper: SearchHyper | None = None, safe_anchors=None, safe_ok=None,
           previous_safe=None):
    """Best normalised gains (G,) for one encoded context; returns (gains, AdaptInfo).

    ``safe_anchors`` (K', G) / ``safe_ok`` (K',): gains known to have run without a crash (the safe set's
    centres, used when ``hyper.trust_radius < 1``).  ``previous_safe`` (K,): which of ``previous`` ran
    without a crash (the chance constraint's fallback).
    """
    hyper = cfg.hyper() if hyper is None else hyper
    task, latent = _unbatched_if_empty(task), _unbatched_if_empty(latent)
    uniform, local, local_valid = candidate_blocks(key, model.config.gain_dim, previous, previous_valid, cfg,
                                                   safe_anchors, safe_ok, hyper.trust_radius)
    blocks = [uniform, local]
    phi_local = model.phi_unit(local, task, latent)  # the previous optima are its first K rows
    known, inc = None, None
    if previous_safe is not None:
        known_previous = previous_safe & previous_valid
        known = jnp.zeros(cfg.n_candidates, bool).at[cfg.n_samples:cfg.n_samples + cfg.n_previous].set(known_previous)
        i_inc, phi_inc, active = incumbent(model, belief, phi_local[:cfg.n_previous], known_previous, hyper)
        inc = (phi_inc, active)
    score, mean, std, p_low, p, imp = (jnp.concatenate(z) for z in zip(
        _score_chunked(model, belief, task, latent, beta, uniform, hyper, cfg.score_chunk, inc),
        _score_phi(model, belief, beta, phi_local, hyper, inc)))
    valid = jnp.concatenate([jnp.ones(cfg.n_samples, bool), local_valid])
    if cfg.refine_top_k > 0:
        _, top = jax.lax.top_k(jnp.where(valid, score, -jnp.inf), cfg.refine_top_k)
        refined = refine(model, belief, task, latent, beta, take_rows(blocks, top), cfg, hyper)
        extra = _score(model, belief, task, latent, beta, refined, hyper, inc)
        blocks.append(refined)
        valid = jnp.concatenate([valid, jnp.ones(cfg.refine_top_k, bool)])
        score, mean, std, p_low, p, imp = (jnp.concatenate(z) for z in zip((score, mean, std, p_low, p, imp), extra))
        if known is not None:
            known = jnp.concatenate([known, jnp.zeros(cfg.refine_top_k, bool)])
    fallback_index = None if inc is None else jnp.where(inc[1], cfg.n_samples + i_inc, -1)
    best, fallback = select(score, valid, p_low, hyper.min_survival, known, imp, fallback_index)
    return take_rows(blocks, best), AdaptInfo(score[best], mean[best], std[best], jnp.asarray(beta, jnp.float32),
                                              p[best], fallback)
