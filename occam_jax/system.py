"""The System protocol: what every simulated robot or benchmark provides to OCCAM.

Nothing in ``occam_jax`` names a concrete system; everything it needs comes through this
protocol.  A system is a frozen (hashable) dataclass, so it can be a static argument of
``jax.jit``; its methods are pure functions over pytrees, so ``jax.vmap`` over robots
(physical parameters), tasks and keys is free.

One *adaptation interval* (``dT``) is one call of :meth:`System.run_segment`.  It starts
from the simulator state the previous call ended in (reset-free) and returns the raw
performance metrics plus the :class:`Context` the controller is in afterwards, which is
what the model reads when choosing the gains of the next interval.

Shapes (``P`` = params dim, ``G`` = gains, ``M`` = metrics, ``H`` x ``D`` = history window,
``T`` = task-feature dim; ``H``, ``D`` or ``T`` may be 0):

* params ``(P,)`` physical parameters theta, raw units;
* gains ``(G,)`` raw controller gains inside ``[gain_low, gain_high]``;
* metrics ``(M,)`` raw metrics, *before* inversion ``1/(1+m)``;
* ``Context.history`` ``(H, D)``, ``Context.task`` ``(T,)``, both raw (unscaled).
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Context(NamedTuple):
    """What the controller knows before choosing gains: the history window and task features.

    history: (H, D) last ``H`` rows of the sensor/control log, raw units, time-major.
    task:    (T,)   features of the upcoming task segment (e.g. track curvature), raw units.
    """

    history: jax.Array
    task: jax.Array


class Segment(NamedTuple):
    """Result of running one adaptation interval.

    metrics: (M,) raw metrics measured over the interval (finite even when crashed).
    context: Context after the interval (the input for choosing the next gains).
    state:   simulator state to continue from (system-specific pytree).
    crashed: () bool; True when the run failed (left the road, fell, diverged...).
    """

    metrics: jax.Array
    context: Context
    state: Any
    crashed: jax.Array


@dataclasses.dataclass(frozen=True)
class Box:
    """An axis-aligned box ``[low, high]`` (tuples so the dataclass stays hashable)."""

    low: tuple[float, ...]
    high: tuple[float, ...]

    def __post_init__(self):
        if len(self.low) != len(self.high):
            raise ValueError(f"Box low/high lengths differ: {len(self.low)} vs {len(self.high)}")
        if any(lo > hi for lo, hi in zip(self.low, self.high)):
            raise ValueError(f"Box has low > high: {self.low} / {self.high}")

    @property
    def dim(self) -> int:
        return len(self.low)

    def arrays(self) -> tuple[jax.Array, jax.Array]:
        return jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)

    def contains(self, x, atol: float = 0.0) -> np.ndarray:
        """Boolean mask over the leading axes: every coordinate of ``x`` (..., dim) inside."""
        x = np.asarray(x)
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        tol = atol * np.maximum(hi - lo, 1e-30)
        return np.all((x >= lo - tol) & (x <= hi + tol), axis=-1)

    def sample(self, key, shape=()) -> jax.Array:
        lo, hi = self.arrays()
        return jax.random.uniform(key, shape + (self.dim,), minval=lo, maxval=hi)

    def normalise(self, x):
        lo, hi = self.arrays()
        return (x - lo) / (hi - lo)

    def denormalise(self, u):
        lo, hi = self.arrays()
        return lo + u * (hi - lo)


def named(record_type, theta):
    """theta (..., P) -> ``record_type`` (a NamedTuple with P fields) of (...) arrays.

    Each system declares its physical parameters as a small NamedTuple, so code reads
    ``named(QuadrotorParams, theta).mass`` instead of ``theta[0]``.
    """
    theta = jnp.asarray(theta)
    fields = record_type._fields
    if theta.shape[-1:] != (len(fields),):
        raise ValueError(f"{record_type.__name__} has {len(fields)} parameters {fields}, got shape {theta.shape}")
    return record_type(*(theta[..., i] for i in range(len(fields))))


def _at_default(value, default) -> bool:
    """``value == default`` as one bool; False where the comparison has no single truth value (an array)."""
    if value is default:
        return True
    try:
        return bool(value == default)
    except (TypeError, ValueError):
        return False


def kept_fields(record) -> dict:
    """A record's fields, name -> value, less those added after datasets were made (their defaults giving
    those datasets bit for bit) while they hold their defaults, so that adding such a field keeps old
    fingerprints and reprs.  A dataclass marks such a field with metadata ``added_later``, a NamedTuple
    names them in ``_later_fields``; ``vars`` for any other object."""
    if dataclasses.is_dataclass(record):
        return {f.name: getattr(record, f.name) for f in dataclasses.fields(record)
                if not (f.metadata.get("added_later") and _at_default(getattr(record, f.name), f.default))}
    if isinstance(record, tuple) and hasattr(record, "_fields"):
        later, defaults = getattr(record, "_later_fields", ()), record._field_defaults
        return {k: v for k, v in record._asdict().items() if not (k in later and _at_default(v, defaults[k]))}
    return dict(vars(record))


def kept_repr(record) -> str:
    """``Name(field=value, ...)`` over :func:`kept_fields`: a repr that adding a later field leaves unchanged."""
    return f"{type(record).__qualname__}({', '.join(f'{k}={v!r}' for k, v in kept_fields(record).items())})"


def stacked(record) -> jax.Array:
    """Inverse of :func:`named`: a parameter NamedTuple of (...) arrays -> (..., P)."""
    return jnp.stack([jnp.asarray(v) for v in record], -1)


@dataclasses.dataclass(frozen=True)
class ParamSpace:
    """Physical-parameter space: the training box and the full (test) box around it.

    ``sample_ood`` draws every randomised dimension outside the training box but inside the
    full box.  With ``joint_side=True`` all dimensions take the same side (all in their lower
    gaps or all in their upper gaps), as the original Branin test set was built; otherwise
    each dimension picks a non-empty gap independently.
    """

    names: tuple[str, ...]
    train: Box
    full: Box

    def __post_init__(self):
        if not (len(self.names) == self.train.dim == self.full.dim):
            raise ValueError("ParamSpace names/train/full dimensions differ")
        inside = all(
            f_lo <= t_lo and t_hi <= f_hi
            for t_lo, t_hi, f_lo, f_hi in zip(self.train.low, self.train.high, self.full.low, self.full.high)
        )
        if not inside:
            raise ValueError("ParamSpace training box must lie inside the full box")

    @property
    def dim(self) -> int:
        return len(self.names)

    def sample_train(self, key, shape=()) -> jax.Array:
        return self.train.sample(key, shape)

    def sample_edge(self, key, shape=(), fraction: float = 0.2) -> jax.Array:
        """Training-box draws near its faces, as ``sample_ood``'s draws lie beyond them: every
        dimension in the outer ``fraction`` of its training range, on a random side."""
        if not 0.0 < fraction <= 0.5:
            raise ValueError(f"sample_edge needs 0 < fraction <= 0.5, got {fraction}")
        lo, hi = self.train.arrays()
        k_side, k_u = jax.random.split(key)
        upper = jax.random.bernoulli(k_side, 0.5, shape + (self.dim,))
        depth = fraction * jax.random.uniform(k_u, shape + (self.dim,)) * (hi - lo)
        return jnp.where(upper, hi - depth, lo + depth)

    def sample_ood(self, key, shape=(), joint_side: bool = False) -> jax.Array:
        t_lo, t_hi = self.train.arrays()
        f_lo, f_hi = self.full.arrays()
        has_lower, has_upper = t_lo > f_lo, f_hi > t_hi
        if not bool(jnp.all(has_lower | has_upper)):
            empty = [n for n, lo, up in zip(self.names, has_lower, has_upper) if not (lo or up)]
            raise ValueError(f"no out-of-distribution gap for parameters {empty}")
        k_side, k_u = jax.random.split(key)
        side_shape = shape + ((1,) if joint_side else (self.dim,))
        upper = jax.random.bernoulli(k_side, 0.5, side_shape)
        upper = jnp.broadcast_to(upper, shape + (self.dim,))
        upper = jnp.where(has_upper & ~has_lower, True, jnp.where(has_lower & ~has_upper, False, upper))
        lo = jnp.where(upper, t_hi, f_lo)
        hi = jnp.where(upper, f_hi, t_lo)
        u = jax.random.uniform(k_u, shape + (self.dim,))
        # keep strictly outside the training box: never return its boundary value
        u = jnp.clip(u, 1e-3, 1.0 - 1e-3)
        return lo + u * (hi - lo)

    def check(self, params, where: str = "params", box: str = "full") -> None:
        """Raise ValueError if concrete ``params`` (..., P) have the wrong size, NaNs or lie outside ``box``."""
        p = np.asarray(params)
        if p.shape[-1:] != (self.dim,):
            raise ValueError(f"{where}: expected last axis {self.dim} ({', '.join(self.names)}), got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError(f"{where}: contains NaN or inf")
        b = self.full if box == "full" else self.train
        bad = ~b.contains(p, atol=1e-6)
        if np.any(bad):
            raise ValueError(f"{where}: {int(bad.sum())} parameter vector(s) outside the {box} box {b}")


def cross(params, tasks) -> tuple[np.ndarray, Any]:
    """Every parameter vector (N, P) with every task (leading axis K): params (N*K, P), tasks (N*K, ...)."""
    params = np.asarray(params, np.float32)
    n_t = jax.tree.leaves(tasks)[0].shape[0]
    crossed = jax.tree.map(lambda x: np.tile(np.asarray(x), (params.shape[0],) + (1,) * (np.ndim(x) - 1)), tasks)
    return np.repeat(params, n_t, axis=0), crossed


@dataclasses.dataclass(frozen=True)
class System:
    """Base class of every system (benchmarks and robots).

    Subclasses set the class-level description fields and implement the four pure methods.
    ``cost_weights`` r define the reward J = r . y_scaled that OCCAM maximises, where
    y_scaled is the standard-scaled *inverted* metric vector.  Robots may name a
    ``survival_metric``: the index of a metric that is 1.0 when the interval ended without a
    crash and 0.0 otherwise (cost weight 0, so it is not part of the reported reward); the
    search can value it (``SearchConfig.survival_weight``, ``min_survival``).  A system with a
    survival metric is a *robot*: its runs can crash.

    Evaluation sets belong to the system: :meth:`test_set` builds them by name, and
    :meth:`baseline_variants` offers fixed-gain controller variants (e.g. the quadrotor's L1).
    """

    name: str = "system"
    params: ParamSpace = None  # type: ignore[assignment]
    gain_names: tuple[str, ...] = ()
    gains: Box = None  # type: ignore[assignment]
    nominal_gains: tuple[float, ...] = ()
    metric_names: tuple[str, ...] = ()
    invert_metrics: tuple[bool, ...] = ()
    cost_weights: tuple[float, ...] = ()
    history_length: int = 0
    history_names: tuple[str, ...] = ()
    task_dim: int = 0
    ood_joint_side: bool = False
    survival_metric: int | None = None
    # fixed reporting normaliser ((M,) mean, (M,) std of the inverted metrics; occam_jax.normaliser),
    # attached by sims.get_system; None = the identity (toy systems in tests)
    normaliser: tuple | None = None

    # -- sizes ---------------------------------------------------------------------------
    @property
    def n_gains(self) -> int:
        return len(self.gain_names)

    @property
    def n_metrics(self) -> int:
        return len(self.metric_names)

    @property
    def history_dim(self) -> int:
        return len(self.history_names)

    # -- pure functions every system implements -------------------------------------------
    def sample_task(self, key) -> Any:
        """A random training task (pytree of arrays; may be an empty array)."""
        del key
        return jnp.zeros((0,), jnp.float32)

    def init_state(self, params, task, key) -> Any:
        """Simulator state at the start of an episode."""
        raise NotImplementedError

    def initial_context(self, params, task, state) -> Context:
        """Context before any segment has run (zeros history by default)."""
        del params, task, state
        return self.empty_context()

    def run_segment(self, params, gains, task, state, key) -> Segment:
        """Run one adaptation interval with ``gains`` from ``state``."""
        raise NotImplementedError

    def run_initial(self, params, gains, task, state, key) -> Segment:
        """The warm-up segment that produces the first history (default: one normal segment)."""
        return self.run_segment(params, gains, task, state, key)

    def make_segment(self, metrics, context: Context, state, crashed) -> Segment:
        """The Segment of an interval from its measured metrics.  A robot's survival metric
        (1.0, or 0.0 when ``crashed``) is inserted at ``survival_metric`` here, so it always
        equals 1 - crashed; ``metrics`` holds the other M - 1 (all M for a system without one)."""
        crashed = jnp.asarray(crashed, bool)
        if self.is_robot:
            metrics = jnp.insert(metrics, self.survival_metric, (~crashed).astype(metrics.dtype))
        return Segment(metrics=metrics, context=context, state=state, crashed=crashed)

    def sample_gains(self, key) -> jax.Array:
        """Random gains (G,) for dataset generation (default: uniform in the gain box)."""
        return self.gains.sample(key)

    # -- evaluation sets -------------------------------------------------------------------
    @property
    def is_robot(self) -> bool:
        return self.survival_metric is not None

    def test_tasks(self) -> Any:
        """Fixed test tasks (pytree with a leading axis) crossed with every test vehicle, or None to
        draw one random task per vehicle (the benchmarks)."""
        return None

    def test_set_names(self) -> tuple[str, ...]:
        return ("ood", "in_distribution")

    def test_set(self, name: str, key, n: int) -> tuple[np.ndarray, Any]:
        """``(params (R, P), tasks with leading axis R)`` of the evaluation set called ``name``:
        :meth:`test_params` crossed with every fixed test task (robots) or paired with one random
        task each (the benchmarks)."""
        k_p, k_t = jax.random.split(key)
        return self.with_test_tasks(self.test_params(name, k_p, n), k_t)

    def test_params(self, name: str, key, n: int) -> np.ndarray:
        """``(n, P)`` parameter vectors of the evaluation set ``name``.

        ``"ood"``: outside the training box on every randomised dimension (robots: half with all
        dimensions on one side, half with each side drawn independently); ``"in_distribution"``:
        inside the training box.
        """
        if name == "ood":
            return self._ood_params(key, n)
        if name == "in_distribution":
            return np.asarray(self.params.sample_train(key, (n,)))
        raise ValueError(f"{self.name}: unknown test set {name!r}; choose one of {list(self.test_set_names())}")

    def with_test_tasks(self, params, key) -> tuple[np.ndarray, Any]:
        """Cross ``params`` (N, P) with the fixed test tasks, or pair each with a random task."""
        params = np.asarray(params, np.float32)
        tasks = self.test_tasks()
        if tasks is None:
            return params, jax.vmap(self.sample_task)(jax.random.split(key, params.shape[0]))
        return cross(params, tasks)

    def _ood_params(self, key, n: int) -> np.ndarray:
        if not self.is_robot:
            return np.asarray(self.params.sample_ood(key, (n,), joint_side=self.ood_joint_side))
        k1, k2 = jax.random.split(key)
        joint = self.params.sample_ood(k1, (n // 2,), joint_side=True)
        free = self.params.sample_ood(k2, (n - n // 2,), joint_side=False)
        return np.concatenate([np.asarray(joint), np.asarray(free)])

    @property
    def nominal_params(self) -> np.ndarray:
        """(P,) the design-point parameters (robots: the nominal vehicle; default the training-box centre)."""
        lo, hi = (np.asarray(b, np.float32) for b in (self.params.train.low, self.params.train.high))
        return 0.5 * (lo + hi)

    def baseline_variants(self) -> dict[str, "System"]:
        """Named controller variants that run the nominal gains as a fixed-gain baseline (default none)."""
        return {}

    # -- reporting -------------------------------------------------------------------------
    def reward(self, metrics_raw):
        """Reported reward J = r . normalised inverted metrics with the fixed normaliser; (..., M) -> (...)."""
        y = self.invert(metrics_raw)
        if self.normaliser is not None:
            mean, std = (jnp.asarray(v, y.dtype) for v in self.normaliser)
            y = (y - mean) / std
        return y @ jnp.asarray(self.cost_weights, y.dtype)

    # -- helpers -------------------------------------------------------------------------
    def empty_context(self) -> Context:
        return Context(
            history=jnp.zeros((self.history_length, self.history_dim), jnp.float32),
            task=jnp.zeros((self.task_dim,), jnp.float32),
        )

    def invert(self, metrics):
        """Apply 1/(1+m) to the metrics flagged in ``invert_metrics``; (..., M) -> (..., M)."""
        mask = jnp.asarray(self.invert_metrics, bool)
        return jnp.where(mask, 1.0 / (1.0 + metrics), metrics)

    def check_gains(self, gains, where: str = "gains") -> None:
        """Raise ValueError for concrete gains (..., G) of the wrong size, NaN or outside the box."""
        g = np.asarray(gains)
        if g.shape[-1:] != (self.n_gains,):
            raise ValueError(
                f"{where}: {self.name} expects {self.n_gains} gains ({', '.join(self.gain_names)}), got shape {g.shape}"
            )
        if not np.all(np.isfinite(g)):
            raise ValueError(f"{where}: contains NaN or inf")
        bad = ~self.gains.contains(g, atol=1e-6)
        if np.any(bad):
            raise ValueError(f"{where}: {int(bad.sum())} gain vector(s) outside the bounds {self.gains}")
