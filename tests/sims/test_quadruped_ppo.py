"""Tests of the learned-policy path (sims/quadruped/ppo.py): the brax environment (shapes, draws,
observation layout, clock, rewards and their signs, crash rule, auto-reset with a new draw), a
tiny PPO run, the learned controller inside QuadrupedSystem and the fingerprints of systems with
and without it.

One jitted, vmapped environment step (3 robots) is compiled once (module fixture); the PPO smoke
run and the system rollout compile their own programs once each.
"""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from occam_jax import dataset
from sims.quadruped import GAITS, gait, make_system, ppo

N = 3
TROT = np.array([0.0, 3.0, 0.5, 0.0, 0.0, 0.08, 0.275], np.float32)
BOUND = np.array([0.05, 2.5, 0.0, 0.5, 0.0, 0.12, 0.3], np.float32)
STAND = ppo.standing_pose(make_system(policy_decimation=4))


def _obs(height=0.30, quat=(1.0, 0.0, 0.0, 0.0), lin_vel=(0.0, 0.0, 0.0), ang_vel=(0.0, 0.0, 0.0), qd=None):
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return gait.Obs(height=f(height), quat=f(quat), lin_vel=f(lin_vel), ang_vel=f(ang_vel),
                    q=f(STAND), qd=f(np.zeros(12) if qd is None else qd))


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
    """The CLI's smoke run; returns (its folder, the initial parameters brax trained from)."""
    out = tmp_path_factory.mktemp("ppo")
    seen = []
    real = ppo.train
    with pytest.MonkeyPatch.context() as mp:  # record the parameters brax reports at step 0
        mp.setattr(ppo, "train", lambda *a, **k: real(
            *a, policy_params_fn=lambda step, _, p: seen.append(jax.tree.map(np.array, p)), **k))
        ppo.main(["--smoke", "--out", str(out)])
    return out, seen[0]


def test_reset_step_shapes_and_draws(env, first):
    s0, s1, actions = first
    sysm = env.system
    assert env.ctrl_dt == pytest.approx(0.02) and sysm.policy_decimation == 4
    for s in (s0, s1):
        assert s.obs.shape == (N, ppo.OBS_SIZE) and s.reward.shape == (N,) and s.done.shape == (N,)
        assert s.pipeline_state.qpos.shape == (N, 19) and s.pipeline_state.qvel.shape == (N, 18)
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves((s.obs, s.reward, s.metrics)))
    assert np.all(np.asarray(s1.done) == 0) and np.all(np.asarray(s1.info["steps"]) == 1)
    es = s0.pipeline_state
    assert sysm.params.train.contains(np.asarray(es.theta)).all()
    lo, hi = np.asarray(sysm.task_low), np.asarray(sysm.task_high)
    assert np.all((np.asarray(es.command) >= lo) & (np.asarray(es.command) <= hi))
    b = np.asarray(es.behaviour)
    assert sysm.gains.contains(b).all()
    assert all(np.min(np.abs(GAITS - row).sum(axis=1)) == 0 for row in b[:, 2:5])
    assert len(np.unique(np.asarray(es.theta[:, 0]))) == N  # each env its own robot
    # every robot starts from the system's own standing state
    st = sysm.init_state(None, None, None)
    np.testing.assert_array_equal(es.qpos, np.broadcast_to(st.qpos, (N, 19)))


def test_behaviour_draws_cover_the_gain_box(env):
    """Training behaviours fill the whole gain box OCCAM searches (beyond the sub-box the hand-built
    controller's random behaviours come from), uniformly, with the five gaits equally often."""
    sysm = env.system
    draw = jax.jit(jax.vmap(lambda k: ppo.sample_behaviour(sysm, k)))
    b = np.asarray(draw(jax.random.split(jax.random.PRNGKey(3), 4000)))
    lo, hi = np.asarray(gait.GAIN_LOW), np.asarray(gait.GAIN_HIGH)
    assert sysm.gains.contains(b).all()
    cont = [0, 1, 5, 6]
    u = (b[:, cont] - lo[cont]) / (hi - lo)[cont]  # uniform in [0, 1] on each continuous knob
    np.testing.assert_allclose([u.min(0), u.max(0), u.mean(0)], [np.zeros(4), np.ones(4), np.full(4, 0.5)], atol=0.02)
    # outside the narrowed sub-box as often as its share of each knob's range
    assert np.mean(b[:, 5] > gait.SAMPLE_HIGH[5]) == pytest.approx((hi[5] - gait.SAMPLE_HIGH[5]) / (hi - lo)[5], abs=0.03)
    assert np.mean(b[:, 0] < gait.SAMPLE_LOW[0]) == pytest.approx((gait.SAMPLE_LOW[0] - lo[0]) / (hi - lo)[0], abs=0.03)
    which = np.argmin(np.abs(b[:, None, 2:5] - GAITS[None]).sum(-1), axis=1)
    assert np.all(np.abs(b[:, 2:5] - GAITS[which]).sum(-1) == 0)
    np.testing.assert_allclose(np.bincount(which, minlength=5) / len(b), 0.2, atol=0.03)


def test_observed_gait_triple_is_snapped():
    """A continuous gait triple (as OCCAM's search may give) is observed as the discrete gait the
    clock runs: the one gait.snap_gait picks."""
    for triple, snapped in (([0.4, 0.1, 0.05], GAITS[1]), ([0.05, 0.4, 0.1], GAITS[2]), ([0.2, 0.05, 0.0], GAITS[4])):
        b = TROT.copy()
        b[2:5] = triple
        o = np.asarray(ppo.observe(jnp.asarray(b), jnp.zeros(3), _obs(), jnp.float32(0.1), jnp.zeros(12), STAND))
        np.testing.assert_array_equal(o[55:58], snapped)
        np.testing.assert_array_equal(o[55:58], gait.snap_gait(jnp.asarray(b[2:5])))
        np.testing.assert_array_equal(o[[53, 54, 58, 59]], b[[0, 1, 5, 6]])
        np.testing.assert_allclose(o[45:53], ppo.clock_features(jnp.float32(0.1), jnp.asarray(np.r_[b[:2], snapped,
                                                                                                      b[5:]])))


def test_standing_pose_is_the_env_systems(env):
    crouched = make_system(policy_decimation=4, nominal_gains=(-0.05, 3.0, 0.5, 0.0, 0.0, 0.08, 0.35))
    e = ppo.QuadrupedEnv(crouched)
    np.testing.assert_allclose(e.standing_pose, crouched.init_state(None, None, None).qpos[7:])
    np.testing.assert_allclose(env.standing_pose, STAND)
    assert np.abs(e.standing_pose - env.standing_pose).max() > 0.05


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
    # one 20 ms period at 2.5 Hz advances the clock by 0.05, wrapping at 1
    assert float(ppo.advance_clock(jnp.float32(0.0), jnp.asarray(BOUND), 0.02)) == pytest.approx(0.05)
    assert float(ppo.advance_clock(jnp.float32(0.98), jnp.asarray(BOUND), 0.02)) == pytest.approx(0.03, abs=1e-6)


def _terms(b, command, obs, clearance=None, phases=None, tau_sq=0.0, action=0.0):
    clearance = jnp.zeros(4) if clearance is None else jnp.asarray(clearance, jnp.float32)
    phases = jnp.full(4, 0.25) if phases is None else jnp.asarray(phases, jnp.float32)
    z = jnp.zeros(12)
    return {k: float(v) for k, v in ppo.reward_terms(jnp.asarray(b), jnp.asarray(command), obs, clearance, phases,
                                                       jnp.full(12, tau_sq), jnp.full(12, action), z).items()}


def _weighted(terms):
    return {k: float(v) for k, v in ppo.step_reward(ppo.RewardWeights(), terms, False)[1].items()}


def test_penalties_are_negative_and_grow():
    """Torque, orientation and action-rate penalties are <= 0 and fall with more torque, tilt and
    action change (a sign flip in a weight or a term is caught)."""
    cases = dict(torque=[dict(tau_sq=x) for x in (0.0, 4.0, 100.0)],
                 orientation=[dict(obs=_obs(quat=_quat_x(a))) for a in (0.0, 0.3, 0.6)],
                 action_rate=[dict(action=x) for x in (0.0, 0.5, 1.0)])
    for name, kws in cases.items():
        vals = [_weighted(_terms(TROT, np.zeros(3), **dict(dict(obs=_obs()), **kw)))[name] for kw in kws]
        assert vals[0] == pytest.approx(0.0, abs=1e-9) and vals[0] > vals[1] > vals[2], (name, vals)
    assert _weighted(_terms(TROT, np.zeros(3), _obs(), tau_sq=4.0))["torque"] == pytest.approx(-48 * 1e-4)
    assert _weighted(_terms(TROT, np.zeros(3), _obs(), action=0.5))["action_rate"] == pytest.approx(-0.03)


def test_step_reward_is_clipped_at_zero():
    """legged_gym's only_positive_rewards: a living step never pays less than the crash step (0)."""
    terms = dict(lin_vel=1.0, ang_vel=1.0, contact=1.0, height=0.0, swing=0.0, torque=0.0, action_rate=0.0,
                 orientation=0.0)
    w = ppo.RewardWeights()
    assert float(ppo.step_reward(w, terms, False)[0]) == pytest.approx(2.0)
    assert float(ppo.step_reward(w, terms, True)[0]) == 0.0
    bad = dict(terms, lin_vel=0.5, ang_vel=0.5, contact=0.25, orientation=0.2)  # 0.875 - 1.0 < 0
    reward, metrics = ppo.step_reward(w, bad, False)
    assert sum(float(v) for v in metrics.values()) == pytest.approx(-0.125) and float(reward) == 0.0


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
    # in the env: robot 1 tilted 1.4 rad ends its episode and restarts from a new draw; the others go
    # on, robot 2 tilted 0.85 rad with penalties above its positive terms, paid 0 (not less than a crash)
    s0 = first[0]
    qpos = s0.pipeline_state.qpos.at[1, 3:7].set(jnp.asarray(_quat_x(1.4), jnp.float32))
    qpos = qpos.at[2, 3:7].set(jnp.asarray(_quat_x(0.85), jnp.float32))
    s1 = wrapped[1](s0.replace(pipeline_state=s0.pipeline_state._replace(qpos=qpos)), jnp.zeros((N, 12)))
    np.testing.assert_array_equal(s1.done, [0.0, 1.0, 0.0])
    assert float(s1.reward[1]) == 0.0
    assert sum(float(v[2]) for v in s1.metrics.values()) < -0.5 and float(s1.reward[2]) == 0.0
    es0, es1 = s0.pipeline_state, s1.pipeline_state
    np.testing.assert_array_equal(es1.qpos[1], es0.qpos[0])  # back to the standing start
    assert not np.allclose(es1.theta[1], es0.theta[1]) and not np.allclose(es1.command[1], es0.command[1])
    np.testing.assert_array_equal(np.asarray(es1.theta)[[0, 2]], np.asarray(es0.theta)[[0, 2]])
    assert np.isfinite(np.asarray(s1.obs)).all()


def test_living_reward_is_never_negative(wrapped, first):
    s, step = first[1], wrapped[1]
    for i in range(5):
        assert np.all(np.asarray(s.reward) >= 0.0) and np.all(np.asarray(s.done) == 0)
        s = step(s, jax.random.uniform(jax.random.PRNGKey(10 + i), (N, 12), minval=-1.0, maxval=1.0))


def test_smoke_runs_have_their_own_default_folder():
    assert ppo.parse_args([])["out"] == "results/quadruped/ppo"
    assert ppo.parse_args(["--smoke"])["out"] == "results/quadruped/ppo_smoke"
    assert ppo.parse_args(["--smoke", "--out", "x"])["out"] == "x"


def test_ppo_smoke_params_and_config(env, smoke):
    out, initial = smoke
    ctrl = ppo.load_controller(out)
    leaves = jax.tree.leaves(ctrl.params)
    assert leaves and all(np.isfinite(np.asarray(x)).all() for x in leaves)
    assert ctrl.policy_hidden == (16, 16) and ctrl.ctrl_dt == pytest.approx(0.02)
    changed = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(initial[1]), jax.tree.leaves(ctrl.params[1]))]
    assert len(changed) == len(jax.tree.leaves(initial[1])) and any(changed)  # the policy was trained
    c = json.loads((out / "config.json").read_text())
    np.testing.assert_allclose(c["standing_pose"], env.standing_pose)
    np.testing.assert_allclose(ctrl.standing_pose, env.standing_pose)
    assert c["reward_weights"] == ppo.RewardWeights()._asdict() and c["value_hidden"] == [16, 16]
    assert (c["dt"], c["policy_decimation"], c["decimation"]) == (0.005, 4, 4)
    assert c["ppo"]["learning_rate"] == 3e-4 and c["ppo"]["batch_size"] == 4 and c["ppo"]["run_evals"] is False


def test_default_system_fingerprint_has_no_controller():
    """The controller hook leaves the default system's dataset spec and repr as they were."""
    sysm = make_system()
    spec = dataset.system_spec(sysm)
    assert "controller" not in spec and ", controller=" not in repr(sysm)
    fields = {f.name: getattr(sysm, f.name) for f in dataclasses.fields(sysm) if f.name != "controller"}
    expected = json.loads(json.dumps(fields, sort_keys=True, default=repr))
    tuning = type(sysm.tuning)  # its fields added later are left out at their defaults (tests/test_dataset.py)
    expected["tuning"] = [v for k, v in zip(tuning._fields, sysm.tuning) if k not in tuning._later_fields]
    assert spec == expected


def test_learned_controller_in_system(wrapped, smoke):
    """The controller has gait.controller's interface, and inside QuadrupedSystem it reproduces the
    environment's trajectory under the same (deterministic) policy."""
    ctrl = ppo.load_controller(smoke[0])
    q_des, cs = ctrl(jnp.asarray(TROT), jnp.array([0.5, 0.0, 0.0]), _obs(), ctrl.init_state())
    assert q_des.shape == (12,) and np.isfinite(np.asarray(q_des)).all()
    assert isinstance(cs, ppo.PolicyState) and float(cs.clock) == pytest.approx(0.06)
    with pytest.raises(ValueError):
        ctrl(jnp.asarray(TROT), jnp.zeros(3), _obs(), ctrl.init_state(), ctrl_dt=0.005)

    sysm = make_system(policy_decimation=4, controller=ctrl)
    assert isinstance(sysm.init_state(None, None, None).ctrl, ppo.PolicyState)
    with pytest.raises(ValueError, match="learned controller"):
        sysm.rollout(np.array([0.0, 1.0, 1.0, 0.2]), TROT, np.zeros(3), sysm.init_state(None, None, None), None, 4,
                     tuning=gait.Tuning())
    # a short, stable fingerprint: settings and parameter hash, no arrays
    again = make_system(policy_decimation=4, controller=ppo.load_controller(smoke[0]))
    assert repr(ctrl) == repr(again.controller) and len(repr(ctrl)) < 250 and "array" not in repr(sysm)
    assert dataset.system_spec(sysm)["controller"] == repr(ctrl) and repr(ctrl) in repr(sysm)
    assert dataset.make_fingerprint(sysm, 8, 4, 0) == dataset.make_fingerprint(again, 8, 4, 0)
    other = ppo.LearnedController(jax.tree.map(lambda x: x + 1e-3, ctrl.params), ctrl.standing_pose, ctrl.policy_hidden)
    assert repr(other) != repr(ctrl)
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
