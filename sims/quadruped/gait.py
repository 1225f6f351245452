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
3. Stance feet: ground-reaction forces, turned into joint torques tau = -J^T f that enter the
   targets as q_des = q + qd dt / 2 + tau / Kp (the PD then produces them).  The forces come from
   the stance controller chosen by ``stance_ctrl``: "mpc" (default), the convex model-predictive
   controller of :mod:`mpc` (planned once per control step by :func:`mpc_plan`), or "wls", the
   one-step balance controller :func:`wls_forces` (a desired wrench distributed over the stance
   feet by weighted least squares).
4. Analytic leg inverse kinematics (hip abduction, thigh, knee-back calf) to the swing targets.

The controller knows only the nominal robot (no payload, nominal strength); payload therefore
lowers the body and raises torque, and low friction makes the stance feet slip.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occam_jax.system import kept_repr

from ..geometry import euler_rpy, quat_to_rot  # noqa: F401  (quat_to_rot re-exported)
from . import go1, mpc

GAIN_NAMES = ("body_height", "step_freq", "gait_phase", "gait_offset", "gait_bound", "swing_height", "stance_width")
GAIN_LOW = (-0.15, 2.0, 0.0, 0.0, 0.0, 0.07, 0.15)
GAIN_HIGH = (0.15, 4.0, 0.5, 0.5, 0.5, 0.35, 0.45)
NOMINAL_GAINS = (0.0, 3.0, 0.5, 0.0, 0.0, 0.08, 0.275)
# where random behaviours for dataset generation are drawn (a sub-box of the gain box, the gaits
# unchanged): crouching below the nominal height, steps slower than 2.5 Hz, swing heights above
# 0.17 m and stances narrower than 0.25 m each make the stance controller fall in 2-3x as many
# 3 s segments as the rest of their range (NOTES.md, "Sampling box")
SAMPLE_LOW = (0.0, 2.5, 0.0, 0.0, 0.0, 0.07, 0.25)
SAMPLE_HIGH = (0.15, 4.0, 0.5, 0.5, 0.5, 0.17, 0.45)
GAITS = np.array(
    [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.5], [0.25, 0.0, 0.0]], np.float32
)  # pronk, trot, bound, pace, gallop
GAIT_NAMES = ("pronk", "trot", "bound", "pace", "gallop")

BASE_HEIGHT = 0.30  # trunk CoM height at body_height = 0 (walk-these-ways base_height_target)
DURATION = 0.5  # stance fraction
KP, KD = 20.0, 0.5
MAX_REACH = go1.THIGH_LEN + go1.CALF_LEN - 0.01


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


def gait_index(triple):
    """Index into ``GAITS`` of the nearest discrete gait to a continuous triple (..., 3): (...,) int."""
    d = jnp.sum((jnp.asarray(triple)[..., None, :] - jnp.asarray(GAITS)) ** 2, axis=-1)
    return jnp.argmin(d, axis=-1)


def snap_gait(triple):
    """Nearest discrete gait (phase, offset, bound) to a continuous triple (..., 3)."""
    return jnp.asarray(GAITS)[gait_index(triple)]


def foot_phases(clock, gait):
    phase, offset, bound = gait[0], gait[1], gait[2]
    return jnp.mod(jnp.stack([clock + offset, clock + phase + offset + bound, clock + phase, clock + bound]), 1.0)


# --------------------------------------------------------------------------- kinematics
def leg_fk(q3, side):
    """Foot centre relative to the hip joint, trunk frame; q3 = (hip, thigh, calf)."""
    q0, q1, q2 = q3[0], q3[1], q3[2]
    xp = -go1.THIGH_LEN * jnp.sin(q1) - go1.CALF_LEN * jnp.sin(q1 + q2)
    zp = -go1.THIGH_LEN * jnp.cos(q1) - go1.CALF_LEN * jnp.cos(q1 + q2)
    yp = side * go1.HIP_OFFSET
    c, s = jnp.cos(q0), jnp.sin(q0)
    return jnp.stack([xp, c * yp - s * zp, s * yp + c * zp])


def leg_ik(p, side):
    """Joint angles (hip, thigh, calf) putting the foot centre at ``p`` (hip-joint frame);
    out-of-reach targets are pulled back onto the workspace boundary."""
    l1, a, b = go1.HIP_OFFSET, go1.THIGH_LEN, go1.CALF_LEN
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


def swing_path(lift_xy, td_xy, s, end_slope):
    """Swing foot xy target at swing progress ``s`` in [0, 1]: the cubic Hermite from ``lift_xy`` to
    ``td_xy`` whose derivative d/ds is ``end_slope`` at both ends (all (..., 2), ``s`` (..., 1));
    a smoothstep for ``end_slope`` 0."""
    return lift_xy + (td_xy - lift_xy) * smoothstep(s) + end_slope * (s * (1.0 - s) * (1.0 - 2.0 * s))


# --------------------------------------------------------------------------- controller
class Tuning(NamedTuple):
    """Fixed inner-loop constants (not tuned by OCCAM)."""

    k_raibert: float = 0.08  # s, foothold shift per m/s of velocity error (forward)
    k_raibert_y: float = 0.175  # s, the same, lateral (capture point sqrt(h / g) at h = 0.3 m)
    td_depth: float = 0.005  # m, the swing ends this far below the ground so the foot lands
    predict: float = 0.5  # stance spring centred this many control periods ahead
    # s/m: the swing foot's xy target leaves and lands moving at this x |u| u relative to the trunk
    # (u: the hip's commanded velocity, per axis); 0 = at rest relative to the trunk.  1 makes trot
    # reach 2 m/s but raises the random-behaviour crash rate (sims/quadruped/NOTES.md, "Swing path")
    swing_end_speed: float = 0.0
    # s/m, added to swing_end_speed while the gait is trot: makes trot reach 2 m/s and leaves the other
    # gaits as they are (NOTES.md, "Swing path"; 0 = the smoothstep, which trots at 1.48 m/s there)
    trot_swing_end_speed: float = 1.25
    mu_assumed: float = 0.5  # friction cone the controller keeps its stance forces in
    # one-step balance controller (stance_ctrl="wls")
    kp_z: float = 80.0  # 1/s^2 height PD (acceleration units)
    kd_z: float = 10.0  # 1/s
    kp_att: float = 200.0  # roll/pitch PD, Nm/rad
    kd_att: float = 20.0  # Nm s/rad
    kp_v: float = 3.0  # 1/s horizontal velocity P (acceleration units)
    kp_wz: float = 1.0  # Nm s/rad yaw-rate P
    ki_v: float = 4.0  # 1/s^2 horizontal velocity I
    ki_wz: float = 2.0  # Nm/rad yaw-rate I
    int_max: float = 0.5  # clip of each integral (m/s s or rad)
    w_fxy: float = 1.0  # wrench-allocation weights: horizontal force (vertical force 10, yaw moment 1)
    w_m: float = 10.0  # roll/pitch moment
    # model-predictive stance controller (stance_ctrl="mpc"): weights of its condensed cost (mpc.MPCWeights)
    m_rp: float = mpc.MPCWeights._field_defaults["w_rp"]
    m_yaw: float = mpc.MPCWeights._field_defaults["w_yaw"]
    m_xy: float = mpc.MPCWeights._field_defaults["w_xy"]
    m_z: float = mpc.MPCWeights._field_defaults["w_z"]
    m_wxy: float = mpc.MPCWeights._field_defaults["w_wxy"]
    m_wz: float = mpc.MPCWeights._field_defaults["w_wz"]
    m_vxy: float = mpc.MPCWeights._field_defaults["w_vxy"]
    m_vz: float = mpc.MPCWeights._field_defaults["w_vz"]
    m_alpha: float = mpc.MPCWeights._field_defaults["alpha"]
    m_rock: float = 0.75  # MPC roll/pitch reference: this fraction of mpc.rocking_reference (0 = level)
    m_inertia: float = 1.0  # scale of the model's composite inertia (mpc.srb_inertia)
    swing_level: float = 0.5  # fraction of the trunk tilt the MPC controller's swing heights correct
    mpc_accel: float = 3.0  # m/s^2, rate limit of the linear velocity command (MPC)
    mpc_yaw_accel: float = 6.0  # rad/s^2, rate limit of the yaw-rate command (MPC)
    mpc_int_max: float = 1.0  # int_max of the MPC controller (its tracking-error offset, m or rad)
    # kg m per leg, the legs' reaction to their own motion in the MPC's model (mpc.swing_reaction;
    # MuJoCo's value for a lateral foot motion is 0.079); 0 = none, and the lateral pronk falls
    # (NOTES.md, "Swing-leg reaction")
    m_swing: float = 0.15

    # fields added after datasets were made with this controller, whose defaults give those rollouts bit
    # for bit: left out of the repr and the dataset spec while at their defaults (occam_jax.system.kept_fields)
    _later_fields = ("swing_end_speed",)

    def __repr__(self) -> str:
        return kept_repr(self)

    def mpc_weights(self) -> mpc.MPCWeights:
        return mpc.MPCWeights(self.m_rp, self.m_yaw, self.m_xy, self.m_z, self.m_wxy, self.m_wz, self.m_vxy,
                              self.m_vz, self.m_alpha)


def swing_end_slope(b, u, freq, tn: Tuning):
    """(4, 2) end slope d/ds of the swing path (:func:`swing_path`): the end speed of ``tn`` x |u| u
    times the swing time (u (4, 2): the hips' commanded velocities)."""
    end_speed = tn.swing_end_speed + tn.trot_swing_end_speed * (gait_index(b[2:5]) == GAIT_NAMES.index("trot"))
    return end_speed * jnp.abs(u) * u * ((1.0 - DURATION) / freq)


def init_ctrl_state(foot_pos=None, horizon: int = mpc.HORIZON) -> CtrlState:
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
    Rz = mpc.rot_z(yaw)
    R_rp = Rz.T @ R
    side = jnp.asarray(go1.SIDE, jnp.float32)
    hip = jnp.asarray(go1.HIP_POS, jnp.float32)
    feet = (jax.vmap(leg_fk)(obs.q.reshape(4, 3), side) + hip) @ R_rp.T  # level heading frame
    command = ramped_command(command, cstate, ctrl_dt, tn)
    v_cmd, wz_cmd = command[:2], command[2]
    nom_xy = jnp.stack([hip[:, 0], side * width / 2.0], axis=1)
    u = v_cmd[None, :] + wz_cmd * jnp.stack([-nom_xy[:, 1], nom_xy[:, 0]], axis=1)
    inp = mpc.MPCInput(rp=jnp.stack([roll, pitch]), omega=Rz.T @ (R @ obs.ang_vel), vel=Rz.T @ obs.lin_vel,
                     height=obs.height, feet=feet, stance=stance, phase=ph, freq=freq,
                     touchdown=nom_xy + 0.5 * u * (DURATION / freq), v_cmd=v_cmd, wz_cmd=wz_cmd,
                     h_des=BASE_HEIGHT + b[0], offset=cstate.v_int)
    n = cstate.lam.shape[0]
    moments = mpc.swing_reaction(ph, freq, u, swing_end_slope(b, u, freq, tn), tn.m_swing, n=n, duration=DURATION)
    prob = mpc.build_problem(inp, tn.mpc_weights(), go1.TOTAL_MASS, tn.m_inertia * mpc.srb_inertia(), tn.mu_assumed,
                           n=n, duration=DURATION, rock=tn.m_rock, moments=moments)
    sol = mpc.solve(prob, lam0=cstate.lam, iters=iters)
    f_plan = jnp.einsum("ij,skj->ski", Rz, sol.forces)  # heading -> world
    return cstate._replace(f_plan=f_plan, c_plan=stance, lam=sol.lam)


def wls_forces(gait, h_des, obs: Obs, R, Rz, p_level, stance, v_err, wz_err, v_int, tn: Tuning):
    """Ground-reaction forces (4, 3), world frame, of the one-step balance controller: the desired
    wrench (height PD with the nominal weight as feed-forward, scaled by 1 / (fraction of the cycle
    with a foot down) for gaits with flight phases; roll/pitch PD; horizontal velocity PI; yaw-rate
    PI) distributed over all three force components of the stance feet by weighted least squares
    (so horizontal forces help with the moments a diagonal pair cannot make with vertical forces),
    then kept in the assumed friction cone."""
    m_nom = go1.TOTAL_MASS
    st = stance.astype(jnp.float32)
    roll, pitch, _ = euler_rpy(R)
    grid = jnp.arange(40, dtype=jnp.float32) / 40.0
    covered = jnp.mean(jnp.any(jax.vmap(lambda c: foot_phases(c, gait))(grid) < DURATION, axis=1))
    g_ff = 9.81 / jnp.maximum(covered, 0.25)
    fz = m_nom * (g_ff + tn.kp_z * (h_des - obs.height) - tn.kd_z * obs.lin_vel[2])
    fz = jnp.clip(fz, 0.0, 3.0 * m_nom * 9.81) * (jnp.sum(st) > 0)
    mx = -tn.kp_att * roll - tn.kd_att * obs.ang_vel[0]
    my = -tn.kp_att * pitch - tn.kd_att * obs.ang_vel[1]
    a_xy = tn.kp_v * (-v_err) + tn.ki_v * v_int[:2]  # heading frame
    mz = tn.kp_wz * wz_err + tn.ki_wz * v_int[2]
    wrench = jnp.concatenate([m_nom * a_xy, jnp.stack([fz, mx, my, mz])])  # heading-level frame
    A6 = jnp.concatenate([jnp.tile(jnp.eye(3), (1, 4)), jnp.concatenate(list(jax.vmap(mpc.skew)(p_level)), axis=1)])
    A6 = A6 * jnp.repeat(st, 3)[None, :]  # (6, 12)
    Qw = jnp.array([tn.w_fxy, tn.w_fxy, 10.0, tn.w_m, tn.w_m, 1.0])
    H = A6.T @ (Qw[:, None] * A6) + 1e-3 * jnp.eye(12)
    f6 = jnp.linalg.solve(H, A6.T @ (Qw * wrench)).reshape(4, 3) * st[:, None]
    fz_i = jnp.clip(f6[:, 2], 0.0, 2.0 * m_nom * 9.81)
    fh = f6[:, :2] @ Rz[:2, :2].T  # heading -> world
    fh = fh * jnp.minimum(1.0, tn.mu_assumed * fz_i[:, None] / jnp.maximum(jnp.linalg.norm(fh, axis=1, keepdims=True), 1e-6))
    return jnp.concatenate([fh, fz_i[:, None]], axis=1)


def controller(behaviour, command, obs: Obs, cstate: CtrlState, ctrl_dt: float = 0.02, tuning: Tuning = Tuning(),
               stance_ctrl: str = "mpc", plan: bool = True, mpc_iters: int = 40):
    """One controller step of length ``ctrl_dt`` (the system calls it every physics step, 5 ms).
    behaviour (7,) raw (the gait triple is snapped to the nearest gait); command (3,) = (vx, vy, wz)
    in the heading frame.  Returns (q_des (12,), new CtrlState).

    stance_ctrl (static): "mpc" = model-predictive ground-reaction forces (:mod:`mpc`), "wls" =
    the one-step weighted-least-squares balance controller (:func:`wls_forces`).  plan (static,
    MPC only): solve a new MPC problem at this call (``mpc_iters`` QP iterations); otherwise the
    stored plan's forces are mapped through the current leg Jacobians (the system plans once per
    20 ms control step)."""
    if stance_ctrl not in STANCE_CONTROLLERS:
        raise ValueError(f"stance_ctrl must be one of {STANCE_CONTROLLERS}, got {stance_ctrl!r}")
    use_mpc = stance_ctrl == "mpc"
    tn = tuning
    if use_mpc:
        if plan:
            cstate = mpc_plan(behaviour, command, obs, cstate, ctrl_dt, tuning, mpc_iters)
        command = ramped_command(command, cstate, ctrl_dt, tn)  # the MPC follows a rate-limited command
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
    _, _, yaw = euler_rpy(R)
    Rz = mpc.rot_z(yaw)
    R_rp = Rz.T @ R  # level heading frame L (centred on the trunk origin) <- trunk frame
    v_head = (Rz.T @ obs.lin_vel)[:2]
    v_cmd, wz_cmd = command[:2], command[2]
    wz = (R @ obs.ang_vel)[2]

    side = jnp.asarray(go1.SIDE, jnp.float32)
    hip = jnp.asarray(go1.HIP_POS, jnp.float32)  # (4, 3)
    q_meas = obs.q.reshape(4, 3)
    p_meas = jax.vmap(leg_fk)(q_meas, side) + hip  # feet relative to the trunk origin, trunk frame

    # ---- swing legs: position targets in L (liftoff point -> Raibert foothold), then IK ----
    p_level = p_meas @ R_rp.T  # each row R_rp p
    lifted = cstate.stance & ~stance  # stance -> swing this step: remember where the foot left
    lift_xy = jnp.where(lifted[:, None], p_level[:, :2], cstate.lift_xy)
    nom_xy = jnp.stack([hip[:, 0], side * width / 2.0], axis=1)  # (4, 2)
    u = v_cmd[None, :] + wz_cmd * jnp.stack([-nom_xy[:, 1], nom_xy[:, 0]], axis=1)  # hip velocity (4, 2)
    v_err = v_head - v_cmd
    td_xy = nom_xy + 0.5 * u * t_stance + jnp.stack([tn.k_raibert * v_err[0], tn.k_raibert_y * v_err[1]])[None, :]
    end_slope = swing_end_slope(b, u, freq, tn)
    swing_xy = swing_path(lift_xy, td_xy, s_sw[:, None], end_slope)
    ground = -(obs.height - go1.FOOT_RADIUS)  # foot-centre height of the flat ground in L
    swing_z = ground - tn.td_depth * s_sw + swing_h * jnp.sin(jnp.pi * s_sw)
    swing_p = jnp.concatenate([swing_xy, swing_z[:, None]], axis=1)
    # back to the trunk frame: the xy targets stay as planned (rotating the swing legs against the
    # roll couples the heavy legs' reaction torques back into it); the MPC controller corrects the
    # heights for a fraction of the trunk tilt (a pitched trunk otherwise makes the front feet land
    # early in bound)
    if use_mpc:
        swing_p = swing_p.at[:, 2].add(tn.swing_level * ((swing_p @ R_rp)[:, 2] - swing_p[:, 2]))
    q_swing = jax.vmap(leg_ik)(swing_p - hip, side)  # (4, 3)

    # ---- stance legs: ground-reaction forces -> joint torques ----
    e3 = jnp.concatenate([v_cmd - v_head, (wz_cmd - wz)[None]])
    int_max = tn.mpc_int_max if use_mpc else tn.int_max
    v_int = jnp.clip(cstate.v_int + ctrl_dt * e3, -int_max, int_max)
    st = stance.astype(jnp.float32)
    if use_mpc:
        # a foot that touched down after the plan was made gets the plan's second-step force
        f_world = jnp.where(cstate.c_plan[:, None], cstate.f_plan[0], cstate.f_plan[1]) * st[:, None]
    else:
        f_world = wls_forces(gait, h_des, obs, R, Rz, p_level, stance, v_err, wz_cmd - wz, v_int, tn)
    f_trunk = f_world @ R  # each row R^T f
    J = jax.vmap(_leg_jac)(q_meas, side)  # (4, 3, 3)
    tau = -jnp.einsum("lij,li->lj", J, f_trunk)  # (4, 3)
    lim = jnp.asarray(go1.TORQUE_LIMIT).reshape(4, 3)
    tau = jnp.clip(tau, -lim, lim)
    # the PD servo then produces tau over the control period: its spring is centred on the
    # configuration predicted ``predict`` periods ahead
    q_stance = q_meas + obs.qd.reshape(4, 3) * (tn.predict * ctrl_dt) + tau / KP

    q_des = jnp.where(stance[:, None], q_stance, q_swing)
    return q_des.reshape(12), cstate._replace(clock=clock, stance=stance, lift_xy=lift_xy, v_int=v_int,
                                              cmd=command if use_mpc else cstate.cmd)


def pd_torque(q_des, q, qd, motor_strength):
    """Joint torques of the PD servo: motor_strength * clip(Kp (q_des - q) - Kd qd, +-limit)."""
    lim = jnp.asarray(go1.TORQUE_LIMIT)
    return motor_strength * jnp.clip(KP * (q_des - q) - KD * qd, -lim, lim)
