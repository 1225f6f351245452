"""Meta-training as one seed-vmapped program: learning, seed batching, exact resume, fingerprints.

One small Branin set-up is shared by every test; ``make_train`` caches its programs, and the
driver runs the very program ``vmap(train)`` compiled, so the file compiles the single-seed and
the three-seed program once each.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from occam_jax import checkpoint, dataset
from occam_jax.model import ModelConfig, fit_scalers, reset_priors
from occam_jax.system import Box, System
from occam_jax.train import (TrainConfig, batch_loss, fit_seeds, make_run_epochs, make_train, n_validation_tasks,
                             prepare, schedule, split_tasks, trainable, training_scalers, validation_losses)
from sims import get_system

SEEDS = (0, 1, 2)
CFG = TrainConfig(phase1_epochs=6, phase2_epochs=6, phase1_lr=1e-2, tasks_per_step=4, checkpoint_every=3,
                  val_fraction=0.1)


def branin_raw(n_tasks=80, points=32, seed=0):
    """A Branin meta-dataset built here from the function itself (same fields as ``dataset.load``)."""
    system = get_system("branin")
    rng = np.random.default_rng(seed)
    lo, hi = (np.asarray(b, np.float32) for b in (system.params.train.low, system.params.train.high))
    theta = (lo + (hi - lo) * rng.random((n_tasks, 6))).astype(np.float32)
    g_lo, g_hi = (np.asarray(b, np.float32) for b in (system.gains.low, system.gains.high))
    gains = (g_lo + (g_hi - g_lo) * rng.random((n_tasks, points, 2))).astype(np.float32)
    a, b, c, r, s, t = (theta[:, None, i] for i in range(6))
    x1, x2 = gains[..., 0], gains[..., 1]
    f = a * (x2 - b * x1**2 + c * x1 - r) ** 2 + s * (1 - t) * np.cos(x1) + s
    return dict(params=theta, gains=gains, metrics=f[..., None].astype(np.float32),
                history=np.zeros((n_tasks, points, 0, 0), np.float32), task=np.zeros((n_tasks, points, 0), np.float32),
                valid=np.ones((n_tasks, points), bool))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    system = get_system("branin")
    root = tmp_path_factory.mktemp("train")
    raw = branin_raw()
    dataset.validate(raw, system)
    model_cfg = ModelConfig.for_system(system, hidden=(16, 16, 16), n_bases=5)
    trainer = make_train(CFG, model_cfg, system)
    keys = jnp.stack([jax.random.PRNGKey(s) for s in SEEDS])
    vmapped = jax.vmap(trainer.train, in_axes=(0, None))(keys, raw)
    singles = [trainer.train(k, raw) for k in keys]
    driver = fit_seeds(system, model_cfg, CFG, raw, SEEDS, root / "ckpt_full", fingerprint="fp", progress=False)
    _, data = trainer.start(keys[0], raw)
    return dict(system=system, raw=raw, model_cfg=model_cfg, trainer=trainer, keys=keys, vmapped=vmapped,
                singles=singles, driver=driver, data=data, root=root)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _seed(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


# ---------------------------------------------------------------------------------------
def test_training_reduces_validation_loss(setup):
    res, val = setup["singles"][0], setup["data"].val
    ok = np.asarray(val.valid)
    before = np.mean(np.asarray(val.y)[ok] ** 2)  # an untrained model's shared weights are 0: it predicts 0
    after_phase1 = validation_losses(res.phase1_model, val)
    assert float(after_phase1["phase1_mse"]) < 0.8 * before
    # the phase-2 (filter-then-predict) loss ends below the phase-1 model's under the same filter
    log = res.log
    end_p1 = int(np.flatnonzero(np.asarray(log.phase) == 1)[-1])
    assert float(log.filter_mse[-1]) < float(log.filter_mse[end_p1])
    # per-task adaptation explains a task's unseen points better than one shared weight vector
    v = validation_losses(res.model, val)
    assert float(v["filter_unseen_mse"]) < float(v["phase1_mse"])


def test_the_log_holds_every_chunk_and_epoch(setup):
    log = setup["singles"][0].log
    assert np.asarray(log.epoch).tolist() == [c.end for c in schedule(CFG)] == [3, 6, 9, 12]
    assert np.asarray(log.phase).tolist() == [1, 1, 2, 2]
    assert np.all(np.isfinite(np.asarray(log.epoch_loss))) and log.epoch_loss.shape == (12,)
    np.testing.assert_array_equal(np.asarray(log.train_loss), np.asarray(log.epoch_loss)[[2, 5, 8, 11]])


def _rel(a, b):
    return np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12)


def test_vmapped_seeds_equal_separate_trainings(setup):
    """Equal up to float32 rounding: batched kernels sum in another order and training amplifies
    that (tight over the first epochs, up to ~1e-2 after 216 Adam steps)."""
    vm, singles = setup["vmapped"], setup["singles"]
    for i, one in enumerate(singles):
        mine = _seed(vm, i)
        np.testing.assert_allclose(np.asarray(mine.log.epoch_loss)[:2], np.asarray(one.log.epoch_loss)[:2], rtol=1e-5)
        for k in ("epoch_loss", "train_loss", "phase1_mse", "filter_mse", "filter_unseen_mse"):
            np.testing.assert_allclose(np.asarray(getattr(mine.log, k)), np.asarray(getattr(one.log, k)), rtol=5e-2)
        for a, b in zip(_leaves((mine.model, mine.phase1_model)), _leaves((one.model, one.phase1_model))):
            assert _rel(a, b) < 5e-2
    # seeds differ by far more than those tolerances (else the test above could not fail)
    for a, b in zip(_leaves(singles[0].model.params), _leaves(singles[1].model.params)):
        assert _rel(a, b) > 0.2
    assert abs(float(singles[0].log.epoch_loss[0]) / float(singles[1].log.epoch_loss[0]) - 1) > 1e-3


def test_chunked_driver_runs_the_program_of_vmap_train(setup):
    """The driver calls the compiled program of ``vmap(train)`` chunk by chunk: identical results."""
    for i, (model, phase1, log) in enumerate(setup["driver"]):
        one = setup["vmapped"]
        for a, b in zip(_leaves((model, phase1)), _leaves(_seed((one.model, one.phase1_model), i))):
            np.testing.assert_array_equal(a, b)
        assert [r["epoch"] for r in log] == [3, 6, 9, 12]
        np.testing.assert_allclose([r["filter_mse"] for r in log], np.asarray(one.log.filter_mse[i]), rtol=1e-4)


def test_phase_switch_resets_priors_and_keeps_the_phase1_model(setup):
    res = setup["singles"][0]
    p1 = res.phase1_model
    B = setup["model_cfg"].n_bases
    # phase 2 does not touch the shared weights; it starts its prior mean from them
    np.testing.assert_array_equal(np.asarray(res.model.last_layer), np.asarray(p1.last_layer))
    np.testing.assert_array_equal(np.asarray(p1.prior_chol), np.eye(B))  # phase 1 never trains the prior
    assert not np.allclose(np.asarray(res.model.prior_chol), np.eye(B))  # phase 2 does


# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("stop", [3, 6, 9])  # inside phase 1, at the switch, inside phase 2
def test_interrupted_training_resumes_bit_identically(setup, tmp_path, stop):
    s = setup
    ckpt = tmp_path / "ckpt"
    part = fit_seeds(s["system"], s["model_cfg"], CFG, s["raw"], SEEDS, ckpt, "fp", progress=False, until_epoch=stop)
    assert [r["epoch"] for r in part[0][2]] == [e for e in (3, 6, 9, 12) if e <= stop]
    resumed = fit_seeds(s["system"], s["model_cfg"], CFG, s["raw"], SEEDS, ckpt, "fp", progress=False)
    for (m, p, log), (m2, p2, log2) in zip(s["driver"], resumed):
        assert log == log2
        for a, b in zip(_leaves((m, p)), _leaves((m2, p2))):
            np.testing.assert_array_equal(a, b)


def test_stale_checkpoint_refuses_to_resume(setup, tmp_path):
    s = setup
    ckpt = tmp_path / "ckpt"
    fit_seeds(s["system"], s["model_cfg"], CFG, s["raw"], SEEDS, ckpt, "fp-A", progress=False, until_epoch=3)
    with pytest.raises(checkpoint.StaleOutputError, match=r"ckpt.*--fresh"):
        fit_seeds(s["system"], s["model_cfg"], CFG, s["raw"], SEEDS, ckpt, "fp-B", progress=False)
    with pytest.raises(checkpoint.StaleOutputError, match="--fresh"):  # other seeds, same fingerprint
        fit_seeds(s["system"], s["model_cfg"], CFG, s["raw"], (0, 1), ckpt, "fp-A", progress=False)
    assert issubclass(checkpoint.StaleOutputError, ValueError)


def test_corrupt_checkpoint_gives_a_clear_error(setup, tmp_path):
    s = setup
    ckpt = tmp_path / "ckpt"
    fit_seeds(s["system"], s["model_cfg"], CFG, s["raw"], SEEDS, ckpt, "fp", progress=False, until_epoch=3)
    for f in (ckpt / "3" / "state").rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"ckpt/3 is corrupt") as err:
        fit_seeds(s["system"], s["model_cfg"], CFG, s["raw"], SEEDS, ckpt, "fp", progress=False)
    assert "\n" not in str(err.value)


# ---------------------------------------------------------------------------------------
def test_scalers_match_the_reference_fit_on_valid_training_points(setup):
    system, raw = setup["system"], setup["raw"]
    n = raw["valid"].shape[0] - n_validation_tasks(raw["valid"].shape[0], CFG.val_fraction)
    ok = raw["valid"][:n]
    ref = jax.jit(fit_scalers, static_argnums=0)(system, system.invert(raw["metrics"][:n][ok]),
                                                 raw["history"][:n][ok], raw["task"][:n][ok])
    got = _scalers(system, raw, CFG.val_fraction)
    for a, b in zip(_leaves(got), _leaves(ref)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


_scalers = jax.jit(training_scalers, static_argnums=(0, 2))

TOY = System(name="toy", gain_names=("a", "b"), gains=Box((0.0, -1.0), (2.0, 1.0)), metric_names=("m", "n"),
             invert_metrics=(True, False), history_length=3, history_names=("h1", "h2"), task_dim=2)


def _toy_raw(seed, n_tasks=20, points=8):
    rng = np.random.default_rng(seed)
    f32 = lambda x: x.astype(np.float32)  # noqa: E731
    raw = dict(gains=f32(2 * rng.random((n_tasks, points, 2))), metrics=f32(np.exp(rng.normal(size=(n_tasks, points, 2)))),
               history=f32(rng.normal(size=(n_tasks, points, 3, 2))), task=f32(rng.normal(size=(n_tasks, points, 2))),
               valid=rng.random((n_tasks, points)) < 0.7)
    raw["metrics"][~raw["valid"]] = np.nan  # invalid points carry NaNs; they must not matter
    return raw


def test_scalers_ignore_validation_tasks_and_invalid_points():
    raw = _toy_raw(0)
    n_val = n_validation_tasks(20, 0.25)
    wild = {k: v.copy() for k, v in raw.items()}
    for k in ("metrics", "history", "task"):
        wild[k][-n_val:] = wild[k][-n_val:] * 1e6 + 1e3
    wild["valid"][-n_val:] = True
    bad = ~raw["valid"][:-n_val]
    wild["history"][:-n_val][bad] = 1e9  # invalid training points: anything
    a, b = _scalers(TOY, raw, 0.25), _scalers(TOY, wild, 0.25)
    for x, y in zip(_leaves(a), _leaves(b)):
        np.testing.assert_array_equal(x, y)
    # the reference: statistics of the valid training points only
    ok = raw["valid"][:-n_val]
    m = np.asarray(TOY.invert(raw["metrics"][:-n_val][ok]))
    np.testing.assert_allclose(np.asarray(a.metric_mean), m.mean(0), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(a.metric_std), m.std(0), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(a.history_max), raw["history"][:-n_val][ok].max((0, 1)), rtol=1e-6)
    np.testing.assert_allclose(float(a.task_min), raw["task"][:-n_val][ok].min(), rtol=1e-6)


def test_validation_tasks_never_change_the_trained_model(setup):
    raw, trainer = setup["raw"], setup["trainer"]
    n_val = n_validation_tasks(raw["valid"].shape[0], CFG.val_fraction)
    wild = dict(raw)
    wild["metrics"] = raw["metrics"].copy()
    wild["metrics"][-n_val:] = wild["metrics"][-n_val:] * 50.0 + 7.0
    res = trainer.train(setup["keys"][0], wild)
    base = setup["singles"][0]
    for a, b in zip(_leaves((base.model, base.phase1_model)), _leaves((res.model, res.phase1_model))):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(np.asarray(res.log.filter_mse), np.asarray(base.log.filter_mse))  # they did validate


# ---------------------------------------------------------------------------------------
def test_nll_loss_option_trains(setup):
    """Phase 2 with the ALPaCA NLL lowers the held-out predictive NLL below its start (the reset priors)."""
    data = setup["data"]
    cfg = dataclasses.replace(CFG, phase2_loss="nll")
    opt = optax.adam(cfg.phase2_lr)
    start = reset_priors(setup["singles"][0].phase1_model)
    model, _, _, losses = make_run_epochs(2, cfg, opt)(start, opt.init(trainable(start, 2)), jax.random.PRNGKey(0),
                                                       data.train, n_epochs=3)
    nll = jax.jit(batch_loss(2, "nll"))
    key = jax.random.PRNGKey(0)
    before = float(nll(trainable(start, 2), start, data.val, key))
    after = float(nll(trainable(model, 2), model, data.val, key))
    assert np.isfinite(after) and after < before
    assert np.all(np.isfinite(np.asarray(model.Q())))


def test_config_errors_are_clear():
    with pytest.raises(ValueError, match="phase2_loss"):
        TrainConfig(phase2_loss="huber")
    with pytest.raises(ValueError, match="epochs"):
        TrainConfig(phase1_epochs=0, phase2_epochs=0)
    with pytest.raises(ValueError, match="checkpoint_every"):
        TrainConfig(checkpoint_every=0)
    assert [tuple(c[1:]) for c in schedule(TrainConfig(phase1_epochs=5, phase2_epochs=3, checkpoint_every=2))] == [
        (1, 0, 2), (1, 2, 2), (1, 4, 1), (2, 5, 2), (2, 7, 1)]


def test_prepare_and_split_keep_their_meaning(setup):
    """TrainData of the driver = prepare + split_tasks with its scalers (what the baselines build on)."""
    system, raw, data = setup["system"], setup["raw"], setup["data"]
    train, val = split_tasks(jax.jit(prepare, static_argnums=0)(system, raw, data.scalers), CFG.val_fraction)
    for a, b in zip(_leaves((train, val)), _leaves((data.train, data.val))):
        np.testing.assert_array_equal(a, b)
    assert val.n_tasks == n_validation_tasks(80, CFG.val_fraction) == 8
