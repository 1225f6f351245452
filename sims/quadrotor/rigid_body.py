"""Rotation helpers and the analytic (hand-written, pure-JAX) rigid-body backend.

Conventions: world z up, gravity -z; quaternions (w, x, y, z) as in MuJoCo; angular
velocity ``omega`` in the body frame; linear velocity ``vel`` in the world frame.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..geometry import quat_mul, quat_to_rot
from . import params as quad_params


class Body(NamedTuple):
    """Rigid-body state: pos (3,), quat (4,) wxyz, vel (3,) world, omega (3,) body."""

    pos: jax.Array
    quat: jax.Array
    vel: jax.Array
    omega: jax.Array


def vee(S):
    """Skew-symmetric (3, 3) -> (3,)."""
    return jnp.array([S[2, 1], S[0, 2], S[1, 0]])


# ----------------------------------------------------------------------------- motors
def motor_substep(w0, w_cmd, h, tau=quad_params.TAU_MOTOR):
    """Exact first-order lag over a hold of length ``h`` for constant command ``w_cmd``.

    Returns (w1, mean_w2): the rotor speeds (4,) at the end of the hold and the exact
    time average of w(t)^2 over it, so thrust k_eta * mean_w2 is the hold's mean thrust.
    """
    a = jnp.exp(-h / tau)
    d = w0 - w_cmd
    w1 = w_cmd + d * a
    r1 = tau / h * (1.0 - a)
    r2 = tau / (2.0 * h) * (1.0 - a * a)
    mean_w2 = w_cmd**2 + 2.0 * w_cmd * d * r1 + d * d * r2
    return w1, mean_w2


def rotor_wrench(mean_w2, k_eta, k_m=quad_params.K_M):
    """Body-frame thrust (4,) per rotor and yaw torque () from mean squared rotor speeds (4,)."""
    thrusts = k_eta * mean_w2
    yaw_torque = jnp.sum(jnp.asarray(quad_params.ROTOR_DIR, mean_w2.dtype) * k_m * mean_w2)
    return thrusts, yaw_torque


def aero_wrench(body: Body, rotor_speeds):
    """Optional rotorpy-style aerodynamics: body-frame force (3,) and moment (3,).

    Parasitic drag -|v_b| C_D v_b at the CoM plus rotor drag -w_i diag(k_d, k_d, k_z) v_i at
    each hub (v_i: local airspeed in the body frame, no wind).
    """
    R = quat_to_rot(body.quat)
    vb = R.T @ body.vel
    rp = jnp.asarray(quad_params.ROTOR_POS, vb.dtype)  # (4, 3)
    cd = jnp.asarray(quad_params.C_DRAG, vb.dtype)
    kd = jnp.asarray([quad_params.K_D, quad_params.K_D, quad_params.K_Z], vb.dtype)
    drag = -jnp.linalg.norm(vb) * cd * vb
    local = vb[None, :] + jnp.cross(body.omega[None, :], rp)  # (4, 3)
    h = -rotor_speeds[:, None] * kd[None, :] * local  # (4, 3)
    force = drag + h.sum(0)
    moment = jnp.cross(rp, h).sum(0)
    return force, moment


# ----------------------------------------------------------------------------- analytic backend
def body_derivative(body: Body, force_b, moment_b, mass, inertia):
    """Newton-Euler time derivative with a constant body-frame wrench; inertia (3,) principal."""
    R = quat_to_rot(body.quat)
    acc = R @ force_b / mass + jnp.array([0.0, 0.0, -quad_params.GRAVITY])
    qdot = 0.5 * quat_mul(body.quat, jnp.concatenate([jnp.zeros(1), body.omega]))
    Jw = inertia * body.omega
    wdot = (moment_b - jnp.cross(body.omega, Jw)) / inertia
    return Body(pos=body.vel, quat=qdot, vel=acc, omega=wdot)


def thrust_wrench(thrusts, yaw_torque):
    """Per-rotor thrust (4,) along body z and yaw torque () -> body force (3,), moment (3,)."""
    rp = jnp.asarray(quad_params.ROTOR_POS, thrusts.dtype)
    force = jnp.array([0.0, 0.0, 1.0]) * jnp.sum(thrusts)
    moment = jnp.array([jnp.sum(rp[:, 1] * thrusts), -jnp.sum(rp[:, 0] * thrusts), yaw_torque])
    return force, moment


def analytic_step(body: Body, wrench_fn, mass, inertia, h):
    """One RK4 step of length ``h``; ``wrench_fn(body) -> (force_b, moment_b)`` (body frame)."""

    def f(b):
        fb, mb = wrench_fn(b)
        return body_derivative(b, fb, mb, mass, inertia)

    add = lambda b, k, s: jax.tree.map(lambda x, y: x + s * y, b, k)
    k1 = f(body)
    k2 = f(add(body, k1, h / 2))
    k3 = f(add(body, k2, h / 2))
    k4 = f(add(body, k3, h))
    new = jax.tree.map(lambda x, a, b, c, d: x + h / 6 * (a + 2 * b + 2 * c + d), body, k1, k2, k3, k4)
    return new._replace(quat=new.quat / jnp.linalg.norm(new.quat))
