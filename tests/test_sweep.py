"""The sweep command: its rows are the runs `evaluate` gives one by one, the grid is exactly the
requested values, bad input gets one-line errors, and a finished sweep is not recomputed."""
import csv
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import sweep
from occam_jax.adapters import nominal, occam
from occam_jax.evaluate import evaluate
from occam_jax.model import ModelConfig, Scalers, init_model
from occam_jax.search import SearchConfig
from occam_jax.system import Box, Context, ParamSpace, Segment, System


@dataclasses.dataclass(frozen=True)
class TaskSystem(System):
    """err = (g - theta * phi - task)^2; a robot with theta > 0.9 crashes on its third segment."""

    def init_state(self, params, task, key):
        return jnp.zeros((), jnp.int32)

    def run_segment(self, params, gains, task, state, key):
        crashed = (state == 2) & (params[0] > 0.9)
        err = (gains[0] - params[0] * params[1] - task[0]) ** 2 + 0.01 * jax.random.uniform(key)
        m = jnp.stack([err, 1.0 - crashed.astype(jnp.float32)])
        ctx = Context(jnp.full((2, 1), err), task)
        return Segment(m, ctx, state + 1, crashed)


SYSTEM = TaskSystem(
    name="toy", params=ParamSpace(("theta", "phi"), Box((0.3, 0.8), (0.7, 1.2)), Box((0.0, 0.5), (1.0, 1.5))),
    gain_names=("g",), gains=Box((0.0,), (2.0,)), nominal_gains=(0.5,), metric_names=("err", "survived"),
    invert_metrics=(True, False), cost_weights=(1.0, 0.0), survival_metric=1, history_length=2,
    history_names=("err",), task_dim=1)
SCALERS = Scalers(jnp.zeros(1), jnp.full(1, 2.0), jnp.zeros(2), jnp.ones(2), jnp.zeros(1), jnp.ones(1),
                  jnp.zeros(()), jnp.ones(()))


def test_sweep_rows_equal_the_runs_done_one_by_one(tmp_path):
    model = init_model(ModelConfig.for_system(SYSTEM, hidden=(8,), n_bases=3, encoder_hidden=(4,), latent_dim=2),
                       SCALERS, jax.random.PRNGKey(0))
    methods = {"OCCAM": sweep.MethodSpec(occam(model, SearchConfig(n_samples=16, n_previous=4)), SYSTEM, "m1"),
               "Nominal": sweep.MethodSpec(nominal(SYSTEM), SYSTEM, "m2", adaptive=False)}
    axes = [sweep.parse_axis("theta=0.5:1.0:3", SYSTEM.params.names), sweep.parse_axis("phi=0.6,1.4", ("theta", "phi"))]
    base = np.array([0.5, 1.0])
    tasks = jnp.asarray([[0.0], [0.3]])
    seeds, T, last_k = [0, 7], 4, 2
    # 12 rows in chunks of 5 rows (chunk_runs 10 / 2 seeds): 5 + 5 + 2 (padded), resumable under tmp_path
    res = sweep.run_sweep(SYSTEM, axes, base, tasks, [0, 1], seeds, T, methods, last_k, chunk_runs=10, out=tmp_path,
                          progress=False)
    assert all(n == 3 for n in res.computed.values())
    n = sweep.write_runs_csv(res, tmp_path / "runs.csv")
    with open(tmp_path / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    assert n == len(rows) == 2 * 6 * 2 * 2
    got = {(r["method"], float(r["theta"]), float(r["phi"]), int(r["task"]), int(r["seed"])): r for r in rows}
    crashes = 0
    for name, m in methods.items():
        for theta in (0.5, 0.75, 1.0):
            for phi in (0.6, 1.4):
                for k in range(2):
                    for seed in seeds:
                        ep = evaluate(SYSTEM, m.adapter, np.array([[theta, phi]], np.float32), tasks[k:k + 1],
                                      [seed], T, progress=False)
                        r = got[name, theta, phi, k, seed]
                        alive = ep.alive[0, 0] & ~ep.crashed[0, 0]
                        final = np.where(alive, ep.reward[0, 0], 0.0)[-last_k:].mean()
                        crashed = bool(ep.crashed[0, 0].any())
                        last = int(ep.alive[0, 0].sum()) - 1
                        assert crashed == (theta > 0.9) and int(r["crashed"]) == crashed
                        crashes += crashed
                        np.testing.assert_allclose(float(r["final_reward"]), final, rtol=1e-5, atol=1e-6)
                        np.testing.assert_allclose(float(r["gain:g"]), ep.gains[0, 0, last, 0], rtol=1e-5)
                        np.testing.assert_allclose(float(r["metric:err"]), ep.metrics[0, 0, last, 0], rtol=1e-5,
                                                   atol=1e-7)
    assert crashes == 2 * 2 * 2 * 2  # theta = 1.0: every phi, task, seed and method
    # resumed: nothing is recomputed, the same numbers come back
    again = sweep.run_sweep(SYSTEM, axes, base, tasks, [0, 1], seeds, T, methods, last_k, chunk_runs=10, out=tmp_path,
                            progress=False)
    assert all(n == 0 for n in again.computed.values())
    np.testing.assert_array_equal(again.episodes["OCCAM"].gains, res.episodes["OCCAM"].gains)


def test_grid_enumerates_exactly_the_requested_values():
    names = ("mass", "Ixx", "Iyy", "friction")
    log = sweep.parse_axis("mass=0.02:0.1:16:log", names)
    np.testing.assert_allclose(log.values, 0.02 * 5.0 ** (np.arange(16) / 15), rtol=1e-12)
    assert log.log and log.values[0] == 0.02 and log.values[-1] == 0.1
    lin = sweep.parse_axis("friction=200:500:32", names)
    np.testing.assert_allclose(lin.values, 200 + np.arange(32) * 300 / 31, rtol=1e-12)
    tied = sweep.parse_axis("Ixx+Iyy=1e-5,2e-5,4e-5", names)
    assert tied.indices == (1, 2) and tied.values == (1e-5, 2e-5, 4e-5)
    base = np.array([0.03, 1.4e-5, 1.5e-5, 400.0])
    points, values = sweep.grid([log, tied], base)
    assert points.shape == (48, 4) and values.shape == (48, 2)
    # first axis slowest; every combination once; tied parameters equal; unswept ones at base
    assert {tuple(v) for v in values} == {(m, i) for m in log.values for i in tied.values}
    np.testing.assert_array_equal(values[:3, 0], log.values[0])
    np.testing.assert_allclose(points[:, 0], np.repeat(log.values, 3), rtol=1e-6)
    np.testing.assert_array_equal(points[:, 1], points[:, 2])
    np.testing.assert_allclose(points[:, 1], np.tile(tied.values, 16), rtol=1e-6)
    np.testing.assert_array_equal(points[:, 3], np.float32(400.0))


@pytest.mark.parametrize("spec, message", [
    ("mass", "expected NAME=LO:HI:N"),
    ("mass=1:2", "expected NAME=LO:HI:N"),
    ("mass=1:2:3:cubic", "expected NAME=LO:HI:N"),
    ("mass=1:2:x", "whole number"),
    ("mass=1:2:0", "whole number"),
    ("mass=a:2:3", "'a' is not a number"),
    ("mass=2:1:3", "LO 2 > HI 1"),
    ("mass=0:1:3:log", "log range needs LO > 0"),
    ("mass=1,,2", "'' is not a number"),
    ("weight=1:2:3", "unknown parameter 'weight'; valid parameters: mass, Ixx"),
])
def test_malformed_or_unknown_ranges_get_one_line_errors(spec, message):
    with pytest.raises(sweep.SweepError, match=message) as err:
        sweep.parse_axis(spec, ("mass", "Ixx"))
    assert "\n" not in str(err.value)


def test_ranges_outside_the_full_box_are_refused_unless_allowed():
    axis = sweep.parse_axis("theta=0.5:1.2:3", SYSTEM.params.names)
    base = np.array([0.5, 1.0])
    with pytest.raises(sweep.SweepError, match=r"theta = 0.5..1.2 lies outside the system's full box \[0, 1\]; "
                                               "pass --allow-outside"):
        sweep.check_box([axis], base, SYSTEM.params)
    (warning,) = sweep.check_box([axis], base, SYSTEM.params, allow_outside=True)
    assert warning.startswith("warning:") and "[0, 1]" in warning
    with pytest.raises(sweep.SweepError, match=r"--base: phi = 2 lies outside"):
        sweep.check_box([sweep.parse_axis("theta=0:1:5", ("theta", "phi"))], np.array([0.5, 2.0]), SYSTEM.params)
    assert sweep.check_box([sweep.parse_axis("theta=0:1:5", ("theta", "phi"))], base, SYSTEM.params) == []


def _cli(capsys, *args):
    rc = sweep.main(["--system", "branin", "--no-progress", *args])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize("args, message", [
    (["--param", "z=1:2:3"], "unknown parameter 'z'; valid parameters: a, b, c, r, s, t"),
    (["--param", "a=0.5:1.5"], "expected NAME=LO:HI:N"),
    (["--param", "a=0.1:1.5:3"], "outside the system's full box [0.5, 1.5]"),
    (["--param", "a=0.5:1.5:1000", "--param", "b=0.1:0.15:1000"], "GiB (limit 4 GiB); use fewer values or raise "
                                                                  "--max-gb"),
    (["--param", "a=0.5:1.5:3", "--methods", "Magic"], "unknown method(s) ['Magic']"),
    (["--param", "a=0.5:1.5:3", "--base", "q=1"], "unknown parameter 'q'"),
])
def test_cli_bad_input_is_one_line(capsys, tmp_path, args, message):
    rc, _, err = _cli(capsys, "--results", str(tmp_path), *args)
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err


def test_cli_sweep_writes_its_outputs_and_resumes(capsys, tmp_path, monkeypatch):
    from sims import get_system
    from sims.benchmarks import branin

    args = ["--results", str(tmp_path), "--param", "a=0.4:1.5:3", "--allow-outside", "--methods", "Nominal",
            "--trials", "2", "--eval-seeds", "0,1", "--tasks", "0:2", "--name", "demo"]
    rc, out, err = _cli(capsys, *args)
    assert rc == 0, err
    assert "warning:" in err and "[0.5, 1.5]" in err
    folder = tmp_path / "branin" / "sweeps" / "demo"
    with open(folder / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * 2 * 2
    # the fixed gains' reward is the closed-form Branin value under the reporting normaliser
    system = get_system("branin")
    (mu,), (sd,) = system.normaliser
    for r in rows:
        theta = np.asarray(system.nominal_params, np.float64).copy()
        theta[0] = float(r["a"])
        f = float(branin(np.asarray(system.nominal_gains), theta))
        np.testing.assert_allclose(float(r["final_reward"]), -(f - mu) / sd, rtol=1e-4)
        np.testing.assert_allclose(float(r["metric:f"]), f, rtol=1e-5)
    assert (folder / "summary.md").read_text().count("\n| ") == 3 + 1
    assert (folder / "reward_vs_a.png").exists()

    def no_evaluation(*a, **k):
        raise AssertionError("a finished sweep was recomputed")

    monkeypatch.setattr(sweep, "evaluate", no_evaluation)
    rc, out, err = _cli(capsys, *args)
    assert rc == 0, err and "0 chunk(s) computed" in out
    rc, out, err = _cli(capsys, *[a if a != "0,1" else "0,1,2" for a in args])
    assert rc == 2 and "other settings (seeds)" in err and "--fresh" in err
