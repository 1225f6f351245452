"""Geometric SE(3) tracking controller (Lee et al. 2010, rotorpy's form) and an L1 force estimator.

The controller only knows the NOMINAL Crazyflie (mass, inertia, k_eta, k_m); it never sees
theta.  Gains g (8,) = [kp_x, kp_y, kp_z, kd_x, kd_y, kd_z, k_R, k_Omega].

    F_des = m_nom (-Kp e_x - Kd e_v + a_ref + g e3) - d_hat        (d_hat = 0 without L1)
    u1    = F_des . R e3
    R_des = [b2 x b3, b2, b3],  b3 = F_des/|F_des|,  b2 = b3 x c1 / |.|,  c1 = [cos yaw, sin yaw, 0]
    e_R   = vee(R_des^T R - R^T R_des) / 2,   e_W = omega - [0, 0, yaw_rate_ref]
    M     = J_nom (-k_R e_R - k_Omega e_W) + omega x J_nom omega
    rotor thrusts = A_nom^-1 [u1, M];  speeds = sign(f/k_eta_nom) sqrt(|f/k_eta_nom|)
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import params as quad_params
from .rigid_body import vee
from .trajectory import Reference

GAIN_NAMES = ("kp_x", "kp_y", "kp_z", "kd_x", "kd_y", "kd_z", "k_R", "k_Omega")
GAIN_LOW = (0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 200.0, 30.0)
GAIN_HIGH = (20.0, 20.0, 30.0, 20.0, 20.0, 30.0, 600.0, 60.0)
NOMINAL_GAINS = (6.5, 6.5, 15.0, 6.5, 6.5, 15.0, 544.0, 46.64)


def allocation_matrix(k_eta, k_m=quad_params.K_M) -> np.ndarray:
    """(4, 4) map from rotor thrusts to [total thrust, Mx, My, Mz] (numpy, static)."""
    rp = quad_params.ROTOR_POS
    return np.stack([np.ones(4), rp[:, 1], -rp[:, 0], (k_m / k_eta) * quad_params.ROTOR_DIR])


class Command(NamedTuple):
    """Controller output: rotor speed command (4,) rad/s (unclipped), thrust u1 () N, F_des (3,) N."""

    rotor_speeds: jax.Array
    thrust: jax.Array
    force: jax.Array


def se3_control(gains, ref: Reference, pos, vel, R, omega, d_hat=None, nominal=quad_params.NOMINAL) -> Command:
    """One evaluation of the SE(3) law with the nominal model; shapes as in the module doc."""
    m_nom = nominal[0]
    J_nom = jnp.asarray(nominal[1:4], pos.dtype)
    kp, kd, kR, kW = gains[0:3], gains[3:6], gains[6], gains[7]
    F = m_nom * (-kp * (pos - ref.pos) - kd * (vel - ref.vel) + ref.acc + jnp.array([0.0, 0.0, quad_params.GRAVITY]))
    if d_hat is not None:
        F = F - d_hat
    u1 = F @ R[:, 2]
    b3 = F / jnp.maximum(jnp.linalg.norm(F), 1e-9)
    c1 = jnp.stack([jnp.cos(ref.yaw), jnp.sin(ref.yaw), jnp.zeros_like(ref.yaw)])
    b2 = jnp.cross(b3, c1)
    b2 = b2 / jnp.maximum(jnp.linalg.norm(b2), 1e-9)
    b1 = jnp.cross(b2, b3)
    Rd = jnp.stack([b1, b2, b3], axis=1)
    eR = 0.5 * vee(Rd.T @ R - R.T @ Rd)
    eW = omega - jnp.stack([jnp.zeros_like(ref.yaw_rate), jnp.zeros_like(ref.yaw_rate), ref.yaw_rate])
    M = J_nom * (-kR * eR - kW * eW) + jnp.cross(omega, J_nom * omega)
    A_inv = jnp.asarray(np.linalg.inv(allocation_matrix(nominal[4])), pos.dtype)
    f = A_inv @ jnp.concatenate([u1[None], M])
    s = f / nominal[4]
    speeds = jnp.sign(s) * jnp.sqrt(jnp.abs(s))
    return Command(rotor_speeds=speeds, thrust=u1, force=F)


# ----------------------------------------------------------------------------- L1 adaptation
class L1State(NamedTuple):
    """Velocity predictor v_hat (3,) m/s and filtered force-disturbance estimate d_hat (3,) N,
    both in the WORLD frame."""

    v_hat: jax.Array
    d_hat: jax.Array


def l1_init(vel) -> L1State:
    return L1State(v_hat=vel, d_hat=jnp.zeros_like(vel))


def l1_adapt(
    l1: L1State, vel, ts: float, a_s: float = -1.0, alpha: float = 0.8, max_force: float = 0.6, mass=quad_params.NOMINAL[0]
) -> L1State:
    """Piecewise-constant adaptation law + first-order low-pass filter.

    Model (nominal mass): m dv/dt = m g_vec + R e3 u1 + d.  With predictor error
    e = v_hat - v and Hurwitz A = a_s I, the raw estimate is
    sigma = -m Phi^-1 e^{A Ts} e,  Phi = A^-1 (e^{A Ts} - I) = (e^{a_s Ts} - 1)/a_s,
    the constant force that would cancel the error over the next hold.  Then
    d_hat <- alpha d_hat + (1 - alpha) sigma  (world frame, no sign flip), then projected
    onto the ball |d_hat| <= max_force.
    """
    ea = np.exp(a_s * ts)
    phi = (ea - 1.0) / a_s
    sigma = -mass * (ea / phi) * (l1.v_hat - vel)
    d = alpha * l1.d_hat + (1.0 - alpha) * sigma
    n = jnp.linalg.norm(d)
    d = d * jnp.minimum(1.0, max_force / jnp.maximum(n, 1e-12))
    return l1._replace(d_hat=d)


def l1_predict(l1: L1State, vel, R, u1, ts: float, a_s: float = -1.0, mass=quad_params.NOMINAL[0]) -> L1State:
    """Propagate the predictor over one hold Ts (exact for constant inputs):
    dv_hat/dt = g_vec + (R e3 u1 + d_hat)/m + a_s (v_hat - v)."""
    drive = jnp.array([0.0, 0.0, -quad_params.GRAVITY]) + (R[:, 2] * u1 + l1.d_hat) / mass
    ea = np.exp(a_s * ts)
    phi = (ea - 1.0) / a_s
    # e' = a_s e + (drive - dv/dt); treat v as held: v_hat(Ts) = v + e^{a Ts} e + Phi drive
    v_hat = vel + ea * (l1.v_hat - vel) + phi * drive
    return l1._replace(v_hat=v_hat)
