"""Meta-training reduces validation loss; checkpoints round-trip and resume exactly."""
import jax
import numpy as np
import pytest

from occam_jax import checkpoint
from occam_jax.model import reset_priors
from occam_jax.train import TrainConfig, batch_loss, fit, task_phi, trainable, validation_losses


def test_training_reduces_validation_loss(tiny_branin):
    before = validation_losses(tiny_branin["model0"], tiny_branin["val"])
    after_phase1 = validation_losses(tiny_branin["phase1"], tiny_branin["val"])
    assert float(after_phase1["phase1_mse"]) < 0.8 * float(before["phase1_mse"])
    # the phase-2 (filter-then-predict) loss ends below the phase-1 model's under the same filter
    log = tiny_branin["log"]
    p1_end = [r for r in log if r["phase"] == 1][-1]["filter_mse"]
    assert log[-1]["filter_mse"] < p1_end


def test_filter_on_seen_points_beats_shared_weights(tiny_branin):
    """Per-task adaptation must explain unseen points of a task better than one shared weight."""
    v = validation_losses(tiny_branin["model"], tiny_branin["val"])
    assert float(v["filter_unseen_mse"]) < float(v["phase1_mse"])


def test_save_load_round_trip_is_bit_identical(tiny_branin, tmp_path):
    model = tiny_branin["model"]
    path = checkpoint.save_model(tmp_path / "m", model)
    loaded = checkpoint.load_model(path)
    v = tiny_branin["val"]
    a = task_phi(model, v.gains[0], v.task[0], v.history[0])
    b = task_phi(loaded, v.gains[0], v.task[0], v.history[0])
    np.testing.assert_array_equal(a, b)
    for x, y in zip(jax.tree.leaves(model), jax.tree.leaves(loaded)):
        np.testing.assert_array_equal(x, y)
    assert loaded.config == model.config


def test_missing_and_corrupt_checkpoints_raise_clear_errors(tiny_branin, tmp_path):
    with pytest.raises(FileNotFoundError, match="no OCCAM model"):
        checkpoint.load_model(tmp_path / "nowhere")
    path = checkpoint.save_model(tmp_path / "m", tiny_branin["model"])
    (path / "model.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        checkpoint.load_model(path)
    path = checkpoint.save_model(tmp_path / "m2", tiny_branin["model"])
    for f in (path / "arrays").rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt"):
        checkpoint.load_model(path)


@pytest.mark.parametrize("stop", [2, 3])  # at the phase-1/phase-2 boundary, and inside phase 2
def test_interrupted_training_resumes_to_the_same_model(tiny_branin, tmp_path, stop):
    t = tiny_branin
    cfg = TrainConfig(phase1_epochs=2, phase2_epochs=2, checkpoint_every=1)
    full, full_p1, _ = fit(t["model0"], t["train"], t["val"], cfg, ckpt_dir=tmp_path / "a", progress=False)
    fit(t["model0"], t["train"], t["val"], cfg, ckpt_dir=tmp_path / "b", progress=False, until_epoch=stop)
    resumed, resumed_p1, log = fit(t["model0"], t["train"], t["val"], cfg, ckpt_dir=tmp_path / "b",
                                   progress=False)
    assert [r["epoch"] for r in log] == [1, 2, 3, 4]
    for a, b in ((full, resumed), (full_p1, resumed_p1)):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)


def test_nll_loss_option_trains(tiny_branin, tmp_path):
    t = tiny_branin
    cfg = TrainConfig(phase1_epochs=2, phase2_epochs=2, phase2_loss="nll", checkpoint_every=2)
    model, phase1, log = fit(t["model0"], t["train"], t["val"], cfg, progress=False)
    # phase 2 lowers the predictive NLL of held-out tasks below its starting point (the reset priors)
    nll = batch_loss(2, "nll")
    key = jax.random.PRNGKey(0)
    start = reset_priors(phase1)
    before = float(nll(trainable(start, 2), start, t["val"], key))
    after = float(nll(trainable(model, 2), model, t["val"], key))
    assert np.isfinite(after) and after < before
    assert np.all(np.isfinite(np.asarray(model.Q())))
    with pytest.raises(ValueError, match="phase2_loss"):
        TrainConfig(phase2_loss="huber")
