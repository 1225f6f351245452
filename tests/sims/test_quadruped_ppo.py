"""Tests of the learned-policy path (sims/quadruped/ppo.py): the brax environment (shapes, draws,
observation layout, clock, rewards, crash rule, auto-reset with a new draw), a tiny PPO run and
the learned controller inside QuadrupedSystem.

One jitted, vmapped environment step (3 robots) is compiled once (module fixture); the PPO smoke
run and the system rollout compile their own programs once each.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims.quadruped import GAITS, gait, make_system, ppo

N = 3
TROT = np.array([0.0, 3.0, 0.5, 0.0, 0.0, 0.08, 0.275], np.float32)
BOUND = np.array([0.05, 2.5, 0.0, 0.5, 0.0, 0.12, 0.3], np.float32)


def _obs(height=0.30, quat=(1.0, 0.0, 0.0, 0.0), lin_vel=(0.0, 0.0, 0.0), ang_vel=(0.0, 0.0, 0.0), qd=None):
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return gait.Obs(height=f(height), quat=f(quat), lin_vel=f(lin_vel), ang_vel=f(ang_vel),
                    q=f(ppo.standing_pose()), qd=f(np.zeros(12) if qd is None else qd))


def _quat_x(a):
    return (np.cos(a / 2), np.sin(a / 2), 0.0, 0.0)


@pytest.fixture(scope="module")
def env():
    return ppo.QuadrupedEnv()


@pytest.fixture(scope="module")
def wrapped(env):
    w = ppo.wrap_for_training(env, episode_length=1000)
    return jax.jit(w.reset), jax.jit(w.step)


@pytest.fixture(scope="module")
def first(wrapped):
    reset, step = wrapped
    s0 = reset(jax.random.split(jax.random.PRNGKey(0), N))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (N, 12), minval=-1.0, maxval=1.0)
    return s0, step(s0, actions), actions


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("ppo")
    ppo.main(["--smoke", "--out", str(out)])
    return out


def test_reset_step_shapes_and_draws(env, first):
    s0, s1, actions = first
    sysm = env.system
    assert env.ctrl_dt == pytest.approx(0.02) and sysm.policy_decimation == 4
    for s in (s0, s1):
        assert s.obs.shape == (N, ppo.OBS_SIZE) and s.reward.shape == (N,) and s.done.shape == (N,)
        assert s.pipeline_state.qpos.shape == (N, 19) and s.pipeline_state.qvel.shape == (N, 18)
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves((s.obs, s.reward, s.metrics)))
    assert np.all(np.asarray(s1.done) == 0) and np.all(np.asarray(s1.info["steps"]) == 1)
    np.testing.assert_allclose(s1.reward, sum(s1.metrics.values()), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(s1.pipeline_state.policy.last_action, actions)
    es = s0.pipeline_state
    assert sysm.params.train.contains(np.asarray(es.theta)).all()
    lo, hi = np.asarray(sysm.task_low), np.asarray(sysm.task_high)
    assert np.all((np.asarray(es.command) >= lo) & (np.asarray(es.command) <= hi))
    b = np.asarray(es.behaviour)
    assert np.all((b >= np.asarray(sysm.sample_low) - 1e-6) & (b <= np.asarray(sysm.sample_high) + 1e-6))
    assert all(np.min(np.abs(GAITS - row).sum(axis=1)) == 0 for row in b[:, 2:5])
    assert len(np.unique(np.asarray(es.theta[:, 0]))) == N  # each env its own robot
    # every robot starts from the system's own standing state
    st = sysm.init_state(None, None, None)
    np.testing.assert_array_equal(es.qpos, np.broadcast_to(st.qpos, (N, 19)))


def test_observation_layout_at_rest(env, first):
    s0 = first[0]
    es = s0.pipeline_state
    o = np.asarray(s0.obs)
    np.testing.assert_allclose(o[:, 0:6], 0.0, atol=1e-7)  # body linear and angular velocity
    np.testing.assert_allclose(o[:, 6:9], np.tile([0.0, 0.0, -1.0], (N, 1)), atol=1e-6)  # projected gravity
    np.testing.assert_allclose(o[:, 9:45], 0.0, atol=1e-6)  # q - standing pose, qd, last action
    b = np.asarray(es.behaviour)
    g = b[:, 1] * env.ctrl_dt  # the clock the first action is computed for
    ph, off, bnd = b[:, 2], b[:, 3], b[:, 4]
    phases = np.mod(np.stack([g + off, g + ph + off + bnd, g + ph, g + bnd], axis=1), 1.0)
    np.testing.assert_allclose(o[:, 45:53], np.concatenate([np.sin(2 * np.pi * phases), np.cos(2 * np.pi * phases)],
                                                           axis=1), atol=1e-5)
    np.testing.assert_array_equal(o[:, 53:60], b)
    np.testing.assert_array_equal(o[:, 60:63], es.command)


def test_clock_features_match_gait_phases():
    # trot at clock 0.1: FR and RL at 0.1, FL and RR at 0.6
    f = np.asarray(ppo.clock_features(jnp.float32(0.1), jnp.asarray(TROT)))
    expect = np.array([0.1, 0.6, 0.6, 0.1])
    np.testing.assert_allclose(f, np.concatenate([np.sin(2 * np.pi * expect), np.cos(2 * np.pi * expect)]), atol=1e-6)
    # bound at clock 0.3 (phase 0, offset 0.5): front pair at 0.8, rear pair at 0.3
    ph = np.asarray(ppo.foot_phases(jnp.float32(0.3), jnp.asarray(BOUND)))
    np.testing.assert_allclose(ph, [0.8, 0.8, 0.3, 0.3], atol=1e-6)
    np.testing.assert_allclose(ph, gait.foot_phases(jnp.float32(0.3), jnp.asarray(GAITS[2])), atol=1e-7)
    # one 20 ms period at 2.5 Hz advances the clock by 0.05, wrapping at 1
    assert float(ppo.advance_clock(jnp.float32(0.0), jnp.asarray(BOUND), 0.02)) == pytest.approx(0.05)
    assert float(ppo.advance_clock(jnp.float32(0.98), jnp.asarray(BOUND), 0.02)) == pytest.approx(0.03, abs=1e-6)


def _terms(b, command, obs, clearance=None, phases=None):
    clearance = jnp.zeros(4) if clearance is None else jnp.asarray(clearance, jnp.float32)
    phases = jnp.full(4, 0.25) if phases is None else jnp.asarray(phases, jnp.float32)
    z = jnp.zeros(12)
    return {k: float(v) for k, v in ppo.reward_terms(jnp.asarray(b), jnp.asarray(command), obs, clearance, phases,
                                                       z, z, z).items()}


def test_velocity_tracking_reward_peaks_at_command():
    cmd = np.array([0.6, -0.3, 0.8], np.float32)
    yaw = 0.7  # heading-frame command: world velocity = Rz(yaw) (vx, vy)
    quat = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    c, s = np.cos(yaw), np.sin(yaw)

    def terms(v, wz):
        return _terms(TROT, cmd, _obs(quat=quat, lin_vel=(c * v[0] - s * v[1], s * v[0] + c * v[1], 0.0),
                                      ang_vel=(0.0, 0.0, wz)))

    best = terms(cmd[:2], cmd[2])
    assert best["lin_vel"] == pytest.approx(1.0, abs=1e-6) and best["ang_vel"] == pytest.approx(1.0, abs=1e-6)
    for dv in ([0.1, 0.0], [-0.1, 0.0], [0.0, 0.1], [0.0, -0.1]):
        assert terms(cmd[:2] + np.array(dv), cmd[2])["lin_vel"] < best["lin_vel"] - 1e-3
    for dw in (0.1, -0.1):
        assert terms(cmd[:2], cmd[2] + dw)["ang_vel"] < best["ang_vel"] - 1e-3
    assert terms(cmd[:2] + 0.2, cmd[2])["lin_vel"] == pytest.approx(np.exp(-0.08 / ppo.TRACKING_SIGMA), rel=1e-5)


def test_contact_swing_and_height_rewards():
    phases = np.array([0.1, 0.6, 0.85, 0.3])  # stance, swing (s = 0.2), swing (s = 0.7), stance
    s_sw = np.array([0.0, 0.2, 0.7, 0.0])
    target = TROT[5] * np.sin(np.pi * s_sw)
    match = _terms(TROT, np.zeros(3), _obs(), target, phases)
    assert match["contact"] == 1.0 and match["swing"] == pytest.approx(0.0, abs=1e-10)
    assert match["height"] == pytest.approx(0.0, abs=1e-10)  # trunk at 0.30 + body_height 0
    wrong = [target + np.array([0.05, 0, 0, 0]), target * np.array([1, 0, 1, 1]), np.full(4, 0.05), np.zeros(4)]
    for clearance, expect in zip(wrong, (0.75, 0.75, 0.5, 0.5)):
        assert _terms(TROT, np.zeros(3), _obs(), clearance, phases)["contact"] == expect
    low = _terms(TROT, np.zeros(3), _obs(), target * np.array([1, 0.5, 1, 1]), phases)
    assert low["swing"] == pytest.approx((0.5 * target[1]) ** 2, rel=1e-4)
    assert _terms(BOUND, np.zeros(3), _obs(height=0.30))["height"] == pytest.approx(0.05**2, rel=1e-4)
    # the standing pose has all four feet on the ground (forward kinematics)
    clear = np.asarray(ppo.foot_clearance(_obs()))
    assert np.all(np.abs(clear) < ppo.CONTACT_CLEARANCE)


def test_termination_crash_rule(env, wrapped, first):
    sysm = env.system
    assert not bool(ppo.terminated(sysm, _obs()))
    assert bool(ppo.terminated(sysm, _obs(height=0.10)))
    assert not bool(ppo.terminated(sysm, _obs(quat=_quat_x(0.9))))
    assert bool(ppo.terminated(sysm, _obs(quat=_quat_x(1.1))))
    assert bool(ppo.terminated(sysm, _obs(qd=np.full(12, np.nan))))
    # in the env: robot 1 tilted 1.4 rad ends its episode and restarts from a new draw; the others go on
    s0 = first[0]
    qpos = s0.pipeline_state.qpos.at[1, 3:7].set(jnp.asarray(_quat_x(1.4), jnp.float32))
    s1 = wrapped[1](s0.replace(pipeline_state=s0.pipeline_state._replace(qpos=qpos)), jnp.zeros((N, 12)))
    np.testing.assert_array_equal(s1.done, [0.0, 1.0, 0.0])
    assert float(s1.reward[1]) == 0.0
    es0, es1 = s0.pipeline_state, s1.pipeline_state
    np.testing.assert_array_equal(es1.qpos[1], es0.qpos[0])  # back to the standing start
    assert not np.allclose(es1.theta[1], es0.theta[1]) and not np.allclose(es1.command[1], es0.command[1])
    np.testing.assert_array_equal(np.asarray(es1.theta)[[0, 2]], np.asarray(es0.theta)[[0, 2]])
    assert np.isfinite(np.asarray(s1.obs)).all()


def test_ppo_smoke_params_finite(smoke):
    ctrl = ppo.load_controller(smoke)
    leaves = jax.tree.leaves(ctrl.params)
    assert leaves and all(np.isfinite(np.asarray(x)).all() for x in leaves)
    assert ctrl.policy_hidden == (16, 16) and ctrl.ctrl_dt == pytest.approx(0.02)


def test_learned_controller_in_system(wrapped, smoke):
    """The controller has gait.controller's interface, and inside QuadrupedSystem it reproduces the
    environment's trajectory under the same (deterministic) policy."""
    ctrl = ppo.load_controller(smoke)
    q_des, cs = ctrl(jnp.asarray(TROT), jnp.array([0.5, 0.0, 0.0]), _obs(), ctrl.init_state(), ctrl_dt=0.02)
    assert q_des.shape == (12,) and np.isfinite(np.asarray(q_des)).all()
    assert isinstance(cs, ppo.PolicyState) and float(cs.clock) == pytest.approx(0.06)
    with pytest.raises(ValueError):
        ctrl(jnp.asarray(TROT), jnp.zeros(3), _obs(), ctrl.init_state(), ctrl_dt=0.005)

    sysm = make_system(policy_decimation=4, controller=ctrl)
    assert isinstance(sysm.init_state(None, None, None).ctrl, ppo.PolicyState)
    assert isinstance(make_system().init_state(None, None, None).ctrl, gait.CtrlState)
    reset, step = wrapped
    s = reset(jax.random.split(jax.random.PRNGKey(2), N))
    es = s.pipeline_state
    run = jax.jit(jax.vmap(lambda th, b, c: sysm.rollout(th, b, c, sysm.init_state(th, c, None), None, 4)))
    final, log = run(es.theta, es.behaviour, es.command)
    assert np.isfinite(np.asarray(log.row)).all() and not np.asarray(final.crashed).any()
    act = jax.jit(jax.vmap(lambda o, ps: ctrl(ps[0], ps[1], o, ps[2])[1].last_action))
    for _ in range(4):
        obs_g = jax.vmap(ppo._gait_obs)(s.pipeline_state.qpos, s.pipeline_state.qvel)
        ps = (s.pipeline_state.behaviour, s.pipeline_state.command, s.pipeline_state.policy)
        s = step(s, act(obs_g, ps))
    np.testing.assert_allclose(final.qpos, s.pipeline_state.qpos, atol=1e-5)
    np.testing.assert_allclose(final.ctrl.clock, s.pipeline_state.policy.clock, atol=1e-6)
