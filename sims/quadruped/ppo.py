"""A learned behaviour-conditioned locomotion policy (walk-these-ways style) for the quadruped,
trained with brax PPO on the MJX Go1 model of :mod:`go1`.

* :class:`QuadrupedEnv`: a brax environment.  One step = one policy call: 12 joint-position
  offsets (scaled by ``action_scale``) around the system's standing pose, held by the joint PD
  (:func:`gait.pd_torque`) for ``system.policy_decimation`` physics steps of ``system.dt``, exactly
  as :meth:`QuadrupedSystem.rollout` runs its controller.  Each reset draws a training-box robot
  theta, a training command and a behaviour with the system's own samplers.
* :func:`train`: brax PPO with :func:`wrap_for_training` (a new draw at every episode start).
* :func:`learned_controller`: the trained policy behind :func:`gait.controller`'s interface, for
  ``make_system(policy_decimation=4, controller=...)``.

Observation (63,) = body-frame linear velocity (3), body angular velocity (3), projected
gravity (3), joint positions minus the standing pose (12), joint velocities (12), last action
(12), clock features sin / cos(2 pi foot phase) (8), behaviour b (7), command (3).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper
from brax.io import model as brax_model
from brax.training.acme import running_statistics
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo_train
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from mujoco import mjx

from occam_jax.system import named

from . import gait, go1
from .system import QuadrupedSystem, make_system

OBS_SIZE = 63
ACTION_SIZE = 12
ACTION_SCALE = 0.25  # rad per unit action (walk-these-ways)
POLICY_HIDDEN = (128, 128, 128)
VALUE_HIDDEN = (256, 256, 256)
TRACKING_SIGMA = 0.25  # (m/s)^2 and (rad/s)^2, width of the velocity-tracking kernels
CONTACT_CLEARANCE = 0.01  # m, a foot this close to the ground counts as in contact


class RewardWeights(NamedTuple):
    """Weights of the reward terms (:func:`reward_terms`); reward per step = sum weight * term."""

    lin_vel: float = 1.0
    ang_vel: float = 0.5
    contact: float = 0.5
    height: float = -30.0
    swing: float = -30.0
    torque: float = -1e-4
    action_rate: float = -0.01
    orientation: float = -5.0


class PolicyState(NamedTuple):
    """Controller state of the learned policy: gait clock () in [0, 1) and last action (12,)."""

    clock: jax.Array
    last_action: jax.Array


class EnvState(NamedTuple):
    """Pipeline state of :class:`QuadrupedEnv`: MJX coordinates (qpos (19,), qvel (18,), warm start
    (18,)), policy state, and the episode's draw: theta (4,), behaviour (7,), command (3,), key (2,)
    for the next episode's draw."""

    qpos: jax.Array
    qvel: jax.Array
    qacc_warmstart: jax.Array
    policy: PolicyState
    theta: jax.Array
    behaviour: jax.Array
    command: jax.Array
    key: jax.Array


def init_policy_state() -> PolicyState:
    return PolicyState(clock=jnp.zeros((), jnp.float32), last_action=jnp.zeros((ACTION_SIZE,), jnp.float32))


@functools.cache
def standing_pose() -> np.ndarray:
    """Joint angles (12,) of the system's standing start (:meth:`QuadrupedSystem.init_state`)."""
    with jax.ensure_compile_time_eval():  # a constant, also when first needed inside a trace
        return np.asarray(QuadrupedSystem().init_state(None, None, None).qpos[7:])


def advance_clock(clock, behaviour, ctrl_dt: float):
    """Gait clock after one policy period, as :func:`gait.controller`: (clock + dt freq) mod 1."""
    return jnp.mod(clock + ctrl_dt * behaviour[1], 1.0)


def foot_phases(clock, behaviour):
    """Foot phases (4,) of the snapped gait of ``behaviour`` at ``clock`` (< 0.5 = stance)."""
    return gait.foot_phases(clock, gait.snap_gait(behaviour[2:5]))


def clock_features(clock, behaviour):
    """(8,) = sin(2 pi phase) of FR, FL, RR, RL, then their cos."""
    ph = 2.0 * jnp.pi * foot_phases(clock, behaviour)
    return jnp.concatenate([jnp.sin(ph), jnp.cos(ph)])


def observe(behaviour, command, obs: gait.Obs, clock, last_action):
    """Policy input (63,) from the controller's observation; ``clock`` is the already advanced one."""
    R = gait.quat_to_rot(obs.quat / jnp.linalg.norm(obs.quat))
    return jnp.concatenate([R.T @ obs.lin_vel, obs.ang_vel, -R[2], obs.q - jnp.asarray(standing_pose()), obs.qd,
                            last_action, clock_features(clock, behaviour), behaviour, command])


def foot_clearance(obs: gait.Obs):
    """Height (4,) of each foot sphere's lowest point above the flat ground (forward kinematics)."""
    R = gait.quat_to_rot(obs.quat / jnp.linalg.norm(obs.quat))
    side = jnp.asarray(go1.SIDE, jnp.float32)
    feet = jax.vmap(gait.leg_fk)(obs.q.reshape(4, 3), side) + jnp.asarray(go1.HIP_POS, jnp.float32)
    return obs.height + (feet @ R.T)[:, 2] - go1.FOOT_RADIUS


def reward_terms(behaviour, command, obs: gait.Obs, clearance, phases, tau, action, last_action) -> dict:
    """Unweighted reward terms (each ()), see :class:`RewardWeights`.

    lin_vel / ang_vel: exp(-|error|^2 / sigma) of the heading-frame (vx, vy) and the yaw rate;
    contact: fraction of feet whose contact (clearance < CONTACT_CLEARANCE) matches the stance
    schedule (phase < 0.5); height: (trunk height - 0.30 - body_height)^2; swing: sum over swing
    feet of (clearance - swing_height sin(pi s))^2, s = swing progress (gait.py's profile);
    torque: |tau|^2 (12,); action_rate: |action - last_action|^2; orientation: |gravity_xy|^2
    in the body frame.
    """
    R = gait.quat_to_rot(obs.quat / jnp.linalg.norm(obs.quat))
    yaw = jnp.arctan2(R[1, 0], R[0, 0])
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    v_head = jnp.stack([c * obs.lin_vel[0] + s * obs.lin_vel[1], -s * obs.lin_vel[0] + c * obs.lin_vel[1]])
    wz = (R @ obs.ang_vel)[2]
    stance = phases < gait.DURATION
    s_sw = jnp.clip((phases - gait.DURATION) / (1.0 - gait.DURATION), 0.0, 1.0)
    swing_err = jnp.where(stance, 0.0, clearance - behaviour[5] * jnp.sin(jnp.pi * s_sw))
    return dict(
        lin_vel=jnp.exp(-jnp.sum((v_head - command[:2]) ** 2) / TRACKING_SIGMA),
        ang_vel=jnp.exp(-((wz - command[2]) ** 2) / TRACKING_SIGMA),
        contact=jnp.mean(((clearance < CONTACT_CLEARANCE) == stance).astype(jnp.float32)),
        height=(obs.height - gait.BASE_HEIGHT - behaviour[0]) ** 2,
        swing=jnp.sum(swing_err**2),
        torque=jnp.sum(tau**2),
        action_rate=jnp.sum((action - last_action) ** 2),
        orientation=jnp.sum(R[2, :2] ** 2),
    )


def terminated(system: QuadrupedSystem, obs: gait.Obs):
    """The system's crash rule: trunk height < crash_height, tilt > crash_tilt, or non-finite."""
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in obs]))
    R = gait.quat_to_rot(obs.quat / jnp.linalg.norm(obs.quat))
    return ~finite | (obs.height < system.crash_height) | (R[2, 2] < np.cos(system.crash_tilt))


def _gait_obs(qpos, qvel) -> gait.Obs:
    return gait.Obs(height=qpos[2], quat=qpos[3:7], lin_vel=qvel[:3], ang_vel=qvel[3:6], q=qpos[7:], qd=qvel[6:])


class QuadrupedEnv(Env):
    """Brax environment: the quadruped of ``system`` driven by joint-position offsets (see module)."""

    def __init__(self, system: QuadrupedSystem | None = None, weights: RewardWeights = RewardWeights(),
                 action_scale: float = ACTION_SCALE):
        self.system = make_system(policy_decimation=4) if system is None else system
        self.weights = weights
        self.action_scale = action_scale

    @property
    def ctrl_dt(self) -> float:
        """Policy period (s)."""
        return self.system.dt * self.system.policy_decimation

    @property
    def observation_size(self) -> int:
        return OBS_SIZE

    @property
    def action_size(self) -> int:
        return ACTION_SIZE

    @property
    def backend(self) -> str:
        return "mjx"

    def _obs(self, es: EnvState):
        clock = advance_clock(es.policy.clock, es.behaviour, self.ctrl_dt)
        o = observe(es.behaviour, es.command, _gait_obs(es.qpos, es.qvel), clock, es.policy.last_action)
        return jnp.nan_to_num(o, nan=0.0, posinf=0.0, neginf=0.0)

    def reset(self, rng: jax.Array) -> State:
        """A new draw (theta ~ training box, command, behaviour), standing at rest, clock 0."""
        sysm = self.system
        k_theta, k_cmd, k_b, k_next = jax.random.split(rng, 4)
        theta = sysm.params.sample_train(k_theta)
        command = sysm.sample_task(k_cmd)
        st = sysm.init_state(theta, command, None)
        es = EnvState(qpos=st.qpos, qvel=st.qvel, qacc_warmstart=st.qacc_warmstart, policy=init_policy_state(),
                      theta=theta, behaviour=sysm.sample_gains(k_b), command=command, key=k_next)
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=es, obs=self._obs(es), reward=zero, done=zero,
                     metrics={k: zero for k in RewardWeights._fields})

    def step(self, state: State, action: jax.Array) -> State:
        """One policy period with joint targets standing pose + action_scale * action (12,)."""
        sysm, es = self.system, state.pipeline_state
        mj = (sysm.dt, sysm.solver_iterations, sysm.ls_iterations)
        model = go1.robot_model(es.theta, *mj)
        strength = named(go1.QuadrupedParams, es.theta).motor_strength
        q_des = jnp.asarray(standing_pose()) + self.action_scale * action

        def sub(carry, _):
            d, tau_sq = carry
            tau = gait.pd_torque(q_des, d.qpos[7:], d.qvel[6:], strength)
            return (mjx.step(model, d.replace(ctrl=tau)), tau_sq + tau**2), None

        d0 = go1.mjx_data(*mj).replace(qpos=es.qpos, qvel=es.qvel, qacc_warmstart=es.qacc_warmstart)
        (d, tau_sq), _ = jax.lax.scan(sub, (d0, jnp.zeros(12, jnp.float32)), None, length=sysm.policy_decimation)
        clock = advance_clock(es.policy.clock, es.behaviour, self.ctrl_dt)
        obs = _gait_obs(d.qpos, d.qvel)
        terms = reward_terms(es.behaviour, es.command, obs, foot_clearance(obs), foot_phases(clock, es.behaviour),
                             jnp.sqrt(tau_sq / sysm.policy_decimation), action, es.policy.last_action)
        metrics = {k: jnp.nan_to_num(w * terms[k]) for k, w in self.weights._asdict().items()}
        done = terminated(sysm, obs)
        es = es._replace(qpos=d.qpos, qvel=d.qvel, qacc_warmstart=d.qacc_warmstart,
                         policy=PolicyState(clock=clock, last_action=action))
        reward = jnp.where(done, 0.0, sum(metrics.values()))
        return state.replace(pipeline_state=es, obs=self._obs(es), reward=reward, done=done.astype(jnp.float32),
                             metrics=metrics)


class ResampleResetWrapper(Wrapper):
    """Auto-reset of a batched env in which every finished episode restarts from a new draw
    (brax's AutoResetWrapper replays each env's first draw)."""

    def step(self, state: State, action: jax.Array) -> State:
        state.info.update(steps=jnp.where(state.done, jnp.zeros_like(state.info["steps"]), state.info["steps"]))
        state = self.env.step(state.replace(done=jnp.zeros_like(state.done)), action)
        fresh = jax.vmap(self.env.unwrapped.reset)(state.pipeline_state.key)

        def where_done(new, old):
            return jnp.where(state.done.reshape((-1,) + (1,) * (new.ndim - 1)) > 0, new, old)

        return state.replace(pipeline_state=jax.tree.map(where_done, fresh.pipeline_state, state.pipeline_state),
                             obs=where_done(fresh.obs, state.obs))


def wrap_for_training(env: Env, episode_length: int = 1000, action_repeat: int = 1, randomization_fn=None):
    """brax's training wrappers (vmap, episode length) with :class:`ResampleResetWrapper`."""
    if randomization_fn is not None:
        raise ValueError("QuadrupedEnv draws its own robots; randomization_fn is not supported")
    return ResampleResetWrapper(EpisodeWrapper(VmapWrapper(env), episode_length, action_repeat))


def network_factory(policy_hidden=POLICY_HIDDEN, value_hidden=VALUE_HIDDEN):
    """brax's PPO networks (tanh-Gaussian policy, swish MLPs) with these hidden sizes."""
    return functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=tuple(policy_hidden),
                             value_hidden_layer_sizes=tuple(value_hidden))


@contextlib.contextmanager
def _device_put_replicated():
    """brax 0.14's PPO calls ``jax.device_put_replicated``, which jax 0.10 removed (google/brax#671):
    provide jax's documented drop-in (stack over the devices, shard that axis) while brax trains."""
    if hasattr(jax, "device_put_replicated"):
        yield
        return

    def put(x, devices):
        sharding = NamedSharding(Mesh(np.array(devices), ("d",)), PartitionSpec("d"))
        return jax.tree.map(lambda y: jax.device_put(jnp.stack([y] * len(devices)), sharding), x)

    jax.device_put_replicated = put
    try:
        yield
    finally:
        del jax.device_put_replicated


def train(num_timesteps: int, num_envs: int, episode_length: int = 1000, seed: int = 0, out_dir=None,
          env: QuadrupedEnv | None = None, policy_hidden=POLICY_HIDDEN, value_hidden=VALUE_HIDDEN, **ppo_options):
    """brax PPO on :class:`QuadrupedEnv`; returns (params, metrics) with params = (observation
    normaliser, policy, value).  ``ppo_options`` override the defaults below (any argument of
    ``brax.training.agents.ppo.train.train``).  With ``out_dir`` the parameters go to
    ``out_dir/params.pkl`` (``brax.io.model.save_params``) and the settings to ``out_dir/config.json``."""
    env = QuadrupedEnv() if env is None else env
    options = dict(learning_rate=3e-4, entropy_cost=1e-2, discounting=0.97, unroll_length=20, batch_size=256,
                   num_minibatches=32, num_updates_per_batch=4, normalize_observations=True, reward_scaling=1.0,
                   max_grad_norm=1.0, num_evals=10, num_eval_envs=128, clipping_epsilon=0.2)
    options.update(ppo_options)
    with _device_put_replicated():
        _, params, metrics = ppo_train.train(env, num_timesteps=num_timesteps, num_envs=num_envs,
                                             episode_length=episode_length, seed=seed, wrap_env_fn=wrap_for_training,
                                             network_factory=network_factory(policy_hidden, value_hidden), **options)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        brax_model.save_params(str(out / "params.pkl"), params)
        config = dict(policy_hidden=list(policy_hidden), action_scale=env.action_scale, ctrl_dt=env.ctrl_dt,
                      normalize_observations=options["normalize_observations"], num_timesteps=num_timesteps,
                      num_envs=num_envs, episode_length=episode_length, seed=seed)
        (out / "config.json").write_text(json.dumps(config, indent=1))
    return params, metrics


@dataclasses.dataclass(frozen=True, eq=False)
class LearnedController:
    """The PPO policy with :func:`gait.controller`'s interface (deterministic: the action's mode)."""

    params: Any  # (normaliser, policy, value) parameters from :func:`train`
    policy_hidden: tuple[int, ...] = POLICY_HIDDEN
    action_scale: float = ACTION_SCALE
    ctrl_dt: float = 0.02  # the policy period it was trained at (s)
    normalize_observations: bool = True

    def init_state(self) -> PolicyState:
        return init_policy_state()

    def __call__(self, behaviour, command, obs: gait.Obs, cstate: PolicyState, ctrl_dt: float = 0.02):
        """behaviour (7,), command (3,), obs, cstate -> (q_des (12,), PolicyState)."""
        if abs(ctrl_dt - self.ctrl_dt) > 1e-9:
            raise ValueError(f"the policy was trained at a {self.ctrl_dt} s period, called with {ctrl_dt} s")
        norm = running_statistics.normalize if self.normalize_observations else (lambda x, y: x)
        nets = ppo_networks.make_ppo_networks(OBS_SIZE, ACTION_SIZE, preprocess_observations_fn=norm,
                                              policy_hidden_layer_sizes=self.policy_hidden)
        policy = ppo_networks.make_inference_fn(nets)(self.params, deterministic=True)
        b = jnp.asarray(behaviour, jnp.float32)
        cmd = jnp.asarray(command, jnp.float32)
        clock = advance_clock(cstate.clock, b, ctrl_dt)
        action, _ = policy(observe(b, cmd, obs, clock, cstate.last_action), jax.random.PRNGKey(0))
        q_des = jnp.asarray(standing_pose()) + self.action_scale * action
        return q_des, PolicyState(clock=clock, last_action=action)


def learned_controller(params, policy_hidden=POLICY_HIDDEN, action_scale: float = ACTION_SCALE,
                       ctrl_dt: float = 0.02, normalize_observations: bool = True) -> LearnedController:
    """Controller(b, command, obs, cstate, ctrl_dt=) -> (q_des (12,), cstate) from PPO ``params``."""
    return LearnedController(params, tuple(policy_hidden), action_scale, ctrl_dt, normalize_observations)


def load_controller(out_dir) -> LearnedController:
    """The controller saved by :func:`train` in ``out_dir``."""
    out = Path(out_dir)
    c = json.loads((out / "config.json").read_text())
    return learned_controller(brax_model.load_params(str(out / "params.pkl")), c["policy_hidden"],
                              c["action_scale"], c["ctrl_dt"], c["normalize_observations"])


SMOKE = dict(timesteps=80, num_envs=4, episode_length=10, batch_size=4, num_minibatches=2, unroll_length=5,
             num_evals=1, no_evals=True, policy_hidden=[16, 16], value_hidden=[16, 16])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--timesteps", type=int, default=200_000_000)
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--episode-length", type=int, default=1000, help="policy steps (1000 = 20 s at 50 Hz)")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--num-minibatches", type=int, default=32)
    p.add_argument("--unroll-length", type=int, default=20)
    p.add_argument("--num-evals", type=int, default=10)
    p.add_argument("--policy-hidden", type=int, nargs="+", default=list(POLICY_HIDDEN))
    p.add_argument("--value-hidden", type=int, nargs="+", default=list(VALUE_HIDDEN))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/quadruped/ppo")
    p.add_argument("--no-evals", action="store_true", help="skip the evaluation episodes")
    p.add_argument("--smoke", action="store_true", help=f"tiny CPU run: {SMOKE}")
    a = vars(p.parse_args(argv))
    if a.pop("smoke"):
        a.update(SMOKE)

    def progress(step, metrics):
        shown = {k: round(float(v), 4) for k, v in metrics.items() if k.startswith(("eval/episode_", "training/sps"))}
        print(step, shown, flush=True)

    _, metrics = train(a["timesteps"], a["num_envs"], a["episode_length"], a["seed"], a["out"],
                       policy_hidden=a["policy_hidden"], value_hidden=a["value_hidden"], batch_size=a["batch_size"],
                       num_minibatches=a["num_minibatches"], unroll_length=a["unroll_length"],
                       num_evals=a["num_evals"], run_evals=not a["no_evals"],
                       num_eval_envs=min(128, a["num_envs"]), progress_fn=progress)
    print(f"saved {a['out']}/params.pkl and config.json", flush=True)


if __name__ == "__main__":
    main()
