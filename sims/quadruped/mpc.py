"""Convex model-predictive stance control on the single-rigid-body model (after Di Carlo et al.,
IROS 2018), condensed and solved with the fixed-iteration box QP of :mod:`qp`.

Model (heading frame H: the current yaw removed, origin at the trunk; horizon of N steps of
dt = 1 / (freq N), i.e. one gait cycle): the trunk is one rigid body of the robot's nominal
mass m and composite inertia I (standing pose) driven by the ground-reaction forces f_i of the
feet in contact,

    v' = sum_i f_i / m + g,                 p' = v,
    w' = I^-1 Rz(psi)^T sum_i r_i x f_i,    Theta' = w      (small roll/pitch, linearised yaw),

with psi the reference yaw along the horizon and r_i the foot positions relative to the
predicted trunk position (current stance feet stay where they are, swing feet land at their
nominal footholds).  Every axis is then a double integrator in its own acceleration, so the
condensed cost sum_k Q (x_k - x_ref,k)^2 is block-diagonal over the 6 axes with N x N blocks
that depend only on dt and the weights; the forces enter through the per-step map from forces
to accelerations.  Each force is written in the edges of its friction pyramid,
f = E lam, lam >= 0 (E's columns (+-mu, 0, 1), (0, +-mu, 1)), so the pyramid and f_z >= 0 hold
by construction and the QP has box constraints only; feet out of contact at a step have no
columns (their lam stay 0).  Cost: the state cost plus alpha ||lam||^2.  The roll/pitch
reference is a fraction of the trunk's free rocking on the gait's support line
(:func:`rocking_reference`; zero for trot and pronk).  The legs' reaction to their own planned
motion relative to the trunk (:func:`swing_reaction`) enters the free response as known moments.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from . import go1
from .qp import solve_box_qp

HORIZON = 10  # MPC steps per gait cycle


class MPCWeights(NamedTuple):
    """State weights of the condensed cost (per unit^2) and the force regularisation."""

    w_rp: float = 3.0  # roll, pitch (rad)
    w_yaw: float = 20.0  # yaw (rad) relative to the integrated command
    w_xy: float = 3.0  # horizontal position (m) relative to the integrated command
    w_z: float = 100.0  # height (m)
    w_wxy: float = 0.03  # roll/pitch rate (rad/s)
    w_wz: float = 1.0  # yaw rate
    w_vxy: float = 0.2  # horizontal velocity (m/s)
    w_vz: float = 0.1  # vertical velocity
    alpha: float = 4e-5  # force regularisation per N^2 (on the pyramid coordinates)


@functools.lru_cache(maxsize=None)
def srb_inertia(height: float = 0.30, width: float = 0.275) -> np.ndarray:
    """(3, 3) composite inertia of the whole robot about its CoM, trunk frame, standing with the
    feet under the hips at trunk height ``height`` and stance width ``width``."""
    from .gait import leg_ik

    m = go1.mj_model()
    d = mujoco.MjData(m)
    feet = np.stack([go1.HIP_POS[:, 0], go1.SIDE * width / 2.0, np.full(4, -(height - go1.FOOT_RADIUS))], axis=1)
    with jax.ensure_compile_time_eval():  # a constant, also when first needed inside a trace
        q = np.concatenate([np.asarray(leg_ik(jnp.asarray(feet[i] - go1.HIP_POS[i]), float(go1.SIDE[i]))) for i in range(4)])
    d.qpos[:] = np.concatenate([[0.0, 0.0, height, 1.0, 0.0, 0.0, 0.0], q])
    mujoco.mj_forward(m, d)
    mass = m.body_mass[1:]
    com = (mass[:, None] * d.xipos[1:]).sum(0) / mass.sum()
    inertia = np.zeros((3, 3))
    for b in range(1, m.nbody):
        R = d.ximat[b].reshape(3, 3)
        r = d.xipos[b] - com
        inertia += R @ np.diag(m.body_inertia[b]) @ R.T + m.body_mass[b] * (r @ r * np.eye(3) - np.outer(r, r))
    return inertia


@functools.lru_cache(maxsize=None)
def integrator_blocks(n: int):
    """Condensed double integrator with piecewise-constant acceleration a_j over steps of length dt:
    v_k = v_0 + dt sum_j G1[k, j] a_j and p_k = p_0 + k dt v_0 + dt^2 sum_j G2[k, j] a_j
    (k = 1..n rows, j = 0..n-1 columns).  Returns (G1, G2) as float32 numpy arrays."""
    k = np.arange(1, n + 1)[:, None]
    j = np.arange(n)[None, :]
    g1 = (j < k).astype(np.float32)
    g2 = np.where(j < k, k - j - 0.5, 0.0).astype(np.float32)
    return g1, g2


def edge_matrix(mu):
    """(3, 4) friction-pyramid edges: f = E lam with lam >= 0 <=> f_z >= 0, |f_x|, |f_y| <= mu f_z."""
    z, o = jnp.zeros_like(mu), jnp.ones_like(mu)
    return jnp.stack([jnp.stack([mu, -mu, z, z]), jnp.stack([z, z, mu, -mu]), jnp.stack([o, o, o, o])])


def skew(r):
    return jnp.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


def rot_z(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def arc_displacement(v_xy, wz, t):
    """Displacement after time t of a point moving at body velocity v_xy while turning at wz."""
    w = jnp.where(jnp.abs(wz) < 1e-3, 1e-3, wz)
    s, c = jnp.sin(w * t), jnp.cos(w * t)
    return jnp.stack([s * v_xy[0] - (1 - c) * v_xy[1], (1 - c) * v_xy[0] + s * v_xy[1]]) / w


class MPCProblem(NamedTuple):
    """One robot's condensed QP in pyramid coordinates lam (N, 16) (4 feet x 4 edges)."""

    me: jax.Array  # (N, 6, 16) per-step map lam -> (force / m, I^-1 moment) accelerations
    hw: jax.Array  # (6, N, N) per-axis Hessian blocks
    g: jax.Array  # (N, 6) per-axis linear terms
    alpha: jax.Array  # () regularisation
    edges: jax.Array  # (3, 4) E
    dt: jax.Array  # () step length
    p_err: jax.Array  # (N, 6) free-response minus reference positions/angles at the step ends
    v_err: jax.Array  # (N, 6) the same for the velocities


def matvec(prob: MPCProblem, lam):
    w = jnp.einsum("jac,jc->ja", prob.me, lam)
    hw = jnp.einsum("ajl,la->ja", prob.hw, w)
    return jnp.einsum("jac,ja->jc", prob.me, hw) + 2.0 * prob.alpha * lam


def linear_term(prob: MPCProblem):
    return jnp.einsum("jac,ja->jc", prob.me, prob.g)


def diag_and_rows(prob: MPCProblem):
    """diag(H) and Gershgorin-type row bounds of |D H D| (see :func:`qp.solve_box_qp`)."""
    hdiag = jnp.diagonal(prob.hw, axis1=1, axis2=2)  # (6, N)
    d = jnp.einsum("jac,aj->jc", prob.me**2, hdiag) + 2.0 * prob.alpha
    s = 1.0 / jnp.sqrt(d)
    inner = jnp.einsum("lad,ld->la", jnp.abs(prob.me), s)  # (N, 6)
    rows = s * jnp.einsum("jac,ajl,la->jc", jnp.abs(prob.me), jnp.abs(prob.hw), inner) + 2.0 * prob.alpha * s * s
    return d, rows


class MPCInput(NamedTuple):
    """What the planner needs, all in the heading frame H (trunk origin, current yaw removed)."""

    rp: jax.Array  # (2,) roll, pitch
    omega: jax.Array  # (3,) angular velocity
    vel: jax.Array  # (3,) linear velocity
    height: jax.Array  # () trunk height above the ground
    feet: jax.Array  # (4, 3) foot positions relative to the trunk origin
    stance: jax.Array  # (4,) bool, in contact now
    phase: jax.Array  # (4,) foot phases in [0, 1) (stance while < 0.5)
    freq: jax.Array  # () step frequency, Hz
    touchdown: jax.Array  # (4, 2) nominal footholds relative to the hips' trunk position at touchdown
    v_cmd: jax.Array  # (2,) commanded horizontal velocity (body-yaw frame)
    wz_cmd: jax.Array  # () commanded yaw rate
    h_des: jax.Array  # () desired trunk height
    offset: jax.Array  # (3,) integrated tracking error: desired minus actual x, y, yaw


def periodic_integrals(a, dt):
    """Velocities and positions (each (N, d)) at the step ends of a double integrator driven by the
    piecewise-constant accelerations ``a`` (N, d) over one period of N steps of ``dt`` (the mean
    acceleration removed), each shifted to zero mean: the periodic solution."""
    a = a - a.mean(0)
    v = dt * jnp.cumsum(a, axis=0)
    v = v - v.mean(0)
    p = dt * jnp.cumsum(v - 0.5 * dt * a, axis=0)
    return v, p - p.mean(0)


def rocking_reference(r, contact, mass, inv_i, psi, dt):
    """Periodic roll/pitch rocking of the trunk on the gait's contact schedule (one cycle of N
    steps): the model's angular accelerations when the weight, shared equally by the feet in
    contact (r (N, 4, 3) relative to the trunk, contact (N, 4)), pushes straight up; zero for a
    support line through the trunk (trot's diagonals, pronk's four feet).  Returns their periodic
    integrals ((N, 2) rates, (N, 2) angles) at the step ends."""
    c = contact.astype(jnp.float32)
    share = c / jnp.maximum(c.sum(1, keepdims=True), 1.0)  # weight share of each foot
    moment = jnp.sum(share[..., None] * jnp.cross(r, jnp.array([0.0, 0.0, mass * 9.81])), axis=1)
    ang = jax.vmap(lambda m_k, p_k: (inv_i @ rot_z(p_k).T @ m_k)[:2])(moment, psi)
    return periodic_integrals(ang, dt)


def swing_reaction(phase, freq, u, end_slope, k_leg, n: int = HORIZON, duration: float = 0.5):
    """Moments (N, 3), heading frame, that the legs' motion relative to the trunk puts on it over
    the horizon: each leg's foot moves at -u_i while in stance and along the swing path
    (:func:`gait.swing_path` with its steady-state step u_i T_stance and ``end_slope`` (4, 2))
    while in swing; a foot acceleration a (relative to the trunk) takes -``k_leg`` x (a_y, -a_x, 0)
    out of the trunk's angular momentum (``k_leg``, kg m: one leg's angular momentum about the
    centre of mass per m/s of foot speed; their yaw moments are left out).  phase (4,), u (4, 2)."""
    dt = 1.0 / (freq * n)
    t = jnp.arange(n + 1, dtype=jnp.float32) * dt  # step boundaries
    ph = jnp.mod(phase[None, :] + t[:, None] * freq, 1.0)  # (N+1, 4)
    s = jnp.clip((ph - duration) / (1.0 - duration), 0.0, 1.0)[..., None]
    swing = (ph >= duration)[..., None]
    step = u * (duration / freq)  # (4, 2) lift-off to touchdown
    ds_dt = freq / (1.0 - duration)
    # d/dt of gait.swing_path from -step / 2 to step / 2 (the tests check it against its autodiff)
    v_swing = (step * 6.0 * s * (1.0 - s) + end_slope * (1.0 - 6.0 * s + 6.0 * s * s)) * ds_dt
    v_rel = jnp.where(swing, v_swing, -u[None])  # (N+1, 4, 2)
    a = jnp.sum(jnp.diff(v_rel, axis=0), axis=1) / dt  # (N, 2), summed over the legs
    return -k_leg * jnp.stack([a[:, 1], -a[:, 0], jnp.zeros_like(a[:, 0])], axis=1)


def build_problem(inp: MPCInput, weights: MPCWeights, mass: float, inertia, mu, n: int = HORIZON,
                  duration: float = 0.5, rock=0.0, moments=None) -> MPCProblem:
    """The condensed QP for ``inp``; its roll/pitch reference is ``rock`` x :func:`rocking_reference`
    (0 = a level trunk); ``moments`` (N, 3), heading frame, are known moments on the trunk at each
    step besides the feet's (:func:`swing_reaction`; None = none)."""
    dt = 1.0 / (inp.freq * n)
    k = jnp.arange(n, dtype=jnp.float32)
    t_mid = (k + 0.5) * dt  # step midpoints (contact schedule, foot positions)
    t_end = (k + 1.0) * dt  # state times k = 1..n
    # contact schedule: the current flags for step 0, the gait clock after that
    ph_k = jnp.mod(inp.phase[None, :] + (k[:, None] + 0.5) / n, 1.0)
    schedule = ph_k < duration
    contact = schedule.at[0].set(inp.stance)  # (N, 4)
    # foot positions relative to the predicted trunk position
    t_lo = (duration - inp.phase) / inp.freq  # lift-off time of a foot in stance now
    t_td = (1.0 - inp.phase) / inp.freq  # next touchdown time
    p_td = jax.vmap(lambda t: arc_displacement(inp.v_cmd, inp.wz_cmd, t))(t_td)  # (4, 2)
    td_xy = p_td + jax.vmap(lambda t, x: rot_z(inp.wz_cmd * t)[:2, :2] @ x)(t_td, inp.touchdown)
    td = jnp.concatenate([td_xy, jnp.full((4, 1), -(inp.h_des - go1.FOOT_RADIUS))], axis=1)
    keep = inp.stance[None, :] & (t_mid[:, None] < t_lo[None, :])  # (N, 4) still on its current spot
    foot_k = jnp.where(keep[..., None], inp.feet[None], td[None])  # (N, 4, 3)
    p_c = jax.vmap(lambda t: arc_displacement(inp.v_cmd, inp.wz_cmd, t))(t_mid)  # (N, 2)
    r = foot_k - jnp.concatenate([p_c, jnp.zeros((n, 1))], axis=1)[:, None, :]
    # per-step map lam -> accelerations: (N, 6, 16)
    E = edge_matrix(jnp.asarray(mu, jnp.float32))
    inv_i = jnp.linalg.inv(jnp.asarray(inertia, jnp.float32))
    psi = inp.wz_cmd * t_mid

    def step_map(r_j, c_j, psi_j):
        rot = inv_i @ rot_z(psi_j).T  # heading-frame moment -> body-yaw-frame angular acceleration
        cols = [jnp.concatenate([E / mass, rot @ skew(r_j[i]) @ E]) * c_j[i] for i in range(4)]
        return jnp.concatenate(cols, axis=1)

    me = jax.vmap(step_map)(r, contact.astype(jnp.float32), psi)
    # per-axis condensed cost: axes x, y, z, roll, pitch, yaw
    w = weights
    wp = jnp.asarray([w.w_xy, w.w_xy, w.w_z, w.w_rp, w.w_rp, w.w_yaw], jnp.float32)
    wv = jnp.asarray([w.w_vxy, w.w_vxy, w.w_vz, w.w_wxy, w.w_wxy, w.w_wz], jnp.float32)
    g1, g2 = integrator_blocks(n)
    g1, g2 = jnp.asarray(g1), jnp.asarray(g2)
    hw = 2.0 * (wv[:, None, None] * dt**2 * (g1.T @ g1)[None] + wp[:, None, None] * dt**4 * (g2.T @ g2)[None])
    grav = jnp.array([0.0, 0.0, -9.81, 0.0, 0.0, 0.0])
    p0 = jnp.array([0.0, 0.0, 0.0, inp.rp[0], inp.rp[1], 0.0])
    v0 = jnp.concatenate([inp.vel, inp.omega])
    v_free = v0[None, :] + grav[None, :] * t_end[:, None]  # (N, 6)
    p_free = p0[None, :] + v0[None, :] * t_end[:, None] + 0.5 * grav[None, :] * t_end[:, None] ** 2
    if moments is not None:
        a_known = jax.vmap(lambda m_k, p_k: inv_i @ rot_z(p_k).T @ m_k)(moments, psi)  # (N, 3)
        a_known = jnp.concatenate([jnp.zeros((n, 3)), a_known], axis=1)
        v_free = v_free + dt * (g1 @ a_known)
        p_free = p_free + dt**2 * (g2 @ a_known)
    pc_end = jax.vmap(lambda t: arc_displacement(inp.v_cmd, inp.wz_cmd, t))(t_end)
    vc_end = jax.vmap(lambda t: rot_z(inp.wz_cmd * t)[:2, :2] @ inp.v_cmd)(t_end)
    zeros = jnp.zeros((n,))
    w_rk, th_rk = rocking_reference(r, schedule, mass, inv_i, psi, dt)
    p_ref = jnp.stack([inp.offset[0] + pc_end[:, 0], inp.offset[1] + pc_end[:, 1],
                       jnp.full((n,), inp.h_des - inp.height), rock * th_rk[:, 0], rock * th_rk[:, 1],
                       inp.offset[2] + inp.wz_cmd * t_end], axis=1)
    v_ref = jnp.stack([vc_end[:, 0], vc_end[:, 1], zeros, rock * w_rk[:, 0], rock * w_rk[:, 1],
                       jnp.full((n,), inp.wz_cmd)], axis=1)
    g = 2.0 * (wv[None, :] * dt * (g1.T @ (v_free - v_ref)) + wp[None, :] * dt**2 * (g2.T @ (p_free - p_ref)))
    return MPCProblem(me=me, hw=hw, g=g, alpha=jnp.asarray(w.alpha, jnp.float32), edges=E, dt=dt,
                      p_err=p_free - p_ref, v_err=v_free - v_ref)


def predicted_errors(prob: MPCProblem, lam):
    """Tracking errors (positions/angles, velocities), each (N, 6), of the plan ``lam`` under the model."""
    g1, g2 = integrator_blocks(prob.g.shape[0])
    w = jnp.einsum("jac,jc->ja", prob.me, lam)
    return prob.p_err + prob.dt**2 * (jnp.asarray(g2) @ w), prob.v_err + prob.dt * (jnp.asarray(g1) @ w)


class MPCSolution(NamedTuple):
    lam: jax.Array  # (N, 16) pyramid coordinates of every step's forces
    forces: jax.Array  # (2, 4, 3) ground-reaction forces of the first two steps, heading frame
    kkt: jax.Array  # () natural residual of the QP


def forces_of(prob: MPCProblem, lam):
    """(N, 16) pyramid coordinates -> (N, 4, 3) forces, heading frame."""
    return jnp.einsum("ij,nfj->nfi", prob.edges, lam.reshape(lam.shape[0], 4, 4))


def solve(prob: MPCProblem, lam0=None, iters: int = 40, f_max: float = 250.0) -> MPCSolution:
    """Solve the condensed QP (``iters`` FISTA steps from the warm start ``lam0``); every pyramid
    edge coordinate is capped at ``f_max`` N (a foot pushing along one edge has f_z <= f_max)."""
    n = prob.g.shape[0]
    d, rows = diag_and_rows(prob)
    flat = lambda a: a.reshape(-1)  # noqa: E731
    res = solve_box_qp(lambda x: flat(matvec(prob, x.reshape(n, 16))), flat(linear_term(prob)), 0.0, f_max,
                       flat(d), flat(rows), x0=None if lam0 is None else flat(lam0), iters=iters)
    lam = res.x.reshape(n, 16)
    return MPCSolution(lam=lam, forces=forces_of(prob, lam)[:2], kkt=res.kkt)


def dense_hessian(prob: MPCProblem):
    """The explicit (16N, 16N) Hessian and linear term (for tests and reference solvers)."""
    n = prob.g.shape[0]
    eye = jnp.eye(16 * n, dtype=jnp.float32)
    H = jax.vmap(lambda e: matvec(prob, e.reshape(n, 16)).reshape(-1))(eye)
    return H, linear_term(prob).reshape(-1)
