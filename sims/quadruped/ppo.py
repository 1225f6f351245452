"""A learned behaviour-conditioned locomotion policy (walk-these-ways style) for the quadruped,
trained with brax PPO on the MJX Go1 model of :mod:`go1`.

* :class:`QuadrupedEnv`: a brax environment.  One step = one policy call: 12 joint-position
  offsets (scaled by ``action_scale``) around the system's standing pose, held by the joint PD
  (:func:`gait.pd_torque`) for ``system.policy_decimation`` physics steps of ``system.dt``, exactly
  as :meth:`QuadrupedSystem.rollout` runs its controller.  Each reset draws a training-box robot
  theta and a training command with the system's samplers and a behaviour from the full gain box
  (:func:`sample_behaviour`).  Reward per step: the weighted terms' sum, clipped at 0 (0 on the
  crash step), so ending an episode early never pays.
* :func:`train`: brax PPO with :func:`wrap_for_training` (a new draw at every episode start).
* :class:`LearnedController` / :func:`load_controller`: the trained policy behind
  :func:`gait.controller`'s interface, for ``make_system(policy_decimation=4, controller=...)``.

Observation (63,) = body-frame linear velocity (3), body angular velocity (3), projected
gravity (3), joint positions minus the standing pose (12), joint velocities (12), last action
(12), clock features sin / cos(2 pi foot phase) (8), behaviour b (7) with its gait triple snapped
to the discrete gait the clock uses, command (3).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import hashlib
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
    """Weights of the reward terms (:func:`reward_terms`); reward per step = max(0, sum weight * term)
    (:func:`step_reward`)."""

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
    """Policy state at an episode start: clock 0, last action 0."""
    return PolicyState(clock=jnp.zeros((), jnp.float32), last_action=jnp.zeros((ACTION_SIZE,), jnp.float32))


def standing_pose(system: QuadrupedSystem) -> np.ndarray:
    """Joint angles (12,) of ``system``'s standing start (:meth:`QuadrupedSystem.init_state`)."""
    with jax.ensure_compile_time_eval():  # a constant, also when needed inside a trace
        return np.asarray(system.init_state(None, None, None).qpos[7:])


def sample_behaviour(system: QuadrupedSystem, key) -> jax.Array:
    """Training behaviour (7,): continuous knobs uniform in the full gain box ``system.gains`` (the
    box OCCAM searches), the gait triple one of the five discrete gaits, uniformly."""
    k_u, k_g = jax.random.split(key)
    b = system.gains.sample(k_u)
    return b.at[2:5].set(jnp.asarray(gait.GAITS)[jax.random.randint(k_g, (), 0, len(gait.GAITS))])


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


def observe(behaviour, command, obs: gait.Obs, clock, last_action, stand):
    """Policy input (63,) from the controller's observation; ``clock`` is the already advanced one,
    ``stand`` (12,) the standing pose; the behaviour's gait triple is observed snapped."""
    R = gait.quat_to_rot(obs.quat / jnp.linalg.norm(obs.quat))
    b = behaviour.at[2:5].set(gait.snap_gait(behaviour[2:5]))
    return jnp.concatenate([R.T @ obs.lin_vel, obs.ang_vel, -R[2], obs.q - jnp.asarray(stand), obs.qd,
                            last_action, clock_features(clock, behaviour), b, command])


def foot_clearance(obs: gait.Obs):
    """Height (4,) of each foot sphere's lowest point above the flat ground (forward kinematics)."""
    R = gait.quat_to_rot(obs.quat / jnp.linalg.norm(obs.quat))
    side = jnp.asarray(go1.SIDE, jnp.float32)
    feet = jax.vmap(gait.leg_fk)(obs.q.reshape(4, 3), side) + jnp.asarray(go1.HIP_POS, jnp.float32)
    return obs.height + (feet @ R.T)[:, 2] - go1.FOOT_RADIUS


def reward_terms(behaviour, command, obs: gait.Obs, clearance, phases, tau_sq, action, last_action) -> dict:
    """Unweighted reward terms (each ()), see :class:`RewardWeights`.

    lin_vel / ang_vel: exp(-|error|^2 / sigma) of the heading-frame (vx, vy) and the yaw rate;
    contact: fraction of feet whose contact (clearance < CONTACT_CLEARANCE) matches the stance
    schedule (phase < 0.5); height: (trunk height - 0.30 - body_height)^2; swing: sum over swing
    feet of (clearance - swing_height sin(pi s))^2, s = swing progress (gait.py's profile);
    torque: sum of the mean square joint torques ``tau_sq`` (12,); action_rate:
    |action - last_action|^2; orientation: |gravity_xy|^2 in the body frame.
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
        torque=jnp.sum(tau_sq),
        action_rate=jnp.sum((action - last_action) ** 2),
        orientation=jnp.sum(R[2, :2] ** 2),
    )


def step_reward(weights: RewardWeights, terms: dict, done):
    """(reward (), weighted terms) of one step: max(0, sum of weight * term), 0 on the crash step
    (legged_gym's only_positive_rewards: with brax bootstrapping 0 after termination, a negative
    living reward would make falling pay)."""
    metrics = {k: jnp.nan_to_num(w * terms[k]) for k, w in weights._asdict().items()}
    return jnp.where(done, 0.0, jnp.maximum(sum(metrics.values()), 0.0)), metrics


def terminated(system: QuadrupedSystem, obs: gait.Obs):
    """The system's crash rule: trunk height < crash_height, tilt > crash_tilt, or non-finite."""
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in obs]))
    R = gait.quat_to_rot(obs.quat / jnp.linalg.norm(obs.quat))
    return ~finite | (obs.height < system.crash_height) | (R[2, 2] < np.cos(system.crash_tilt))


def _gait_obs(qpos, qvel) -> gait.Obs:
    """The controller's observation of MJX coordinates qpos (19,), qvel (18,)."""
    return gait.Obs(height=qpos[2], quat=qpos[3:7], lin_vel=qvel[:3], ang_vel=qvel[3:6], q=qpos[7:], qd=qvel[6:])


class QuadrupedEnv(Env):
    """Brax environment: the quadruped of ``system`` driven by joint-position offsets (see module)."""

    def __init__(self, system: QuadrupedSystem | None = None, weights: RewardWeights = RewardWeights(),
                 action_scale: float = ACTION_SCALE):
        self.system = make_system(policy_decimation=4) if system is None else system
        self.weights = weights
        self.action_scale = action_scale
        self.standing_pose = standing_pose(self.system)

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
        o = observe(es.behaviour, es.command, _gait_obs(es.qpos, es.qvel), clock, es.policy.last_action,
                    self.standing_pose)
        return jnp.nan_to_num(o, nan=0.0, posinf=0.0, neginf=0.0)

    def reset(self, rng: jax.Array) -> State:
        """A new draw (theta ~ training box, command, behaviour ~ :func:`sample_behaviour`), standing
        at rest, clock 0."""
        sysm = self.system
        k_theta, k_cmd, k_b, k_next = jax.random.split(rng, 4)
        theta = sysm.params.sample_train(k_theta)
        command = sysm.sample_task(k_cmd)
        st = sysm.init_state(theta, command, None)
        es = EnvState(qpos=st.qpos, qvel=st.qvel, qacc_warmstart=st.qacc_warmstart, policy=init_policy_state(),
                      theta=theta, behaviour=sample_behaviour(sysm, k_b), command=command, key=k_next)
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=es, obs=self._obs(es), reward=zero, done=zero,
                     metrics={k: zero for k in RewardWeights._fields})

    def step(self, state: State, action: jax.Array) -> State:
        """One policy period with joint targets standing pose + action_scale * action (12,)."""
        sysm, es = self.system, state.pipeline_state
        mj = (sysm.dt, sysm.solver_iterations, sysm.ls_iterations)
        model = go1.robot_model(es.theta, *mj)
        strength = named(go1.QuadrupedParams, es.theta).motor_strength
        q_des = jnp.asarray(self.standing_pose) + self.action_scale * action

        def sub(carry, _):
            d, tau_sq = carry
            tau = gait.pd_torque(q_des, d.qpos[7:], d.qvel[6:], strength)
            return (mjx.step(model, d.replace(ctrl=tau)), tau_sq + tau**2), None

        d0 = go1.mjx_data(*mj).replace(qpos=es.qpos, qvel=es.qvel, qacc_warmstart=es.qacc_warmstart)
        (d, tau_sq), _ = jax.lax.scan(sub, (d0, jnp.zeros(12, jnp.float32)), None, length=sysm.policy_decimation)
        clock = advance_clock(es.policy.clock, es.behaviour, self.ctrl_dt)
        obs = _gait_obs(d.qpos, d.qvel)
        terms = reward_terms(es.behaviour, es.command, obs, foot_clearance(obs), foot_phases(clock, es.behaviour),
                             tau_sq / sysm.policy_decimation, action, es.policy.last_action)
        done = terminated(sysm, obs)
        reward, metrics = step_reward(self.weights, terms, done)
        es = es._replace(qpos=d.qpos, qvel=d.qvel, qacc_warmstart=d.qacc_warmstart,
                         policy=PolicyState(clock=clock, last_action=action))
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
    ``out_dir/params.pkl`` (``brax.io.model.save_params``) and the settings (networks, action scale,
    standing pose, timing, reward weights, PPO options, run size) to ``out_dir/config.json``."""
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
        sysm = env.system
        config = dict(policy_hidden=list(policy_hidden), value_hidden=list(value_hidden), action_scale=env.action_scale,
                      standing_pose=[float(x) for x in env.standing_pose], ctrl_dt=env.ctrl_dt, dt=sysm.dt,
                      policy_decimation=sysm.policy_decimation, decimation=sysm.decimation,
                      normalize_observations=options["normalize_observations"], reward_weights=env.weights._asdict(),
                      ppo={k: v for k, v in options.items() if isinstance(v, (bool, int, float, str))},
                      num_timesteps=num_timesteps, num_envs=num_envs, episode_length=episode_length, seed=seed)
        (out / "config.json").write_text(json.dumps(config, indent=1))
    return params, metrics


def _digest(tree) -> str:
    """Short hash (12 hex digits) of an array tree's structure, shapes, dtypes and values."""
    h = hashlib.sha256(str(jax.tree.structure(tree)).encode())
    for x in jax.tree.leaves(tree):
        x = np.asarray(x)
        h.update(f"{x.dtype}{x.shape}".encode())
        h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()[:12]


@dataclasses.dataclass(frozen=True, eq=False)
class LearnedController:
    """The PPO policy with :func:`gait.controller`'s interface (deterministic: the action's mode).
    Its repr (part of a system's fingerprint) shows the settings and a hash of the parameters."""

    params: Any  # (normaliser, policy, value) parameters from :func:`train`
    standing_pose: tuple[float, ...]  # (12,) joint angles the actions are offsets from
    policy_hidden: tuple[int, ...] = POLICY_HIDDEN
    action_scale: float = ACTION_SCALE
    ctrl_dt: float = 0.02  # the policy period it was trained at (s)
    normalize_observations: bool = True

    def __repr__(self) -> str:
        return (f"LearnedController(policy_hidden={tuple(self.policy_hidden)}, action_scale={self.action_scale}, "
                f"ctrl_dt={self.ctrl_dt}, normalize_observations={self.normalize_observations}, "
                f"standing_pose={_digest(np.asarray(self.standing_pose, np.float32))}, params={self._params_digest})")

    @functools.cached_property
    def _params_digest(self) -> str:
        return _digest(self.params)

    @functools.cached_property
    def _policy(self):
        """The deterministic inference function (built once)."""
        norm = running_statistics.normalize if self.normalize_observations else (lambda x, y: x)
        nets = ppo_networks.make_ppo_networks(OBS_SIZE, ACTION_SIZE, preprocess_observations_fn=norm,
                                              policy_hidden_layer_sizes=tuple(self.policy_hidden))
        return ppo_networks.make_inference_fn(nets)(self.params, deterministic=True)

    def init_state(self) -> PolicyState:
        """Controller state at a rollout start (:func:`init_policy_state`)."""
        return init_policy_state()

    def __call__(self, behaviour, command, obs: gait.Obs, cstate: PolicyState, ctrl_dt: float | None = None):
        """behaviour (7,), command (3,), obs, cstate -> (q_des (12,), PolicyState); ``ctrl_dt``
        (default the trained period) must be the period it was trained at."""
        ctrl_dt = self.ctrl_dt if ctrl_dt is None else ctrl_dt
        if abs(ctrl_dt - self.ctrl_dt) > 1e-9:
            raise ValueError(f"the policy was trained at a {self.ctrl_dt} s period, called with {ctrl_dt} s")
        b = jnp.asarray(behaviour, jnp.float32)
        cmd = jnp.asarray(command, jnp.float32)
        stand = jnp.asarray(self.standing_pose, jnp.float32)
        clock = advance_clock(cstate.clock, b, ctrl_dt)
        action, _ = self._policy(observe(b, cmd, obs, clock, cstate.last_action, stand), jax.random.PRNGKey(0))
        return stand + self.action_scale * action, PolicyState(clock=clock, last_action=action)


def load_controller(out_dir) -> LearnedController:
    """The controller saved by :func:`train` in ``out_dir``."""
    out = Path(out_dir)
    c = json.loads((out / "config.json").read_text())
    return LearnedController(brax_model.load_params(str(out / "params.pkl")), tuple(c["standing_pose"]),
                             tuple(c["policy_hidden"]), c["action_scale"], c["ctrl_dt"], c["normalize_observations"])


SMOKE = dict(timesteps=80, num_envs=4, episode_length=10, batch_size=4, num_minibatches=2, unroll_length=5,
             num_evals=1, no_evals=True, policy_hidden=[16, 16], value_hidden=[16, 16])


def parse_args(argv=None) -> dict:
    """The CLI's settings (``--smoke``: the SMOKE run, by default into its own folder)."""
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
    p.add_argument("--out", help="output folder (default results/quadruped/ppo, with --smoke .../ppo_smoke)")
    p.add_argument("--no-evals", action="store_true", help="skip the evaluation episodes")
    p.add_argument("--smoke", action="store_true", help=f"tiny CPU run: {SMOKE}")
    a = vars(p.parse_args(argv))
    smoke = a.pop("smoke")
    if smoke:
        a.update(SMOKE)
    if a["out"] is None:
        a["out"] = "results/quadruped/ppo_smoke" if smoke else "results/quadruped/ppo"
    return a


def main(argv=None):
    a = parse_args(argv)

    def progress(step, metrics):
        shown = {k: round(float(v), 4) for k, v in metrics.items() if k.startswith(("eval/episode_", "training/sps"))}
        print(step, shown, flush=True)

    train(a["timesteps"], a["num_envs"], a["episode_length"], a["seed"], a["out"],
          policy_hidden=a["policy_hidden"], value_hidden=a["value_hidden"], batch_size=a["batch_size"],
          num_minibatches=a["num_minibatches"], unroll_length=a["unroll_length"], num_evals=a["num_evals"],
          run_evals=not a["no_evals"], num_eval_envs=min(128, a["num_envs"]), progress_fn=progress)
    print(f"saved {a['out']}/params.pkl and config.json", flush=True)


if __name__ == "__main__":
    main()
