"""Crazyflie constants, parameter boxes and the flyability rule.

theta = [mass (kg), Ixx, Iyy, Izz (kg m^2), k_eta (N/(rad/s)^2)], shape (5,).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occam_jax.system import Box, ParamSpace, named

GRAVITY = 9.81
ARM = 0.043  # m, centre to rotor hub
ROTOR_SPEED_MAX = 2500.0  # rad/s
ROTOR_SPEED_MIN = 0.0
TAU_MOTOR = 0.005  # s, first-order motor lag
K_M = 7.8e-10  # N m/(rad/s)^2, rotor yaw-moment coefficient (not randomised)
# rotor hub positions in the body frame (X configuration), (4, 3); rotor i spins in ROTOR_DIR[i]
_S = ARM / np.sqrt(2.0)
ROTOR_POS = np.array([[_S, _S, 0.0], [_S, -_S, 0.0], [-_S, -_S, 0.0], [-_S, _S, 0.0]])
ROTOR_DIR = np.array([1.0, -1.0, 1.0, -1.0])

# optional aerodynamics (rotorpy's Crazyflie values of the paper era); off by default
C_DRAG = (5e-3, 5e-3, 1e-2)  # parasitic drag, N/(m/s)^2, body axes
K_D = 1.025e-6  # rotor (H-force) drag, N/(rad/s * m/s), in-plane
K_Z = 7.553e-7  # induced inflow, N/(rad/s * m/s), along the rotor axis

class QuadrotorParams(NamedTuple):
    """The randomised physical parameters theta (5,)."""

    mass: jax.Array  # kg
    Ixx: jax.Array  # kg m^2, principal inertia
    Iyy: jax.Array
    Izz: jax.Array
    k_eta: jax.Array  # N/(rad/s)^2, rotor thrust coefficient

    @property
    def inertia(self) -> jax.Array:
        """(..., 3) principal inertia."""
        return jnp.stack([self.Ixx, self.Iyy, self.Izz], -1)


PARAM_NAMES = QuadrotorParams._fields
NOMINAL = (0.03, 1.43e-5, 1.43e-5, 2.89e-5, 2.3e-8)
# A Hummingbird-class vehicle: far outside even the full box, 5x the Crazyflie's mass (the last
# out-of-distribution test vehicle).
HUMMINGBIRD = (0.15, 3.65e-3, 3.68e-3, 7e-3, 2e-6)
TRAIN_BOX = Box(low=(0.02, 2e-6, 2e-6, 2e-6, 2e-8), high=(0.09, 9e-4, 9e-4, 9e-4, 8e-7))
FULL_BOX = Box(low=(0.01, 1e-6, 1e-6, 1e-6, 1e-8), high=(0.1, 1e-3, 1e-3, 1e-3, 1e-6))


def hover_speed(mass, k_eta):
    """Rotor speed (rad/s) at which four rotors balance m g: sqrt(m g / (4 k_eta))."""
    return jnp.sqrt(mass * GRAVITY / (4.0 * k_eta))


def can_hover(params, speed_max: float = ROTOR_SPEED_MAX):
    """(...,5) -> (...,) bool: the original's ``ensure_flies`` rule k_eta (w_max/2)^2 > m g / 4.

    Note the nominal Crazyflie itself fails it (it hovers at 1789 rad/s > 1250); the rule
    is a sampling filter, not a physical hover limit.
    """
    p = named(QuadrotorParams, params)
    return p.k_eta * (speed_max / 2.0) ** 2 > p.mass * GRAVITY / 4.0


def resample_flyable(key, sample_fn, shape=(), rounds: int = 64):
    """Draw ``sample_fn(key, shape) -> (*shape, 5)`` rejecting rows that cannot hover.

    Fixed-shape rejection sampling (jit-able, one call of ``sample_fn``): ``rounds``
    candidates are drawn per row and the first one passing ``can_hover`` is kept.  A row
    whose every candidate fails (probability < 0.75^64 for the boxes here) keeps its first
    candidate, so callers who need a guarantee should check ``can_hover``.
    """
    cand = sample_fn(key, (rounds,) + tuple(shape))  # (R, *shape, 5)
    ok = can_hover(cand)  # (R, *shape)
    first = jnp.argmax(ok, axis=0)  # (*shape,)
    return jnp.take_along_axis(cand, first[None, ..., None], axis=0)[0]


@functools.partial(jax.jit, static_argnums=(0, 2, 3, 4))
def _sample(space: "QuadParamSpace", key, shape, kind: str, joint_side: bool):
    # jitted (eager sampling is op-by-op and slow on this CPU); the base class's Python-level
    # checks run on constants, which ensure_compile_time_eval keeps concrete
    with jax.ensure_compile_time_eval():
        if kind == "train":
            fn = lambda k, s: ParamSpace.sample_train(space, k, s)
        else:
            fn = lambda k, s: ParamSpace.sample_ood(space, k, s, joint_side)
        return resample_flyable(key, fn, shape)


@dataclasses.dataclass(frozen=True)
class QuadParamSpace(ParamSpace):
    """ParamSpace whose samplers reject parameter vectors that cannot hover (``can_hover``)."""

    def sample_train(self, key, shape=()):
        return _sample(self, key, tuple(shape), "train", False)

    def sample_ood(self, key, shape=(), joint_side: bool = False):
        return _sample(self, key, tuple(shape), "ood", bool(joint_side))


PARAM_SPACE = QuadParamSpace(names=PARAM_NAMES, train=TRAIN_BOX, full=FULL_BOX)
