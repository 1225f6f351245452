"""The quadrotor System: Crazyflie plant (MJX or analytic RK4) + nominal-model SE(3)/L1 control.

One adaptation interval = ``segment_steps`` control steps at 100 Hz (default 400 = 4 s), run as
one ``lax.scan``; every function is pure, so jit/vmap over robots, gains, tasks and keys.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from occam_jax.system import Box, Context, ParamSpace, Segment, System, named

from ..geometry import euler_rpy, quat_to_rot
from . import controller as ctrl
from . import params as quad_params
from . import rigid_body
from . import trajectory

METRIC_NAMES = ("position_error", "yaw_error", "pitch_roll", "thrust", "survived")
HISTORY_NAMES = ("pos_err_x", "pos_err_y", "pos_err_z", "vel_x", "vel_y", "vel_z", "yaw", "yaw_rate", "cmd_thrust")


class QuadState(NamedTuple):
    """Segment-to-segment state (identical for both backends and controllers).

    body: rigid body (pos (3,), quat (4,) wxyz, vel (3,), omega (3,));  rotor_speeds (4,) rad/s;
    l1: L1 predictor/estimate (v_hat (3,), d_hat (3,)), zeros and unused for the SE(3) variant;
    t: () trajectory time s (continues across segments);  crashed: () bool, sticky.
    """

    body: rigid_body.Body
    rotor_speeds: jax.Array
    l1: ctrl.L1State
    t: jax.Array
    crashed: jax.Array


class StepLog(NamedTuple):
    """Per-control-step log of a rollout, each (N, ...): pos (3,), ref_pos (3,), row (9,) history
    features, metric (4,) per-step metric terms, crashed () bool."""

    pos: jax.Array
    ref_pos: jax.Array
    row: jax.Array
    metric: jax.Array
    crashed: jax.Array


_sample_task = jax.jit(trajectory.sample_task, static_argnums=1)


def _finite_tree(tree):
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


@dataclasses.dataclass(frozen=True)
class QuadrotorSystem(System):
    """Crazyflie tracking 3-D ellipses; theta = [m, Ixx, Iyy, Izz, k_eta]; 8 SE(3) gains."""

    name: str = "quadrotor"
    params: ParamSpace = quad_params.PARAM_SPACE
    gain_names: tuple[str, ...] = ctrl.GAIN_NAMES
    gains: Box = Box(low=ctrl.GAIN_LOW, high=ctrl.GAIN_HIGH)
    nominal_gains: tuple[float, ...] = ctrl.NOMINAL_GAINS
    metric_names: tuple[str, ...] = METRIC_NAMES
    invert_metrics: tuple[bool, ...] = (True, True, True, True, False)
    cost_weights: tuple[float, ...] = (0.5, 0.1, 0.3, 0.1, 0.0)
    survival_metric: int | None = 4
    history_length: int = 25
    history_names: tuple[str, ...] = HISTORY_NAMES
    task_dim: int = 0
    ood_joint_side: bool = False
    # --- configuration (all hashable scalars) ---
    controller: str = "se3"  # "se3" | "l1"
    backend: str = "mjx"  # "mjx" | "analytic"
    dt: float = 0.01  # physics step (s), RK4; must divide ctrl_dt (0.005 is ~2x slower, slightly closer to rotorpy)
    ctrl_dt: float = 0.01  # control period (s), 100 Hz
    segment_steps: int = 400  # control steps per adaptation interval (4 s)
    initial_segment_steps: int = 200  # the dataset's initial segment (2 s)
    motor_noise_std: float = 0.0  # rad/s added to rotor speeds each control step (original: 100)
    aero: bool = False  # rotorpy-style parasitic + rotor drag
    crash_pos_error: float = 5.0  # m
    crash_speed: float = 100.0  # m/s and rad/s
    task_max_freq: float = 0.7  # training ellipses: freq ~ U[0, task_max_freq)^3 Hz
    l1_a: float = -1.0  # Hurwitz predictor pole (1/s)
    l1_alpha: float = 0.8  # low-pass filter coefficient per control step
    l1_max_force: float = 2.0 * quad_params.NOMINAL[0] * quad_params.GRAVITY  # projection bound on |d_hat| (N)

    def __post_init__(self):
        if self.controller not in ("se3", "l1"):
            raise ValueError(f"controller must be 'se3' or 'l1', got {self.controller!r}")
        if self.backend not in ("mjx", "analytic"):
            raise ValueError(f"backend must be 'mjx' or 'analytic', got {self.backend!r}")
        n = self.ctrl_dt / self.dt
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ValueError(f"dt={self.dt} must divide ctrl_dt={self.ctrl_dt}")

    @property
    def n_substeps(self) -> int:
        return int(round(self.ctrl_dt / self.dt))

    # ------------------------------------------------------------------ tasks and state
    @property
    def nominal_params(self) -> np.ndarray:
        return np.asarray(quad_params.NOMINAL, np.float32)

    def test_tasks(self) -> trajectory.EllipseTask:
        """Every test vehicle flies each of the fixed test ellipses."""
        return trajectory.fixed_test_tasks()

    def test_set_names(self) -> tuple[str, ...]:
        return ("ood", "in_distribution", "hummingbird")

    def test_params(self, name: str, key, n: int):
        """``ood``: ``n - 1`` vehicles outside the training box plus the Hummingbird; ``in_distribution``:
        the nominal Crazyflie plus ``n - 1`` vehicles at nominal + U[0, 0.05) of the normalised training
        box, keeping only those that pass the hover rule; ``hummingbird``: that vehicle alone."""
        if name == "ood":
            return np.concatenate([super().test_params("ood", key, n - 1), np.asarray([quad_params.HUMMINGBIRD], np.float32)])
        if name == "in_distribution":
            lo, hi = (np.asarray(b) for b in self.params.train.arrays())
            u = (np.asarray(quad_params.NOMINAL) - lo) / (hi - lo) + 0.05 * np.asarray(jax.random.uniform(key, (n - 1, 5)))
            near = lo + np.clip(u, 0.0, 1.0) * (hi - lo)
            near = near[np.asarray(quad_params.can_hover(near))]
            return np.concatenate([np.asarray([quad_params.NOMINAL]), near]).astype(np.float32)
        if name == "hummingbird":
            return np.asarray([quad_params.HUMMINGBIRD], np.float32)
        return super().test_params(name, key, n)

    def baseline_variants(self) -> dict:
        """L1-adaptive: the nominal gains on the controller with the L1 force estimator."""
        return {} if self.controller == "l1" else {"L1-adaptive": dataclasses.replace(self, controller="l1")}

    def sample_task(self, key) -> trajectory.EllipseTask:
        """Training ellipse (the original's distribution; with max_freq 0.7 most draws need more
        acceleration than a Crazyflie has, see NOTES.md)."""
        return _sample_task(key, self.task_max_freq)

    def init_state(self, params, task, key) -> QuadState:
        """At the origin, level, at rest, rotors at the NOMINAL hover speed (1788.5 rad/s, as the
        original), trajectory clock at t = 0 (the reference starts at centre + [rx, 0, 0])."""
        del params, task, key
        w = quad_params.hover_speed(quad_params.NOMINAL[0], quad_params.NOMINAL[4])
        z3 = jnp.zeros(3, jnp.float32)
        body = rigid_body.Body(pos=z3, quat=jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32), vel=z3, omega=z3)
        return QuadState(
            body=body,
            rotor_speeds=jnp.full((4,), w, jnp.float32),
            l1=ctrl.l1_init(z3),
            t=jnp.zeros((), jnp.float32),
            crashed=jnp.zeros((), bool),
        )

    # ------------------------------------------------------------------ physics
    def _physics(self, params):
        """Return ``advance(body, w, w_cmd) -> (body, w)`` over one control period."""
        h = self.dt
        p = named(quad_params.QuadrotorParams, params)
        mass, inertia, k_eta = p.mass, p.inertia, p.k_eta
        if self.backend == "mjx":
            from . import model as mjx_model

            mj = mjx_model.robot_model(params, self.dt)

            def sub(body, w, w_cmd):
                w1, mw2 = rigid_body.motor_substep(w, w_cmd, h)
                thrusts, yaw = rigid_body.rotor_wrench(mw2, k_eta)
                if self.aero:
                    fa, ma = rigid_body.aero_wrench(body, jnp.sqrt(mw2))
                    body = mjx_model.mjx_step(mj, body, thrusts, yaw, fa, ma, dt=self.dt)
                else:
                    body = mjx_model.mjx_step(mj, body, thrusts, yaw, dt=self.dt)
                return body, w1

        else:

            def sub(body, w, w_cmd):
                w1, mw2 = rigid_body.motor_substep(w, w_cmd, h)
                thrusts, yaw = rigid_body.rotor_wrench(mw2, k_eta)
                fr, mr = rigid_body.thrust_wrench(thrusts, yaw)
                if self.aero:
                    ws = jnp.sqrt(mw2)

                    def wrench(b):
                        fa, ma = rigid_body.aero_wrench(b, ws)
                        return fr + fa, mr + ma

                else:
                    wrench = lambda b: (fr, mr)
                return rigid_body.analytic_step(body, wrench, mass, inertia, h), w1

        def advance(body, w, w_cmd):
            if self.n_substeps == 1:
                return sub(body, w, w_cmd)
            return jax.lax.fori_loop(0, self.n_substeps, lambda i, c: sub(c[0], c[1], w_cmd), (body, w))

        return advance

    # ------------------------------------------------------------------ rollout
    def rollout(self, params, gains, task, state: QuadState, key, n_steps: int):
        """Simulate ``n_steps`` control steps; returns (final QuadState, StepLog).

        Each log row is taken at the start of a control step (state and the command computed
        from it).  After a crash the body state is frozen (time still runs), so every value
        stays finite, and each later step's metric terms are the worst case (position error =
        crash_pos_error, yaw error pi, tilt pi/2, the nominal maximum thrust): a crash never
        looks like a calm short flight to the model.
        """
        params = jnp.asarray(params, jnp.float32)
        gains = jnp.asarray(gains, jnp.float32)
        advance = self._physics(params)
        ts = self.ctrl_dt
        use_l1 = self.controller == "l1"
        keys = jax.random.split(key, n_steps)
        worst = jnp.asarray([self.crash_pos_error, jnp.pi, jnp.pi / 2, 4 * quad_params.NOMINAL[4] * quad_params.ROTOR_SPEED_MAX**2],
                            jnp.float32)

        def step(s: QuadState, k):
            b = s.body
            ref = trajectory.reference(task, s.t)
            R = quat_to_rot(b.quat)
            l1 = ctrl.l1_adapt(s.l1, b.vel, ts, self.l1_a, self.l1_alpha, self.l1_max_force) if use_l1 else s.l1
            cmd = ctrl.se3_control(gains, ref, b.pos, b.vel, R, b.omega, l1.d_hat if use_l1 else None)
            w_cmd = jnp.clip(cmd.rotor_speeds, quad_params.ROTOR_SPEED_MIN, quad_params.ROTOR_SPEED_MAX)
            nb, w = advance(b, s.rotor_speeds, w_cmd)
            if self.motor_noise_std > 0:
                w = w + self.motor_noise_std * jax.random.normal(k, w.shape, w.dtype)
            w = jnp.clip(w, quad_params.ROTOR_SPEED_MIN, quad_params.ROTOR_SPEED_MAX)
            if use_l1:
                # predictor input: the thrust the CLIPPED command produces in the nominal model,
                # so rotor saturation is not mistaken for a disturbance (anti-windup)
                u1_sat = quad_params.NOMINAL[4] * jnp.sum(w_cmd**2)
                l1 = ctrl.l1_predict(l1, b.vel, R, u1_sat, ts, self.l1_a)

            # log (pre-step state and its command)
            err = b.pos - ref.pos
            roll, pitch, yaw = euler_rpy(R)
            yaw_err = jnp.abs(jnp.arctan2(jnp.sin(yaw - ref.yaw), jnp.cos(yaw - ref.yaw)))
            metric = jnp.stack([jnp.linalg.norm(err), yaw_err, jnp.hypot(roll, pitch), jnp.abs(cmd.thrust)])
            row = jnp.concatenate([err, b.vel, jnp.stack([yaw, b.omega[2], cmd.thrust])])

            # crash detection; freeze on crash
            bad = (
                ~_finite_tree((nb, w, l1))
                | (jnp.linalg.norm(nb.vel) > self.crash_speed)
                | (jnp.linalg.norm(nb.omega) > self.crash_speed)
                | (metric[0] > self.crash_pos_error)
                | ~jnp.all(jnp.isfinite(metric))
                | ~jnp.all(jnp.isfinite(row))
            )
            crashed = s.crashed | bad
            keep = jax.tree.map(lambda a, o: jnp.where(crashed, o, a), (nb, w, l1), (b, s.rotor_speeds, s.l1))
            new = QuadState(body=keep[0], rotor_speeds=keep[1], l1=keep[2], t=s.t + ts, crashed=crashed)
            metric = jnp.where(s.crashed, worst, jnp.nan_to_num(metric, nan=1e3, posinf=1e3, neginf=1e3))
            row = jnp.nan_to_num(row, nan=0.0, posinf=1e3, neginf=-1e3)
            return new, StepLog(pos=b.pos, ref_pos=ref.pos, row=row, metric=metric, crashed=crashed)

        return jax.lax.scan(step, state, keys)

    def open_loop(self, params, state: QuadState, rotor_cmd):
        """Plant only: apply rotor-speed commands ``rotor_cmd`` (N, 4) rad/s, one per control
        step, from ``state`` (no controller, no crash logic).  Returns (final QuadState, log)
        with log = (pos (N, 3), vel (N, 3), rotor_speeds (N, 4)) taken at the END of each step."""
        params = jnp.asarray(params, jnp.float32)
        advance = self._physics(params)

        def step(s: QuadState, w_cmd):
            w_cmd = jnp.clip(w_cmd, quad_params.ROTOR_SPEED_MIN, quad_params.ROTOR_SPEED_MAX)
            b, w = advance(s.body, s.rotor_speeds, w_cmd)
            s = s._replace(body=b, rotor_speeds=w, t=s.t + self.ctrl_dt)
            return s, (b.pos, b.vel, w)

        return jax.lax.scan(step, state, jnp.asarray(rotor_cmd, jnp.float32))

    def run_steps(self, params, gains, task, state, key, n_steps: int) -> Segment:
        """Like :meth:`run_segment` for an explicit (static) number of control steps (>= H)."""
        state, log = self.rollout(params, gains, task, state, key, n_steps)
        return self.make_segment(jnp.mean(log.metric, axis=0),
                                 Context(history=log.row[-self.history_length :], task=jnp.zeros((0,), jnp.float32)),
                                 state, state.crashed)

    def run_segment(self, params, gains, task, state, key) -> Segment:
        """One dT = segment_steps * ctrl_dt (4 s) interval; metrics raw
        [mean ||pos err|| m, mean |yaw err| rad, mean ||(roll, pitch)|| rad, mean |u1| N,
        survived (1.0, or 0.0 once crashed)]."""
        return self.run_steps(params, gains, task, state, key, self.segment_steps)

    def run_initial(self, params, gains, task, state, key) -> Segment:
        """The dataset's initial segment (``initial_segment_steps``, 2 s)."""
        return self.run_steps(params, gains, task, state, key, self.initial_segment_steps)


def make_system(controller: str = "se3", backend: str = "mjx", dt: float = 0.01, **options) -> QuadrotorSystem:
    """Build the quadrotor System.

    controller: "se3" (nominal-model geometric controller) or "l1" (plus L1 force estimator);
    backend: "mjx" (MuJoCo MJX, default) or "analytic" (hand-written RK4 rigid body, ~40x faster
    on CPU, validated against MJX in the tests); dt: physics step, must divide 0.01.
    Other options: any QuadrotorSystem configuration field (segment_steps, motor_noise_std,
    aero, crash_pos_error, l1_a, l1_alpha, ...).
    """
    return QuadrotorSystem(controller=controller, backend=backend, dt=dt, **options)
