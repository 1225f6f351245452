"""Behaviour-conditioned gait controller C(b, command, observation) -> joint position targets.

It plays the role of the walk-these-ways policy: same command semantics (velocity command
(vx, vy, wz) plus behaviour b = [body_height, step_freq, gait phase, offset, bound, swing_height,
stance_width]) and the same output (12 joint targets for a Kp 20 / Kd 0.5 joint PD).  Unlike the
50 Hz policy it is called at every 5 ms physics step by default (``QuadrupedSystem.policy_decimation``
= 1): at 50 Hz its body feedback through the soft servo was only marginally stable.  A learned
policy can replace :func:`controller` one for one (same inputs, same output).

Structure (all in the trunk frame, legs FR, FL, RR, RL):

1. Gait clock g <- (g + dt freq) mod 1; foot phases FR = g + offset, FL = g + phase + offset +
   bound, RR = g + phase, RL = g + bound (walk-these-ways); phase < 0.5 (duration) = stance.
2. Foot targets around the nominal foothold (hip x, +-stance_width / 2, -(height - foot radius)).
   Each leg's hip moves with u_i = v_cmd + wz_cmd x r_i.  Swing feet move along a smooth-step
   from the lift-off point to the Raibert foothold u_i T_stance / 2 + k (v - v_cmd) (k = 0.08 s
   forward, the capture-point sqrt(h / g) = 0.175 s lateral), lifted by swing_height sin(pi s).
3. Body feedback through the stance feet: a desired wrench (height PD with the weight of the
   *nominal* robot as feed-forward, scaled by 1 / (fraction of the cycle with a foot down) for
   gaits with flight phases; roll/pitch PD; horizontal velocity PI; yaw-rate PI) is distributed
   over all three force components of the stance feet by weighted least squares (6-D allocation,
   so horizontal forces help with the moments a diagonal pair cannot make with vertical forces),
   kept in a friction cone, and turned into joint torques tau = -J^T f, which enter the targets
   as q_des = q + qd dt / 2 + tau / Kp (the PD then produces them).
4. Analytic leg inverse kinematics (hip abduction, thigh, knee-back calf) to the swing targets.

The controller knows only the nominal robot (no payload, nominal strength); payload therefore
lowers the body and raises torque, and low friction makes the stance feet slip.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import euler_rpy, quat_to_rot  # noqa: F401  (quat_to_rot re-exported)
from . import go1 as G
from . import mpc as M

GAIN_NAMES = ("body_height", "step_freq", "gait_phase", "gait_offset", "gait_bound", "swing_height", "stance_width")
GAIN_LOW = (-0.15, 2.0, 0.0, 0.0, 0.0, 0.07, 0.15)
GAIN_HIGH = (0.15, 4.0, 0.5, 0.5, 0.5, 0.35, 0.45)
NOMINAL_GAINS = (0.0, 3.0, 0.5, 0.0, 0.0, 0.08, 0.275)
# where random behaviours for dataset generation are drawn (a sub-box of the gain box): swing
# heights above ~0.2 m and crouching below -0.10 m make the hand-built controller fall (NOTES.md)
SAMPLE_LOW = (-0.10, 2.0, 0.0, 0.0, 0.0, 0.07, 0.15)
SAMPLE_HIGH = (0.15, 4.0, 0.5, 0.5, 0.5, 0.20, 0.45)
GAITS = np.array(
    [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.5], [0.25, 0.0, 0.0]], np.float32
)  # pronk, trot, bound, pace, gallop
GAIT_NAMES = ("pronk", "trot", "bound", "pace", "gallop")

BASE_HEIGHT = 0.30  # trunk CoM height at body_height = 0 (walk-these-ways base_height_target)
DURATION = 0.5  # stance fraction
KP, KD = 20.0, 0.5
MAX_REACH = G.THIGH_LEN + G.CALF_LEN - 0.01


class CtrlState(NamedTuple):
    clock: jax.Array  # () gait clock in [0, 1)
    stance: jax.Array  # (4,) bool, stance flags of the previous step
    lift_xy: jax.Array  # (4, 2) level-frame xy where each foot last lifted off
    v_int: jax.Array  # (3,) integral of the (vx, vy, wz) tracking error (heading frame)
    f_plan: jax.Array  # (2, 4, 3) MPC ground-reaction forces of its first two steps, world frame
    c_plan: jax.Array  # (4,) bool, feet in contact at the first MPC step
    lam: jax.Array  # (N, 16) last MPC solution (pyramid coordinates), the next solve's warm start
    cmd: jax.Array  # (3,) rate-limited velocity command the MPC controller follows


class Obs(NamedTuple):
    """What the controller sees (all obtainable on a real Go1 with a state estimator)."""

    height: jax.Array  # () trunk height above the ground, m
    quat: jax.Array  # (4,) trunk orientation, wxyz
    lin_vel: jax.Array  # (3,) trunk linear velocity, world frame
    ang_vel: jax.Array  # (3,) trunk angular velocity, trunk frame
    q: jax.Array  # (12,)
    qd: jax.Array  # (12,)


def snap_gait(triple):
    """Nearest discrete gait (phase, offset, bound) to a continuous triple (..., 3)."""
    g = jnp.asarray(GAITS)
    d = jnp.sum((triple[..., None, :] - g) ** 2, axis=-1)
    return g[jnp.argmin(d, axis=-1)]


def foot_phases(clock, gait):
    phase, offset, bound = gait[0], gait[1], gait[2]
    return jnp.mod(jnp.stack([clock + offset, clock + phase + offset + bound, clock + phase, clock + bound]), 1.0)


# --------------------------------------------------------------------------- kinematics
def leg_fk(q3, side):
    """Foot centre relative to the hip joint, trunk frame; q3 = (hip, thigh, calf)."""
    q0, q1, q2 = q3[0], q3[1], q3[2]
    xp = -G.THIGH_LEN * jnp.sin(q1) - G.CALF_LEN * jnp.sin(q1 + q2)
    zp = -G.THIGH_LEN * jnp.cos(q1) - G.CALF_LEN * jnp.cos(q1 + q2)
    yp = side * G.HIP_OFFSET
    c, s = jnp.cos(q0), jnp.sin(q0)
    return jnp.stack([xp, c * yp - s * zp, s * yp + c * zp])


def leg_ik(p, side):
    """Joint angles (hip, thigh, calf) putting the foot centre at ``p`` (hip-joint frame);
    out-of-reach targets are pulled back onto the workspace boundary."""
    l1, a, b = G.HIP_OFFSET, G.THIGH_LEN, G.CALF_LEN
    py, pz = p[1], p[2]
    r_yz = jnp.sqrt(jnp.maximum(py**2 + pz**2, (l1 + 1e-3) ** 2))
    zp = -jnp.sqrt(r_yz**2 - l1**2)
    q0 = jnp.arctan2(pz, py) - jnp.arctan2(zp, side * l1)
    q0 = jnp.mod(q0 + jnp.pi, 2 * jnp.pi) - jnp.pi
    xp = p[0]
    r = jnp.sqrt(xp**2 + zp**2)
    scale = jnp.clip(r, 0.08, MAX_REACH) / jnp.maximum(r, 1e-6)
    xp, zp, r = xp * scale, zp * scale, r * scale
    cos_k = jnp.clip((r**2 - a**2 - b**2) / (2 * a * b), -1.0, 1.0)
    q2 = -jnp.arccos(cos_k)
    alpha = jnp.arctan2(-xp, -zp)
    q1 = alpha - jnp.arctan2(b * jnp.sin(q2), a + b * jnp.cos(q2))
    return jnp.stack([q0, q1, q2])


_leg_jac = jax.jacfwd(leg_fk)


def smoothstep(s):
    return s * s * (3.0 - 2.0 * s)


# --------------------------------------------------------------------------- controller
class Tuning(NamedTuple):
    """Fixed inner-loop constants (not tuned by OCCAM)."""

    k_raibert: float = 0.08  # s, foothold shift per m/s of velocity error (forward)
    k_raibert_y: float = 0.175  # s, the same, lateral (capture point sqrt(h / g) at h = 0.3 m)
    kp_z: float = 80.0  # 1/s^2 height PD (acceleration units)
    kd_z: float = 10.0  # 1/s
    kp_att: float = 200.0  # roll/pitch PD, Nm/rad
    kd_att: float = 20.0  # Nm s/rad
    kp_v: float = 3.0  # 1/s horizontal velocity P (acceleration units)
    kp_wz: float = 1.0  # Nm s/rad yaw-rate P
    ki_v: float = 4.0  # 1/s^2 horizontal velocity I
    ki_wz: float = 2.0  # Nm/rad yaw-rate I
    int_max: float = 0.5  # clip of each integral (m/s s or rad)
    mu_assumed: float = 0.5  # friction cone the controller keeps its stance forces in
    td_depth: float = 0.005  # m, the swing ends this far below the ground so the foot lands
    damp_comp: float = 0.0  # fraction of the servo damping cancelled in stance
    predict: float = 0.5  # stance spring centred this many control periods ahead
    level_swing: float = 0.0  # 1: swing heights follow the level ground under a tilted trunk
    ff_flight: float = 1.0  # 1: weight feed-forward scaled up for the flight phases of the gait
    alloc6: float = 1.0  # 1: 6-D wrench allocation over all force components (0: vertical LS + P)
    w_fxy: float = 1.0  # its weights: horizontal force (vertical force 10, yaw moment 1)
    w_m: float = 10.0  # roll/pitch moment
    level_swing_xy: float = 0.0  # 1: also rotate the swing xy into the tilted trunk frame
    # model-predictive stance controller (stance="mpc"): weights of its condensed cost (mpc.MPCWeights)
    m_rp: float = M.MPCWeights._field_defaults["w_rp"]
    m_yaw: float = M.MPCWeights._field_defaults["w_yaw"]
    m_xy: float = M.MPCWeights._field_defaults["w_xy"]
    m_z: float = M.MPCWeights._field_defaults["w_z"]
    m_wxy: float = M.MPCWeights._field_defaults["w_wxy"]
    m_wz: float = M.MPCWeights._field_defaults["w_wz"]
    m_vxy: float = M.MPCWeights._field_defaults["w_vxy"]
    m_vz: float = M.MPCWeights._field_defaults["w_vz"]
    m_alpha: float = M.MPCWeights._field_defaults["alpha"]
    m_inertia: float = 1.0  # scale of the model's composite inertia (mpc.srb_inertia)
    mpc_level_swing: float = 0.5  # level_swing used with the MPC stance controller
    mpc_accel: float = 3.0  # m/s^2, rate limit of the linear velocity command (MPC)
    mpc_yaw_accel: float = 6.0  # rad/s^2, rate limit of the yaw-rate command (MPC)

    def mpc_weights(self) -> M.MPCWeights:
        return M.MPCWeights(self.m_rp, self.m_yaw, self.m_xy, self.m_z, self.m_wxy, self.m_wz, self.m_vxy,
                            self.m_vz, self.m_alpha)


def init_ctrl_state(foot_pos=None, horizon: int = M.HORIZON) -> CtrlState:
    """Controller state at rest: clock 0, all feet down (``foot_pos`` (4, 2) their trunk-frame xy),
    no MPC plan yet (``horizon`` = MPC steps per gait cycle)."""
    if foot_pos is None:
        foot_pos = jnp.zeros((4, 2), jnp.float32)
    return CtrlState(clock=jnp.zeros((), jnp.float32), stance=jnp.ones((4,), bool), lift_xy=jnp.asarray(foot_pos),
                     v_int=jnp.zeros((3,), jnp.float32), f_plan=jnp.zeros((2, 4, 3), jnp.float32),
                     c_plan=jnp.zeros((4,), bool), lam=jnp.zeros((horizon, 16), jnp.float32),
                     cmd=jnp.zeros((3,), jnp.float32))


STANCE_CONTROLLERS = ("mpc", "wls")


def ramped_command(command, cstate: CtrlState, ctrl_dt: float, tuning: Tuning):
    """The command moved toward ``command`` by at most (accel, accel, yaw_accel) x ctrl_dt."""
    lim = ctrl_dt * jnp.stack([tuning.mpc_accel, tuning.mpc_accel, tuning.mpc_yaw_accel])
    return cstate.cmd + jnp.clip(jnp.asarray(command, jnp.float32) - cstate.cmd, -lim, lim)


def mpc_plan(behaviour, command, obs: Obs, cstate: CtrlState, ctrl_dt: float = 0.02, tuning: Tuning = Tuning(),
             iters: int = 40) -> CtrlState:
    """Solve the model-predictive stance problem (:mod:`mpc`) for the controller step that follows
    (clock advanced by ``ctrl_dt``) and store its first two steps' forces (world frame), the
    contact flags they were planned for, and the solution (next warm start) in the state."""
    tn = tuning
    b = jnp.asarray(behaviour, jnp.float32)
    freq, width = b[1], b[6]
    gait = snap_gait(b[2:5])
    ph = foot_phases(jnp.mod(cstate.clock + ctrl_dt * freq, 1.0), gait)
    stance = ph < DURATION
    R = quat_to_rot(obs.quat)
    roll, pitch, yaw = euler_rpy(R)
    Rz = M.rot_z(yaw)
    R_rp = Rz.T @ R
    side = jnp.asarray(G.SIDE, jnp.float32)
    hip = jnp.asarray(G.HIP_POS, jnp.float32)
    feet = (jax.vmap(leg_fk)(obs.q.reshape(4, 3), side) + hip) @ R_rp.T  # level heading frame
    command = ramped_command(command, cstate, ctrl_dt, tn)
    v_cmd, wz_cmd = command[:2], command[2]
    nom_xy = jnp.stack([hip[:, 0], side * width / 2.0], axis=1)
    u = v_cmd[None, :] + wz_cmd * jnp.stack([-nom_xy[:, 1], nom_xy[:, 0]], axis=1)
    inp = M.MPCInput(rp=jnp.stack([roll, pitch]), omega=Rz.T @ (R @ obs.ang_vel), vel=Rz.T @ obs.lin_vel,
                     height=obs.height, feet=feet, stance=stance, phase=ph, freq=freq,
                     touchdown=nom_xy + 0.5 * u * (DURATION / freq), v_cmd=v_cmd, wz_cmd=wz_cmd,
                     h_des=BASE_HEIGHT + b[0], offset=cstate.v_int)
    prob = M.build_problem(inp, tn.mpc_weights(), G.TOTAL_MASS, tn.m_inertia * M.srb_inertia(), tn.mu_assumed,
                           n=cstate.lam.shape[0], duration=DURATION)
    sol = M.solve(prob, lam0=cstate.lam, iters=iters)
    f_plan = jnp.einsum("ij,skj->ski", Rz, sol.forces)  # heading -> world
    return cstate._replace(f_plan=f_plan, c_plan=stance, lam=sol.lam)


def controller(behaviour, command, obs: Obs, cstate: CtrlState, ctrl_dt: float = 0.02, tuning: Tuning = Tuning(),
               stance_ctrl: str = "mpc", plan: bool = True, mpc_iters: int = 40):
    """One controller step of length ``ctrl_dt`` (the system calls it every physics step, 5 ms).
    behaviour (7,) raw (the gait triple is snapped to the nearest gait); command (3,) = (vx, vy, wz)
    in the heading frame.  Returns (q_des (12,), new CtrlState).

    stance_ctrl (static): "mpc" = model-predictive ground-reaction forces (:mod:`mpc`), "wls" =
    the one-step weighted-least-squares balance controller.  plan (static, MPC only): solve a new
    MPC problem at this call (``mpc_iters`` QP iterations); otherwise the stored plan's forces are
    mapped through the current leg Jacobians (the system plans once per 20 ms control step)."""
    if stance_ctrl not in STANCE_CONTROLLERS:
        raise ValueError(f"stance_ctrl must be one of {STANCE_CONTROLLERS}, got {stance_ctrl!r}")
    if stance_ctrl == "mpc" and plan:
        cstate = mpc_plan(behaviour, command, obs, cstate, ctrl_dt, tuning, mpc_iters)
    tn = tuning
    if stance_ctrl == "mpc":  # rate-limited command, swing heights partly levelled
        command = ramped_command(command, cstate, ctrl_dt, tn)
        tn = tn._replace(level_swing=tn.mpc_level_swing)
    b = jnp.asarray(behaviour, jnp.float32)
    height_cmd, freq, swing_h, width = b[0], b[1], b[5], b[6]
    gait = snap_gait(b[2:5])
    h_des = BASE_HEIGHT + height_cmd

    clock = jnp.mod(cstate.clock + ctrl_dt * freq, 1.0)
    ph = foot_phases(clock, gait)  # (4,)
    stance = ph < DURATION
    s_sw = jnp.clip((ph - DURATION) / (1.0 - DURATION), 0.0, 1.0)  # swing progress
    t_stance = DURATION / freq

    R = quat_to_rot(obs.quat)
    roll, pitch, yaw = euler_rpy(R)
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    v_head = jnp.array([cy * obs.lin_vel[0] + sy * obs.lin_vel[1], -sy * obs.lin_vel[0] + cy * obs.lin_vel[1]])
    v_cmd, wz_cmd = command[:2], command[2]
    wz = (R @ obs.ang_vel)[2]

    side = jnp.asarray(G.SIDE, jnp.float32)
    hip = jnp.asarray(G.HIP_POS, jnp.float32)  # (4, 3)
    q_meas = obs.q.reshape(4, 3)
    p_meas = jax.vmap(leg_fk)(q_meas, side) + hip  # feet relative to the trunk origin, trunk frame

    # ---- swing legs: position targets (liftoff point -> Raibert foothold), then IK ----
    # targets live in the level heading frame L centred on the trunk origin; R_rp = Rz(yaw)^T R
    Rz = jnp.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    R_rp = Rz.T @ R
    p_level = p_meas @ R_rp.T  # each row R_rp p
    lifted = cstate.stance & ~stance  # stance -> swing this step: remember where the foot left
    lift_xy = jnp.where(lifted[:, None], p_level[:, :2], cstate.lift_xy)
    nom_xy = jnp.stack([hip[:, 0], side * width / 2.0], axis=1)  # (4, 2)
    u = v_cmd[None, :] + wz_cmd * jnp.stack([-nom_xy[:, 1], nom_xy[:, 0]], axis=1)  # hip velocity (4, 2)
    v_err = v_head - v_cmd
    td_xy = nom_xy + 0.5 * u * t_stance + jnp.stack([tn.k_raibert * v_err[0], tn.k_raibert_y * v_err[1]])[None, :]
    sw = smoothstep(s_sw)[:, None]
    swing_xy = lift_xy + (td_xy - lift_xy) * sw
    ground = -(obs.height - G.FOOT_RADIUS)  # foot-centre height of the flat ground in L
    swing_z = ground - tn.td_depth * s_sw + swing_h * jnp.sin(jnp.pi * s_sw)
    swing_p = jnp.concatenate([swing_xy, swing_z[:, None]], axis=1)
    # back to the trunk frame; only the height is corrected for the trunk tilt (rotating the swing
    # legs against the roll couples the heavy legs' reaction torques back into the roll)
    swing_tilted = swing_p @ R_rp
    swing_p = swing_p.at[:, 2].set(tn.level_swing * swing_tilted[:, 2] + (1.0 - tn.level_swing) * swing_p[:, 2])
    swing_p = swing_p.at[:, :2].set(tn.level_swing_xy * swing_tilted[:, :2] + (1.0 - tn.level_swing_xy) * swing_p[:, :2])
    q_swing = jax.vmap(leg_ik)(swing_p - hip, side)  # (4, 3)

    # ---- stance legs: virtual-model forces -> joint torques ----
    m_nom = G.TOTAL_MASS
    st = stance.astype(jnp.float32)
    n_st = jnp.maximum(jnp.sum(st), 1.0)
    vz = obs.lin_vel[2]
    # weight feed-forward: the stance feet must carry m g on average over the gait cycle, so gaits
    # with flight phases (pronk, gallop) push m g / (fraction of the cycle with a foot down)
    grid = jnp.arange(40, dtype=jnp.float32) / 40.0
    covered = jnp.mean(jnp.any(jax.vmap(lambda c: foot_phases(c, gait))(grid) < DURATION, axis=1))
    g_ff = 9.81 * (1.0 + tn.ff_flight * (1.0 / jnp.maximum(covered, 0.25) - 1.0))
    fz = m_nom * (g_ff + tn.kp_z * (h_des - obs.height) - tn.kd_z * vz)
    fz = jnp.clip(fz, 0.0, 3.0 * m_nom * 9.81) * (jnp.sum(st) > 0)
    w_body = obs.ang_vel
    mx = -tn.kp_att * roll - tn.kd_att * w_body[0]
    my = -tn.kp_att * pitch - tn.kd_att * w_body[1]
    # vertical-force distribution: [sum f = fz, sum y f = mx, -sum x f = my] over the stance feet
    A = jnp.stack([st, st * p_level[:, 1], -st * p_level[:, 0]])  # (3, 4)
    pinv = A.T @ jnp.linalg.inv(A @ A.T + 1e-4 * jnp.eye(3))  # (4, 3)
    f_lift = pinv @ jnp.array([fz, 0.0, 0.0])
    f_mom = pinv @ jnp.array([0.0, mx, my])
    # scale the moment part down so no stance foot has to pull (the weight support has priority)
    ratio = jnp.where((f_mom < -1e-6) & stance, f_lift / jnp.maximum(-f_mom, 1e-6), jnp.inf)
    alpha = jnp.clip(jnp.min(ratio), 0.0, 1.0)
    f_vert = jnp.clip(f_lift + alpha * f_mom, 0.0, 2.0 * m_nom * 9.81) * st
    e3 = jnp.concatenate([v_cmd - v_head, (wz_cmd - wz)[None]])
    v_int = jnp.clip(cstate.v_int + ctrl_dt * e3, -tn.int_max, tn.int_max)
    a_xy = tn.kp_v * (-v_err) + tn.ki_v * v_int[:2]  # heading frame
    f_xy = m_nom * jnp.array([cy * a_xy[0] - sy * a_xy[1], sy * a_xy[0] + cy * a_xy[1]])  # world
    mz = tn.kp_wz * (wz_cmd - wz) + tn.ki_wz * v_int[2]
    r2 = jnp.sum(st * (p_level[:, 0] ** 2 + p_level[:, 1] ** 2)) + 1e-3
    f_yaw = (mz / r2) * jnp.stack([-p_level[:, 1], p_level[:, 0]], axis=1) @ Rz[:2, :2].T  # heading -> world
    f_h = (f_xy[None, :] / n_st + f_yaw) * st[:, None]
    # keep the horizontal force inside the assumed friction cone
    f_h_norm = jnp.linalg.norm(f_h, axis=1, keepdims=True)
    f_h = f_h * jnp.minimum(1.0, tn.mu_assumed * f_vert[:, None] / jnp.maximum(f_h_norm, 1e-6))
    f_world = jnp.concatenate([f_h, f_vert[:, None]], axis=1)  # ground reaction per foot (4, 3)
    # alternative: full 6-D wrench allocation (weighted least squares over all 3 force components of
    # the stance feet), so that horizontal forces help with the roll/pitch moments a diagonal pair
    # cannot make with vertical forces alone (MIT-Cheetah-style balance controller)
    a_head = jnp.concatenate([a_xy, jnp.array([fz / m_nom])])
    wrench = jnp.concatenate([m_nom * a_head, jnp.array([mx, my, mz])])  # heading-level frame
    skew = jax.vmap(lambda r: jnp.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]]))(p_level)
    A6 = jnp.concatenate([jnp.tile(jnp.eye(3), (1, 4)), jnp.concatenate(list(skew), axis=1)], axis=0)  # (6, 12)
    A6 = A6 * jnp.repeat(st, 3)[None, :]
    Qw = jnp.array([tn.w_fxy, tn.w_fxy, 10.0, tn.w_m, tn.w_m, 1.0])
    H = A6.T @ (Qw[:, None] * A6) + 1e-3 * jnp.eye(12)
    f6 = jnp.linalg.solve(H, A6.T @ (Qw * wrench)).reshape(4, 3) * st[:, None]
    f6z = jnp.clip(f6[:, 2], 0.0, 2.0 * m_nom * 9.81)
    f6h = f6[:, :2] @ Rz[:2, :2].T  # heading -> world
    f6h = f6h * jnp.minimum(1.0, tn.mu_assumed * f6z[:, None] / jnp.maximum(jnp.linalg.norm(f6h, axis=1, keepdims=True), 1e-6))
    f6w = jnp.concatenate([f6h, f6z[:, None]], axis=1)
    f_world = tn.alloc6 * f6w + (1.0 - tn.alloc6) * f_world
    f_plan, c_plan, lam = cstate.f_plan, cstate.c_plan, cstate.lam
    if stance_ctrl == "mpc":
        # a foot that touched down after the plan was made gets the plan's second-step force
        f_world = jnp.where(c_plan[:, None], f_plan[0], f_plan[1]) * st[:, None]
    f_trunk = f_world @ R  # each row R^T f
    J = jax.vmap(_leg_jac)(q_meas, side)  # (4, 3, 3)
    tau = -jnp.einsum("lij,li->lj", J, f_trunk)  # (4, 3)
    lim = jnp.asarray(G.TORQUE_LIMIT).reshape(4, 3)
    tau = jnp.clip(tau, -lim, lim)
    # the PD servo then produces tau over the control period: its spring is centred on the
    # configuration predicted for mid-period and its damping is cancelled at the sample time
    q_stance = q_meas + obs.qd.reshape(4, 3) * (tn.predict * ctrl_dt) + (tau + tn.damp_comp * KD * obs.qd.reshape(4, 3)) / KP

    q_des = jnp.where(stance[:, None], q_stance, q_swing)
    return q_des.reshape(12), CtrlState(clock=clock, stance=stance, lift_xy=lift_xy, v_int=v_int, f_plan=f_plan,
                                        c_plan=c_plan, lam=lam, cmd=command if stance_ctrl == "mpc" else cstate.cmd)


def pd_torque(q_des, q, qd, motor_strength):
    """Joint torques of the PD servo: motor_strength * clip(Kp (q_des - q) - Kd qd, +-limit)."""
    lim = jnp.asarray(G.TORQUE_LIMIT)
    return motor_strength * jnp.clip(KP * (q_des - q) - KD * qd, -lim, lim)
