"""3-D ellipse reference trajectories (the original's fixed circular trajectories).

x_ref(t) = c + [rx cos(wx t), ry sin(wy t), rz sin(wz t)],  w = 2 pi f,  yaw_ref = 0.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class EllipseTask(NamedTuple):
    """A tracking task; every leaf (3,) float32 (or (N, 3) for a stack of tasks).

    centre: (3,) m;  radius: (3,) m;  freq: (3,) Hz.
    """

    centre: jax.Array
    radius: jax.Array
    freq: jax.Array


class Reference(NamedTuple):
    """Flat outputs at one time: pos, vel, acc (3,) each; yaw, yaw_rate ()."""

    pos: jax.Array
    vel: jax.Array
    acc: jax.Array
    yaw: jax.Array
    yaw_rate: jax.Array


def reference(task: EllipseTask, t) -> Reference:
    """Analytic position/velocity/acceleration of the ellipse at time ``t`` (scalar)."""
    w = 2.0 * jnp.pi * task.freq
    ph = w * t
    c, s = jnp.cos(ph), jnp.sin(ph)
    # x axis uses cos, y and z use sin
    sel = jnp.array([1.0, 0.0, 0.0])
    base = sel * c + (1.0 - sel) * s  # (3,)
    dbase = sel * (-s) + (1.0 - sel) * c  # d/dphase
    pos = task.centre + task.radius * base
    vel = task.radius * w * dbase
    acc = -task.radius * w**2 * base
    z = jnp.zeros((), pos.dtype)
    return Reference(pos=pos, vel=vel, acc=acc, yaw=z, yaw_rate=z)


def sample_task(key, max_freq: float = 0.7) -> EllipseTask:
    """Training distribution: freq ~ U[0, max_freq)^3 Hz, centre ~ U[0,1)^3, radius ~ (U[0,1)^3 + 0.25) * 2."""
    kf, kc, kr = jax.random.split(key, 3)
    return EllipseTask(
        centre=jax.random.uniform(kc, (3,)),
        radius=(jax.random.uniform(kr, (3,)) + 0.25) * 2.0,
        freq=jax.random.uniform(kf, (3,), maxval=max_freq),
    )


def make_task(centre, radius, freq) -> EllipseTask:
    f = lambda x: jnp.asarray(x, jnp.float32)
    return EllipseTask(centre=f(centre), radius=f(radius), freq=f(freq))


TEST_RADII = ((1.0, 1.0, 1.0), (2.0, 2.0, 2.0), (0.5, 0.5, 0.0))
TEST_CENTRES = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
TEST_FREQS = ((0.2, 0.2, 0.2), (0.15, 0.15, 0.15), (0.15, 0.15, 0.15))  # ood_params_2/3, id_params_1
TEST_FREQS_OOD1 = ((0.5, 0.5, 0.5),) * 3  # the paper's ood_params_1 test set


def fixed_test_tasks(freqs=TEST_FREQS) -> EllipseTask:
    """The three fixed test trajectories stacked: every leaf (3, 3) (task, axis)."""
    return make_task(TEST_CENTRES, TEST_RADII, freqs)
