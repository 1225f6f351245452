"""The quadruped's model-predictive stance controller: the box-QP solver against exact solvers,
the condensed single-rigid-body problem against physics (friction pyramid, weight support),
and the gait clock's contact schedule against the gaits' phase offsets.  No MJX (fast)."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize as so

from sims.quadruped import GAITS, GAIT_NAMES
from sims.quadruped import go1, mpc
from sims.quadruped.gait import DURATION, Tuning, foot_phases, swing_path
from sims.quadruped.qp import kkt_residual, solve_dense


# --------------------------------------------------------------------------- the QP solver
@pytest.mark.parametrize("seed", range(4))
def test_box_qp_matches_nnls(seed):
    # min ||A x - b||^2 s.t. x >= 0: scipy's active-set NNLS is exact
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(30, 20)) * rng.uniform(0.1, 3.0, size=20)
    b = rng.normal(size=30)
    x_ref, _ = so.nnls(A, b)
    H, g = A.T @ A, -A.T @ b
    res = solve_dense(jnp.asarray(H, jnp.float32), jnp.asarray(g, jnp.float32), 0.0, jnp.inf, iters=300)
    assert (x_ref == 0).any() and (x_ref > 0).any()  # both active and free constraints
    np.testing.assert_allclose(np.asarray(res.x), x_ref, atol=1e-4 * max(1.0, np.abs(x_ref).max()))
    assert float(res.kkt) < 1e-4 * np.abs(g).max()
    assert (np.asarray(res.x) >= 0).all()


@pytest.mark.parametrize("seed", range(3))
def test_box_qp_two_sided_bounds_match_lbfgsb(seed):
    rng = np.random.default_rng(10 + seed)
    n = 12
    Q = rng.normal(size=(n, n))
    H = Q @ Q.T + 0.1 * np.eye(n)
    g = 3.0 * rng.normal(size=n)
    lo, hi = -rng.uniform(0.1, 1.0, n), rng.uniform(0.1, 1.0, n)
    ref = so.minimize(lambda x: 0.5 * x @ H @ x + g @ x, np.zeros(n), jac=lambda x: H @ x + g, method="L-BFGS-B",
                      bounds=list(zip(lo, hi)), options=dict(ftol=1e-15, gtol=1e-12, maxiter=10000))
    res = solve_dense(jnp.asarray(H, jnp.float32), jnp.asarray(g, jnp.float32), jnp.asarray(lo, jnp.float32),
                      jnp.asarray(hi, jnp.float32), iters=500)
    x = np.asarray(res.x)
    assert ((x >= lo - 1e-6) & (x <= hi + 1e-6)).all()
    np.testing.assert_allclose(x, ref.x, atol=1e-3)
    # the KKT (natural) residual of the reference is as small as ours: both are optima
    assert float(kkt_residual(jnp.asarray(H @ x + g), jnp.asarray(x), lo, hi)) < 1e-3


def test_box_qp_vmaps_and_jits():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(5, 8, 6))
    H = jnp.asarray(np.einsum("bmi,bmj->bij", A, A) + 0.1 * np.eye(6), jnp.float32)
    g = jnp.asarray(rng.normal(size=(5, 6)), jnp.float32)
    batched = jax.jit(jax.vmap(lambda h, q: solve_dense(h, q, 0.0, jnp.inf, iters=200).x))(H, g)
    for i in range(5):
        x_ref, _ = so.nnls(np.linalg.cholesky(np.asarray(H[i], np.float64)).T,
                           -np.linalg.solve(np.linalg.cholesky(np.asarray(H[i], np.float64)), np.asarray(g[i])))
        np.testing.assert_allclose(np.asarray(batched[i]), x_ref, atol=1e-4)


# --------------------------------------------------------------------------- the MPC problem
FEET = np.stack([go1.HIP_POS[:, 0], go1.SIDE * 0.1375, np.full(4, -(0.30 - go1.FOOT_RADIUS))], axis=1).astype(np.float32)


def _input(stance, phase, cmd=(0.0, 0.0, 0.0), rp=(0.0, 0.0), omega=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0)):
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return mpc.MPCInput(rp=f(rp), omega=f(omega), vel=f(vel), height=f(0.30), feet=f(FEET), stance=jnp.asarray(stance),
                      phase=f(phase), freq=f(3.0), touchdown=f(FEET[:, :2]), v_cmd=f(cmd[:2]), wz_cmd=f(cmd[2]),
                      h_des=f(0.30), offset=jnp.zeros(3))


@functools.partial(jax.jit, static_argnames=("iters",))
def _solve_jit(inp, duration, mu, iters):
    prob = mpc.build_problem(inp, Tuning().mpc_weights(), go1.TOTAL_MASS, mpc.srb_inertia(), mu, duration=duration)
    return prob, mpc.solve(prob, iters=iters)


def _solve(inp, duration=DURATION, iters=3000, mu=0.5):
    # the same call signature for every case: one compile (duration and mu traced)
    return _solve_jit(inp, jnp.float32(duration), jnp.float32(mu), iters)


def test_standing_forces_carry_the_weight():
    # all four feet down for the whole horizon (stance fraction 1), at rest on the reference:
    # the applied (first-step) forces sum to the weight, are vertical and (by symmetry) nearly
    # equal; so is the first half of the plan (a finite horizon without terminal cost lets
    # the last steps' forces, which hardly move the predicted states, relax)
    prob, sol = _solve(_input([True] * 4, [0.0] * 4), duration=1.0)
    f = np.asarray(mpc.forces_of(prob, sol.lam))  # (N, 4, 3)
    weight = go1.TOTAL_MASS * 9.81
    np.testing.assert_allclose(f[0, :, 2].sum(), weight, rtol=0.015)
    np.testing.assert_allclose(f[: len(f) // 2, :, 2].sum(axis=1), weight, rtol=0.03)
    assert np.abs(f[0, :, :2].sum(axis=0)).max() < 0.01 * weight
    np.testing.assert_allclose(f[0, :, 2], weight / 4, rtol=0.05)
    # ... and the planned trajectory stays near the reference (height within 2 cm)
    p_err, _ = mpc.predicted_errors(prob, sol.lam)
    assert float(jnp.abs(p_err[:, 2]).max()) < 0.02 and float(jnp.abs(p_err[:, 3:5]).max()) < 0.01


@pytest.mark.parametrize("case", ["trot_forward", "pace_forward", "bound_turn", "trot_rolled"])
def test_forces_in_friction_pyramid_and_zero_in_swing(case):
    gait = {"trot_forward": 1, "pace_forward": 3, "bound_turn": 2, "trot_rolled": 1}[case]
    ph = np.asarray(foot_phases(jnp.float32(0.1), jnp.asarray(GAITS[gait])))
    kw = {"trot_forward": dict(cmd=(1.0, 0.0, 0.0)), "pace_forward": dict(cmd=(0.5, 0.0, 0.0)),
          "bound_turn": dict(cmd=(0.5, 0.0, 1.0)), "trot_rolled": dict(rp=(0.2, -0.1), omega=(1.0, 0.5, 0.0))}[case]
    mu = 0.5
    prob, sol = _solve(_input(ph < DURATION, ph, **kw), mu=mu)
    f = np.asarray(mpc.forces_of(prob, sol.lam))
    # the contact schedule the plan used, rebuilt independently from the gait clock
    k = np.arange(f.shape[0])
    contact = np.mod(ph[None, :] + (k[:, None] + 0.5) / f.shape[0], 1.0) < DURATION
    contact[0] = ph < DURATION
    assert (f[..., 2] >= -1e-4).all()
    assert (np.abs(f[..., 0]) <= mu * f[..., 2] + 1e-3).all() and (np.abs(f[..., 1]) <= mu * f[..., 2] + 1e-3).all()
    np.testing.assert_array_equal(f[~contact], 0.0)
    assert f[contact][:, 2].max() > 10.0  # the stance feet do push
    assert float(sol.kkt) < 1e-3 * float(jnp.abs(mpc.linear_term(prob)).max())


def test_structured_hessian_matches_dense_qp():
    # the implicit mat-vec equals the explicit Hessian, and the solution is the dense QP's optimum
    ph = np.asarray(foot_phases(jnp.float32(0.3), jnp.asarray(GAITS[4])))
    prob, sol = _solve(_input(ph < DURATION, ph, cmd=(0.75, 0.0, 0.3)))
    H, g = jax.jit(mpc.dense_hessian)(prob)
    H = np.asarray(H, np.float64)
    np.testing.assert_allclose(H, H.T, atol=1e-6 * np.abs(H).max())
    assert np.linalg.eigvalsh(H).min() > 0  # the regulariser makes it strictly convex
    x = np.asarray(sol.lam).reshape(-1)
    grad = H @ x + np.asarray(g)
    hi = 250.0
    ref = so.minimize(lambda y: 0.5 * y @ H @ y + np.asarray(g) @ y, x * 0, jac=lambda y: H @ y + np.asarray(g),
                      method="L-BFGS-B", bounds=[(0.0, hi)] * x.size, options=dict(ftol=1e-16, gtol=1e-12, maxiter=20000))
    obj = lambda y: 0.5 * y @ H @ y + np.asarray(g) @ y  # noqa: E731
    assert obj(x) <= obj(ref.x) + 1e-6 * abs(obj(ref.x))
    assert float(kkt_residual(jnp.asarray(grad), jnp.asarray(x), 0.0, hi)) < 1e-3 * np.abs(np.asarray(g)).max()


def test_plan_corrects_attitude_in_the_right_direction():
    # rolled left side up (roll > 0) and pitched nose down (pitch > 0): the first-step moment of
    # the planned forces about the trunk is negative about x and y
    prob, sol = _solve(_input([True] * 4, [0.0] * 4, rp=(0.1, 0.1)), duration=1.0)
    f = np.asarray(sol.forces[0])
    tau = np.cross(FEET, f).sum(axis=0)
    assert tau[0] < -0.02 and tau[1] < -0.02


def test_rocking_reference_of_pace_is_the_free_rocking_about_its_support_line():
    # pace at rest, right feet (y = -0.1375) just touched down: with the weight on that line the
    # trunk's roll acceleration is -m g d / I_xx for the half cycle h, then +m g d / I_xx on the
    # left line; the periodic rocking is the parabola (alpha / 2) tau (tau - h) (right side down,
    # the same shape mirrored on the left line), its rate alpha (tau - h / 2); trot's diagonals
    # pass under the trunk and need none
    def reference_change(gait):
        ph = np.asarray(foot_phases(jnp.float32(0.0), jnp.asarray(GAITS[gait])))
        probs = [mpc.build_problem(_input(ph < DURATION, ph), Tuning().mpc_weights(), go1.TOTAL_MASS,
                                   mpc.srb_inertia(), 0.5, rock=rock) for rock in (0.0, 1.0)]
        return [np.asarray(probs[0].p_err - probs[1].p_err), np.asarray(probs[0].v_err - probs[1].v_err)]

    dp, dv = reference_change(3)
    n = dp.shape[0]
    dt, h = 1.0 / (3.0 * n), 0.5 / 3.0
    tau = dt * np.arange(1, n + 1)
    alpha = -go1.TOTAL_MASS * 9.81 * 0.1375 / mpc.srb_inertia()[0, 0]
    first = tau <= h + 1e-6
    u = np.where(first, tau, tau - h)
    sign = np.where(first, 1.0, -1.0)
    np.testing.assert_allclose(dp[:, 3], sign * 0.5 * alpha * u * (u - h), atol=0.01 * abs(alpha) * h**2)
    np.testing.assert_allclose(dv[:, 3], sign * alpha * (u - h / 2), atol=0.01 * abs(alpha) * h)
    assert dp[1, 3] > 0.3  # about 0.4 rad: the level trunk on a two-foot line is far from free
    assert np.abs(dp[:, [0, 1, 2, 5]]).max() == 0 and np.abs(dp[:, 4]).max() < 0.01 * np.abs(dp[:, 3]).max()
    dp, dv = reference_change(1)
    assert np.abs(dp).max() < 1e-6 and np.abs(dv).max() < 1e-5


# --------------------------------------------------------------------------- the gait clock
@pytest.mark.parametrize("gi", range(len(GAITS)))
def test_contact_schedule_matches_phase_offsets(gi):
    phase, offset, bound = GAITS[gi]
    clocks = np.arange(400) / 400.0
    ph = np.asarray(jax.vmap(lambda c: foot_phases(c, jnp.asarray(GAITS[gi])))(jnp.asarray(clocks)))  # (T, 4)
    stance = ph < DURATION
    # walk-these-ways offsets of FR, FL, RR, RL relative to the clock
    lag = np.array([offset, phase + offset + bound, phase, bound]) % 1.0
    for leg in range(4):
        np.testing.assert_array_equal(stance[:, leg], np.mod(clocks + lag[leg], 1.0) < 0.5)
        assert abs(stance[:, leg].mean() - DURATION) < 0.01
    same = lambda a, b: (stance[:, a] == stance[:, b]).all()  # noqa: E731
    anti = lambda a, b: (stance[:, a] != stance[:, b]).all()  # noqa: E731
    FR, FL, RR, RL = range(4)
    name = GAIT_NAMES[gi]
    if name == "pronk":
        assert same(FR, FL) and same(FR, RR) and same(FR, RL)
    elif name == "trot":
        assert same(FR, RL) and same(FL, RR) and anti(FR, FL)
    elif name == "bound":
        assert same(FR, FL) and same(RR, RL) and anti(FR, RR)
    elif name == "pace":
        assert same(FR, RR) and same(FL, RL) and anti(FR, FL)
    else:  # gallop (phase 0.25): the diagonals move together, a quarter cycle apart
        assert same(FR, RL) and same(FL, RR)
        assert abs((stance[:, FR] == stance[:, FL]).mean() - 0.5) < 0.01


# --------------------------------------------------------------------------- the WLS option
def test_wls_standing_forces_carry_the_weight_inside_the_cone():
    # the one-step balance controller, trot (every moment of the cycle has a foot down), level and
    # at rest at the desired height: the vertical forces sum to the nominal weight with no net
    # horizontal force or moment; with a velocity error the horizontal forces stay inside the cone
    from sims.quadruped.gait import Obs, wls_forces

    wls = jax.jit(wls_forces)

    obs = Obs(height=jnp.float32(0.30), quat=jnp.array([1.0, 0.0, 0.0, 0.0]), lin_vel=jnp.zeros(3),
              ang_vel=jnp.zeros(3), q=jnp.zeros(12), qd=jnp.zeros(12))
    eye, feet, tn = jnp.eye(3), jnp.asarray(FEET), Tuning()
    f = np.asarray(wls(jnp.asarray(GAITS[1]), 0.30, obs, eye, eye, feet, jnp.ones(4, bool), jnp.zeros(2), 0.0,
                       jnp.zeros(3), tn))
    weight = go1.TOTAL_MASS * 9.81
    np.testing.assert_allclose(f[:, 2].sum(), weight, rtol=1e-3)
    assert np.abs(f[:, :2].sum(axis=0)).max() < 1e-3 * weight
    assert np.abs(np.cross(FEET, f).sum(axis=0)).max() < 1e-3 * weight * 0.1
    f = np.asarray(wls(jnp.asarray(GAITS[1]), 0.30, obs, eye, eye, feet, jnp.array([True, False, False, True]),
                       jnp.array([-3.0, 2.0]), 1.0, jnp.zeros(3), tn))
    assert (f[:, 2] >= 0).all() and (f[[1, 2]] == 0).all()
    assert (np.linalg.norm(f[:, :2], axis=1) <= tn.mu_assumed * f[:, 2] * (1 + 1e-5) + 1e-4).all()
    assert np.linalg.norm(f[:, :2], axis=1).max() > 1.0  # the velocity error is pushed against


# --------------------------------------------------------------------------- the swing path
def test_swing_path_joins_liftoff_and_foothold_with_the_requested_end_slopes():
    rng = np.random.default_rng(0)
    lift, td, slope = (jnp.asarray(rng.normal(size=(4, 2)), jnp.float32) for _ in range(3))
    path = lambda s, m: swing_path(lift, td, jnp.full((4, 1), s), m)  # noqa: E731
    np.testing.assert_allclose(path(0.0, slope), lift, atol=1e-6)
    np.testing.assert_allclose(path(1.0, slope), td, atol=1e-6)
    d_ds = jax.jacfwd(path)  # (4, 2) derivative along s
    np.testing.assert_allclose(d_ds(0.0, slope), slope, atol=1e-5)
    np.testing.assert_allclose(d_ds(1.0, slope), slope, atol=1e-5)
    s = 0.3
    np.testing.assert_allclose(path(s, jnp.zeros_like(slope)), lift + (td - lift) * (3 * s**2 - 2 * s**3), atol=1e-6)


def test_trot_swing_end_speed_shapes_the_trot_swing_only():
    """``trot_swing_end_speed`` adds to ``swing_end_speed`` for the trot gait and leaves the others'."""
    from sims.quadruped.gait import Obs, controller, init_ctrl_state

    obs = Obs(height=jnp.float32(0.3), quat=jnp.array([1.0, 0.0, 0.0, 0.0]), lin_vel=jnp.zeros(3),
              ang_vel=jnp.zeros(3), q=jnp.asarray(go1.DEFAULT_Q), qd=jnp.zeros(12))
    freq, dt = 3.0, 0.02
    # FR (offset 0 in pronk and trot) a quarter into its swing after this step, where the end slopes act
    clock = DURATION + 0.25 * (1.0 - DURATION) - dt * freq
    cs = init_ctrl_state(go1.HIP_POS[:, :2])._replace(clock=jnp.float32(clock), stance=jnp.zeros(4, bool))
    step = jax.jit(lambda b, tn: controller(b, jnp.array([1.0, 0.0, 0.0]), obs, cs, dt, tn, "wls")[0][:3])

    def fr_target(gait, **tuning):
        triple = jnp.asarray(GAITS[GAIT_NAMES.index(gait)])
        b = jnp.concatenate([jnp.array([0.0, freq]), triple, jnp.array([0.08, 0.275])])
        return np.asarray(step(b, Tuning(**tuning)))

    for gait in ("trot", "pronk"):
        smooth = dict(trot_swing_end_speed=0.0)
        default, both, trot_only = (fr_target(gait, **t) for t in (smooth, dict(smooth, swing_end_speed=1.0),
                                                                    dict(trot_swing_end_speed=1.0)))
        assert not np.allclose(default, both, atol=1e-4)  # the slope moves the swing target
        np.testing.assert_array_equal(trot_only, both if gait == "trot" else default)


# --------------------------------------------------------------------------- the swing legs' reaction
def test_swing_reaction_is_minus_the_rate_of_the_legs_momentum_along_the_planned_paths():
    """Each foot moves at -u in stance and along :func:`swing_path` (steady-state step u T_stance) in
    swing: the moments are -k d/dt (v_y, -v_x) of those velocities (autodiff of the path), they cancel
    over a whole gait cycle, and feet that stay in stance over a step add none."""
    freq, n, k = 3.0, 10, 0.2
    rng = np.random.default_rng(0)
    phase = jnp.asarray(rng.uniform(0, 1, 4), jnp.float32)
    u = jnp.asarray(rng.normal(size=(4, 2)), jnp.float32)
    slope = jnp.asarray(0.1 * rng.normal(size=(4, 2)), jnp.float32)
    moments = np.asarray(mpc.swing_reaction(phase, freq, u, slope, k, n=n, duration=DURATION))
    dt = 1.0 / (freq * n)
    step = u * (DURATION / freq)

    def v_rel(t):  # (4, 2) foot velocity relative to the trunk at time t
        ph = jnp.mod(phase + t * freq, 1.0)
        s = lambda tt: (jnp.mod(phase + tt * freq, 1.0) - DURATION) / (1.0 - DURATION)  # noqa: E731
        pos = lambda tt: swing_path(-step / 2, step / 2, s(tt)[:, None], slope)  # noqa: E731
        return jnp.where((ph >= DURATION)[:, None], jax.jacfwd(pos)(t), -u)

    v = np.stack([np.asarray(v_rel(jnp.float32(j * dt))) for j in range(n + 1)]).sum(1)  # (N+1, 2)
    a = np.diff(v, axis=0) / dt
    np.testing.assert_allclose(moments, -k * np.stack([a[:, 1], -a[:, 0], 0 * a[:, 0]], 1), rtol=1e-3, atol=1e-2)
    np.testing.assert_allclose(moments.sum(0) * dt, 0.0, atol=1e-4)  # a periodic motion: no net impulse
    # all four feet down from phase 0 to 0.5: the steps before the lift-off carry no moment
    standing = np.asarray(mpc.swing_reaction(jnp.zeros(4), freq, u, slope, k, n=n, duration=DURATION))
    np.testing.assert_allclose(standing[:4], 0.0, atol=1e-4)
    assert np.abs(standing[4:]).max() > 1.0


def test_swing_reaction_sign_matches_mujocos_leg_momentum():
    """A foot moving sideways at v (trunk at rest) gives the legs a roll angular momentum +k v about
    the whole robot's centre of mass in MuJoCo (k > 0, the order of the default ``m_swing``); so
    speeding the feet up sideways takes it from the trunk: the modelled roll moment is negative."""
    import mujoco

    from sims.quadruped.gait import leg_fk, leg_ik

    m = go1.mj_model()
    d = mujoco.MjData(m)
    i = 0
    foot = np.array([go1.HIP_POS[i, 0], go1.SIDE[i] * 0.1375, -(0.30 - go1.FOOT_RADIUS)])
    q = np.asarray(leg_ik(jnp.asarray(foot - go1.HIP_POS[i]), float(go1.SIDE[i])))
    d.qpos[:7] = [0.0, 0.0, 0.30, 1.0, 0.0, 0.0, 0.0]
    d.qpos[7 + 3 * i:10 + 3 * i] = q
    J = np.asarray(jax.jacfwd(lambda qq: leg_fk(qq, float(go1.SIDE[i])))(jnp.asarray(q)))
    d.qvel[6 + 3 * i:9 + 3 * i] = np.linalg.solve(J, [0.0, 1.0, 0.0])  # the foot at 1 m/s sideways
    mujoco.mj_forward(m, d)
    mujoco.mj_subtreeVel(m, d)
    k_roll = float(d.subtree_angmom[1][0])
    assert 0.5 * Tuning().m_swing < k_roll < 2.0 * Tuning().m_swing
    # all four feet leave stance together and speed up sideways (+y): the trunk's roll moment is < 0
    u = jnp.tile(jnp.array([[0.0, 0.5]], jnp.float32), (4, 1))
    moments = mpc.swing_reaction(jnp.full(4, DURATION + 0.01), 3.0, u, jnp.zeros((4, 2)), k_roll, n=10)
    assert float(moments[0, 0]) < 0.0 and abs(float(moments[0, 1])) < 1e-6


def test_known_moments_enter_the_free_response_as_a_double_integral():
    """A constant known roll moment M over the horizon moves the predicted roll at step end t by
    (I^-1 M)_x t^2 / 2 and the roll rate by (I^-1 M)_x t, the forces unchanged."""
    inp = _input(np.ones(4, bool), np.zeros(4))
    inertia = mpc.srb_inertia()
    M = np.array([2.0, 0.0, 0.0], np.float32)
    args = (inp, Tuning().mpc_weights(), go1.TOTAL_MASS, inertia, 0.6)
    plain = mpc.build_problem(*args)
    pushed = mpc.build_problem(*args, moments=jnp.tile(jnp.asarray(M), (mpc.HORIZON, 1)))
    alpha = np.linalg.solve(inertia, M)
    t = (np.arange(mpc.HORIZON) + 1.0) * float(plain.dt)
    d_angle, d_rate = np.asarray(pushed.p_err - plain.p_err)[:, 3:], np.asarray(pushed.v_err - plain.v_err)[:, 3:]
    np.testing.assert_allclose(d_angle, 0.5 * np.outer(t**2, alpha), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(d_rate, np.outer(t, alpha), rtol=1e-4, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(pushed.me), np.asarray(plain.me))
