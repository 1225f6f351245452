"""The quadruped System: Go1-class robot in MJX + behaviour-conditioned gait controller.

One adaptation interval = ``segment_steps`` control steps at 50 Hz (default 150 = 3 s, the
supp's dT), each of ``decimation`` physics steps of ``dt`` (default 4 x 5 ms), as one
``lax.scan``; the logs and history rows are at 50 Hz, the gait controller runs every
``policy_decimation`` physics steps (default 1, i.e. 200 Hz); every function is pure, so jit/vmap over robots, gains, tasks and keys.

theta = [payload kg, motor strength, friction mu, restitution]; gains = behaviour b (7,);
task = velocity command (vx, vy, wz) (3,), constant within a task.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from occam_jax.system import Box, Context, ParamSpace, Segment, System, kept_repr, named

from . import gait, go1

PARAM_NAMES = go1.QuadrupedParams._fields
# paper Table 9; restitution full-box high 0.5 as in the authors' code (the table's 5.0 is a typo)
PARAM_SPACE = ParamSpace(
    names=PARAM_NAMES,
    train=Box(low=(-0.8, 0.9, 0.25, 0.1), high=(2.5, 1.0, 1.75, 0.3)),
    full=Box(low=(-1.0, 0.8, 0.2, 0.05), high=(4.0, 1.1, 2.0, 0.5)),
)
NOMINAL_PARAMS = (0.0, 1.0, 1.0, 0.2)
METRIC_NAMES = ("vx_error", "vy_error", "wz_error", "torque", "survived")
HISTORY_NAMES = ("vel_x", "vel_y", "vel_z", "ang_vel_x", "ang_vel_y", "ang_vel_z") + tuple(
    f"tau_{leg}_{j}" for leg in go1.LEG_NAMES for j in ("hip", "thigh", "calf")
)
TEST_COMMANDS = ((0.2, 0.2, 0.0), (0.5, 0.0, 0.0), (0.75, 0.0, 0.3), (1.0, 0.0, 0.0), (2.0, 0.0, 0.0),
                 (0.2, 0.0, 1.0), (0.0, 0.5, 0.0), (1.0, 0.0, 2.0))


def fixed_test_tasks() -> jax.Array:
    """The 8 velocity commands of the paper's quadruped test sets, (8, 3)."""
    return jnp.asarray(TEST_COMMANDS, jnp.float32)


class QuadrupedState(NamedTuple):
    """Segment-to-segment state: MJX generalised coordinates (qpos (19,), qvel (18,), the solver
    warm start (18,)), the controller state, sticky crash flag, time (s)."""

    qpos: jax.Array
    qvel: jax.Array
    qacc_warmstart: jax.Array
    ctrl: gait.CtrlState
    crashed: jax.Array
    t: jax.Array


class StepLog(NamedTuple):
    """Per-control-step log (N, ...): row (18,) history features, metric (4,) per-step metric
    terms, height (), crashed () bool."""

    row: jax.Array
    metric: jax.Array
    height: jax.Array
    crashed: jax.Array


def _finite_tree(tree):
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def _stand_pose(height: float, width: float):
    """Joint angles with all feet on the ground under the hips (stance width ``width``)."""
    side, hip = go1.SIDE, go1.HIP_POS
    foot = np.stack([hip[:, 0], side * width / 2.0, np.full(4, -(height - go1.FOOT_RADIUS))], axis=1)
    with jax.ensure_compile_time_eval():  # constants: evaluate eagerly even inside a jit trace
        q = jax.vmap(gait.leg_ik)(jnp.asarray(foot - hip, jnp.float32), jnp.asarray(side, jnp.float32))
        return np.asarray(q).reshape(12), foot[:, :2].astype(np.float32)


@dataclasses.dataclass(frozen=True)
class QuadrupedSystem(System):
    """Go1-class quadruped tracking a constant velocity command with a behaviour-conditioned gait."""

    name: str = "quadruped"
    params: ParamSpace = PARAM_SPACE
    gain_names: tuple[str, ...] = gait.GAIN_NAMES
    gains: Box = Box(low=gait.GAIN_LOW, high=gait.GAIN_HIGH)
    nominal_gains: tuple[float, ...] = gait.NOMINAL_GAINS
    metric_names: tuple[str, ...] = METRIC_NAMES
    invert_metrics: tuple[bool, ...] = (True, True, True, True, False)
    cost_weights: tuple[float, ...] = (0.3, 0.3, 0.3, 0.1, 0.0)
    survival_metric: int | None = 4
    history_length: int = 20
    history_names: tuple[str, ...] = HISTORY_NAMES
    task_dim: int = 3
    ood_joint_side: bool = False
    # --- configuration (hashable scalars) ---
    dt: float = 0.005  # physics step (s)
    decimation: int = 4  # physics steps per control (logging) step (50 Hz)
    policy_decimation: int = 1  # physics steps per gait-controller call (1 = 200 Hz; 4 = the old 50 Hz)
    tuning: gait.Tuning = gait.Tuning()  # the gait controller's fixed inner-loop constants
    stance_controller: str = "mpc"  # "mpc": model-predictive stance forces (planned every control step); "wls": one-step balance
    mpc_horizon: int = 10  # MPC steps per gait cycle
    mpc_iters: int = 40  # QP iterations per plan (warm-started)
    segment_steps: int = 150  # control steps per adaptation interval (3 s)
    initial_segment_steps: int = 150  # the initial (warm-up) segment
    # Newton iterations of MuJoCo's contact solve: one leaves it unconverged at low friction (pyramidal
    # cone), where the feet then slide and the robot falls (NOTES.md); 4 matched 8, and 3 matches 4 on
    # the fixed crash sets and the walking table at ~0.8x the wall time
    solver_iterations: int = 3
    # line-search iterations per Newton iteration: 2 gives the crash outcomes of 5 on the fixed sets at
    # ~0.8x the wall time; 1 changes them (NOTES.md, "Cost")
    ls_iterations: int = 2
    crash_height: float = 0.12  # m, trunk height below which the robot has fallen
    crash_tilt: float = 1.0  # rad, trunk tilt (angle of its z axis from vertical) beyond which it fell
    sample_low: tuple[float, ...] = gait.SAMPLE_LOW  # sub-box of the gain box random behaviours come from
    sample_high: tuple[float, ...] = gait.SAMPLE_HIGH
    task_low: tuple[float, float, float] = (-1.0, -0.6, -1.5)
    task_high: tuple[float, float, float] = (2.0, 0.6, 1.5)
    # None: the hand-built gait controller.  Otherwise a controller with gait.controller's interface,
    # controller(b, command, obs, cstate, ctrl_dt=) -> (q_des (12,), cstate), called every
    # policy_decimation physics steps, whose initial cstate is controller.init_state() (e.g.
    # ppo.LearnedController); tuning, stance_controller and mpc_* then do not apply.  Left out of the
    # repr and the dataset spec while None, so the default system's fingerprints stay as they were.
    controller: Any = dataclasses.field(default=None, metadata={"added_later": True})

    def __post_init__(self):
        if self.decimation < 1 or self.segment_steps < self.history_length:
            raise ValueError("decimation must be >= 1 and segment_steps >= history_length")
        if self.policy_decimation < 1 or self.decimation % self.policy_decimation:
            raise ValueError("policy_decimation must divide decimation")
        if self.stance_controller not in gait.STANCE_CONTROLLERS:
            raise ValueError(f"stance_controller must be one of {gait.STANCE_CONTROLLERS}")
        if not self.gains.contains([self.sample_low, self.sample_high], atol=1e-6).all():
            raise ValueError("the behaviour sampling box must lie inside the gain box")

    def __repr__(self) -> str:
        return kept_repr(self)

    @property
    def ctrl_dt(self) -> float:
        return self.dt * self.decimation

    def _mj(self):
        return (self.dt, self.solver_iterations, self.ls_iterations)

    # ------------------------------------------------------------------ tasks, gains, state
    @property
    def nominal_params(self) -> np.ndarray:
        return np.asarray(NOMINAL_PARAMS, np.float32)

    def test_tasks(self) -> jax.Array:
        """Every test vehicle runs each of the 8 test commands."""
        return fixed_test_tasks()

    def sample_task(self, key) -> jax.Array:
        """A training velocity command (vx, vy, wz) ~ U(task_low, task_high)."""
        lo, hi = jnp.asarray(self.task_low, jnp.float32), jnp.asarray(self.task_high, jnp.float32)
        return jax.random.uniform(key, (3,), minval=lo, maxval=hi)

    # the gait each behaviour runs, for the reports (a class attribute, not a field: no effect on specs)
    gain_class_kind, gain_class_names = "gait", gait.GAIT_NAMES

    def gain_class(self, gains) -> np.ndarray:
        """Index into ``gain_class_names`` of the gait that each behaviour (..., 7) runs (the nearest
        discrete gait to its (phase, offset, bound), as the controller snaps it): (...,) int."""
        return np.asarray(gait.gait_index(np.asarray(gains, np.float32)[..., 2:5]))

    def sample_gains(self, key) -> jax.Array:
        """Random behaviour: continuous dims uniform in ``[sample_low, sample_high]`` (a sub-box of
        the gain box, narrowed where the hand-built controller cannot walk), the gait triple one
        of the five discrete gaits (pronk, trot, bound, pace, gallop), uniformly."""
        k_u, k_g = jax.random.split(key)
        g = Box(low=self.sample_low, high=self.sample_high).sample(k_u)
        triple = jnp.asarray(gait.GAITS)[jax.random.randint(k_g, (), 0, len(gait.GAITS))]
        return g.at[2:5].set(triple)

    def init_state(self, params, task, key) -> QuadrupedState:
        """Standing at rest, all feet on the ground, trunk at the nominal height, clock 0."""
        del params, task, key
        h = gait.BASE_HEIGHT + self.nominal_gains[0]
        q, feet = _stand_pose(h, self.nominal_gains[6])
        qpos = jnp.concatenate([jnp.array([0.0, 0.0, h, 1.0, 0.0, 0.0, 0.0], jnp.float32), jnp.asarray(q)])
        return QuadrupedState(
            qpos=qpos,
            qvel=jnp.zeros((18,), jnp.float32),
            qacc_warmstart=jnp.zeros((18,), jnp.float32),
            ctrl=(gait.init_ctrl_state(jnp.asarray(feet), self.mpc_horizon) if self.controller is None
                  else self.controller.init_state()),
            crashed=jnp.zeros((), bool),
            t=jnp.zeros((), jnp.float32),
        )

    def initial_context(self, params, task, state) -> Context:
        del params, state
        return Context(history=jnp.zeros((self.history_length, self.history_dim), jnp.float32),
                       task=jnp.asarray(task, jnp.float32))

    # ------------------------------------------------------------------ rollout
    def rollout(self, params, gains, task, state: QuadrupedState, key, n_steps: int, tuning=None):
        """Simulate ``n_steps`` control steps; returns (final QuadrupedState, StepLog).

        Each log row is measured at the end of its control step.  After a crash the physical
        state is frozen (time still runs) and the logged velocities and torques are zero (the
        original's convention), so metrics and history stay finite; the torque metric of those
        steps is charged the worst case (every joint at its torque limit), so a fallen robot
        never looks like an effortless one to the model.  ``tuning`` overrides the
        controller's inner-loop constants ``self.tuning`` (it may be traced, e.g. for sweeps).
        With a learned ``self.controller`` the hand-built controller's settings (``tuning``,
        ``stance_controller``, ``mpc_*``) do not apply, and passing a ``tuning`` is a ValueError.
        """
        del key  # deterministic
        if tuning is not None and self.controller is not None:
            raise ValueError("tuning sets the hand-built gait controller's constants; this system runs a learned "
                             "controller, which has none")
        params = jnp.asarray(params, jnp.float32)
        lo, hi = self.gains.arrays()
        gains = jnp.clip(jnp.asarray(gains, jnp.float32), lo, hi)
        cmd = jnp.asarray(task, jnp.float32)
        model = go1.robot_model(params, *self._mj())
        strength = named(go1.QuadrupedParams, params).motor_strength
        d0 = go1.mjx_data(*self._mj()).replace(qpos=state.qpos, qvel=state.qvel, qacc_warmstart=state.qacc_warmstart)
        cos_tilt = float(np.cos(self.crash_tilt))
        worst_tau = float(np.linalg.norm(go1.TORQUE_LIMIT))

        pol = self.policy_decimation
        tuning = self.tuning if tuning is None else tuning

        def physics(d, cs):
            # the controller runs every `pol` physics steps (every step by default: its stance and
            # attitude feedback sees the state at 200 Hz); the PD servo runs every physics step
            def sub(carry, _):
                d, tau_sum, q_des = carry
                tau = gait.pd_torque(q_des, d.qpos[7:], d.qvel[6:], strength)
                d = mjx.step(model, d.replace(ctrl=tau))
                return (d, tau_sum + tau, q_des), jnp.linalg.norm(tau)

            def policy(carry, _):
                d, cs, tau_sum = carry
                obs = gait.Obs(height=d.qpos[2], quat=d.qpos[3:7], lin_vel=d.qvel[:3], ang_vel=d.qvel[3:6],
                            q=d.qpos[7:], qd=d.qvel[6:])
                if self.controller is None:
                    q_des, cs = gait.controller(gains, cmd, obs, cs, ctrl_dt=self.dt * pol, tuning=tuning,
                                             stance_ctrl=self.stance_controller, plan=False)
                else:
                    q_des, cs = self.controller(gains, cmd, obs, cs, ctrl_dt=self.dt * pol)
                (d, tau_sum, _), tau_norm = jax.lax.scan(sub, (d, tau_sum, q_des), None, length=pol)
                return (d, cs, tau_sum), tau_norm

            # plan once per control step, then apply it at every call
            if self.controller is None and self.stance_controller == "mpc":
                obs = gait.Obs(height=d.qpos[2], quat=d.qpos[3:7], lin_vel=d.qvel[:3], ang_vel=d.qvel[3:6],
                            q=d.qpos[7:], qd=d.qvel[6:])
                cs = gait.mpc_plan(gains, cmd, obs, cs, ctrl_dt=self.dt * pol, tuning=tuning, iters=self.mpc_iters)
            (d, cs, tau_sum), tau_norm = jax.lax.scan(policy, (d, cs, jnp.zeros(12, jnp.float32)), None,
                                                      length=self.decimation // pol)
            return d, cs, tau_sum / self.decimation, jnp.mean(tau_norm)

        def step(carry, _):
            d, cs, crashed, t = carry
            d_new, cs_new, tau_mean, tau_norm = physics(d, cs)

            R = gait.quat_to_rot(d_new.qpos[3:7] / jnp.linalg.norm(d_new.qpos[3:7]))
            v_body = R.T @ d_new.qvel[:3]
            w_body = d_new.qvel[3:6]
            yaw = jnp.arctan2(R[1, 0], R[0, 0])
            cy, sy = jnp.cos(yaw), jnp.sin(yaw)
            v = d_new.qvel[:3]
            v_head = jnp.array([cy * v[0] + sy * v[1], -sy * v[0] + cy * v[1]])
            wz = (R @ w_body)[2]
            bad = (
                ~_finite_tree((d_new.qpos, d_new.qvel, tau_mean))
                | (d_new.qpos[2] < self.crash_height)
                | (R[2, 2] < cos_tilt)
            )
            crashed_new = crashed | bad
            ok = ~crashed_new
            row = jnp.where(ok, jnp.concatenate([v_body, w_body, tau_mean]), 0.0)
            meas = jnp.where(ok, jnp.concatenate([v_head, wz[None]]), 0.0)
            metric = jnp.concatenate([(meas - cmd) ** 2, jnp.where(ok, tau_norm, worst_tau)[None]])
            metric = jnp.nan_to_num(metric, nan=0.0, posinf=1e3, neginf=1e3)
            row = jnp.nan_to_num(row, nan=0.0, posinf=0.0, neginf=0.0)
            keep = lambda new, old: jax.tree.map(lambda a, o: jnp.where(crashed_new, o, a), new, old)  # noqa: E731
            d_keep = d.replace(qpos=jnp.where(crashed_new, d.qpos, d_new.qpos),
                               qvel=jnp.where(crashed_new, d.qvel, d_new.qvel),
                               qacc_warmstart=jnp.where(crashed_new, d.qacc_warmstart, d_new.qacc_warmstart))
            cs_keep = keep(cs_new, cs)
            height = jnp.where(ok, d_new.qpos[2], d.qpos[2])
            carry = (d_keep, cs_keep, crashed_new, t + self.ctrl_dt)
            return carry, StepLog(row=row, metric=metric, height=height, crashed=crashed_new)

        (d, cs, crashed, t), log = jax.lax.scan(step, (d0, state.ctrl, state.crashed, state.t), None, length=n_steps)
        new_state = QuadrupedState(qpos=d.qpos, qvel=d.qvel, qacc_warmstart=d.qacc_warmstart, ctrl=cs,
                                   crashed=crashed, t=t)
        return new_state, log

    def run_steps(self, params, gains, task, state, key, n_steps: int) -> Segment:
        """Like :meth:`run_segment` for an explicit (static) number of control steps (>= H)."""
        state, log = self.rollout(params, gains, task, state, key, n_steps)
        return self.make_segment(jnp.mean(log.metric, axis=0),
                                 Context(history=log.row[-self.history_length:], task=jnp.asarray(task, jnp.float32)),
                                 state, state.crashed)

    def run_segment(self, params, gains, task, state, key) -> Segment:
        """One dT (segment_steps control steps, 3 s by default) with behaviour ``gains``; raw
        metrics [mean (vx - cx)^2, mean (vy - cy)^2, mean (wz - cz)^2, mean ||tau||_2, survived
        (1.0, or 0.0 once crashed)]."""
        return self.run_steps(params, gains, task, state, key, self.segment_steps)

    def run_initial(self, params, gains, task, state, key) -> Segment:
        """The initial segment (``initial_segment_steps``), started from rest."""
        return self.run_steps(params, gains, task, state, key, self.initial_segment_steps)


def make_system(segment_s: float = 3.0, initial_s: float | None = None, dt: float = 0.005, decimation: int = 4,
                **options) -> QuadrupedSystem:
    """Build the quadruped System.

    segment_s: dT in seconds (3.0 = supp; 4.0 = the authors' ood_params_3 test set);
    initial_s: initial segment length (default = segment_s); dt: physics step; decimation:
    physics steps per control step (control period dt * decimation, 20 ms by default).
    Other options: any QuadrupedSystem field (crash_height, crash_tilt, task_low, task_high,
    solver_iterations, ls_iterations, ...).
    """
    ctrl_dt = dt * decimation
    steps = int(round(segment_s / ctrl_dt))
    init_steps = steps if initial_s is None else int(round(initial_s / ctrl_dt))
    for k in ("task_low", "task_high", "sample_low", "sample_high"):
        if k in options:
            options[k] = tuple(float(x) for x in options[k])
    return QuadrupedSystem(dt=dt, decimation=decimation, segment_steps=steps, initial_segment_steps=init_steps,
                           **options)
