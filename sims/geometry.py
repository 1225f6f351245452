"""Rotation helpers shared by the simulators (quadrotor rigid body, quadruped gait controller).

Conventions: quaternions (w, x, y, z) as in MuJoCo; rotation matrices map body -> world;
Euler angles roll, pitch, yaw with R = Rz(yaw) Ry(pitch) Rx(roll) (scipy 'xyz' extrinsic).
"""
from __future__ import annotations

import jax.numpy as jnp


def quat_to_rot(q):
    """(4,) wxyz unit quaternion -> (3, 3) rotation matrix (body -> world)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_mul(a, b):
    """Hamilton product of two (4,) wxyz quaternions."""
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    return jnp.concatenate([jnp.array([aw * bw - av @ bv]), aw * bv + bw * av + jnp.cross(av, bv)])


def euler_rpy(R):
    """(3, 3) -> (roll, pitch, yaw) for R = Rz(yaw) Ry(pitch) Rx(roll) (scipy 'xyz' extrinsic)."""
    roll = jnp.arctan2(R[2, 1], R[2, 2])
    pitch = jnp.arcsin(jnp.clip(-R[2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw
