"""Orbax checkpoints: exact round trips, fingerprints that refuse stale output, one-line errors."""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from occam_jax import checkpoint
from occam_jax.model import ModelConfig, Scalers, init_model
from occam_jax.train import trainable


def _random_like(tree, seed):
    """Random arrays shaped like ``tree``'s leaves (ints and floats), so a round trip has something to lose."""
    rng = np.random.default_rng(seed)

    def fill(x):
        if np.issubdtype(x.dtype, np.integer):
            return jnp.asarray(rng.integers(0, 1000, x.shape), x.dtype)
        return jnp.asarray(rng.normal(size=x.shape), x.dtype)

    return jax.tree.map(fill, tree)


def _model(seed=0, history=True):
    cfg = ModelConfig(gain_dim=2, n_metrics=2, hidden=(8,), n_bases=3, history_length=2 if history else 0,
                      history_dim=3 if history else 0, task_dim=1, encoder_hidden=(4,), latent_dim=2 if history else 0,
                      cost_weights=(1.0, -1.0), invert_metrics=(True, False))
    D = cfg.history_dim
    z = lambda *s: jnp.zeros(s)  # noqa: E731
    shapes = jax.eval_shape(lambda: init_model(cfg, Scalers(z(2), z(2), z(2), z(2), z(D), z(D), z(), z()),
                                               jax.random.PRNGKey(0)))
    return _random_like(shapes, seed)


def _state(seed=0):
    """A vmapped-shaped train state: models, an Adam state, keys, counters, zero-size leaves (Branin-like)."""
    m = _model(seed, history=False)
    opt = jax.eval_shape(lambda: optax.adam(1e-3).init(trainable(m, 1)))
    one = dict(model=m, opt=opt, key=jax.ShapeDtypeStruct((2,), jnp.uint32), epoch=jax.ShapeDtypeStruct((), jnp.int32))
    stacked = jax.tree.map(lambda x: jax.ShapeDtypeStruct((2,) + tuple(x.shape), x.dtype), one)
    return _random_like(stacked, seed)


def _assert_same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) and jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(la, lb):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_training_state_round_trips_exactly(tmp_path):
    state = _state(1)
    template = _state(2)
    with checkpoint.TrainingCheckpoints(tmp_path / "ck") as ck:
        assert ck.latest() is None
        ck.save(3, state, dict(epoch=3, fingerprint="abc"))
        got, meta = ck.restore(template, expect=dict(fingerprint="abc"))
    assert meta["epoch"] == 3
    _assert_same(got, state)


def test_keeps_the_latest_steps_only(tmp_path):
    with checkpoint.TrainingCheckpoints(tmp_path / "ck", max_to_keep=2) as ck:
        for step in (1, 2, 3):
            ck.save(step, _state(step), dict(epoch=step))
        assert ck.latest() == 3
        assert ck.read_meta()["epoch"] == 3
    assert sorted(p.name for p in (tmp_path / "ck").iterdir() if p.name.isdigit()) == ["2", "3"]


def test_stale_training_checkpoint_raises_naming_folder_and_fix(tmp_path):
    with checkpoint.TrainingCheckpoints(tmp_path / "ck") as ck:
        ck.save(1, _state(), dict(epoch=1, fingerprint="old"))
        with pytest.raises(checkpoint.StaleOutputError) as err:
            ck.restore(_state(), expect=dict(fingerprint="new"))
    msg = str(err.value)
    assert str(tmp_path / "ck") in msg and "--fresh" in msg and "\n" not in msg
    with checkpoint.TrainingCheckpoints(tmp_path / "nofp") as ck:  # made before fingerprints: stale too
        ck.save(1, _state(), dict(epoch=1))
        with pytest.raises(checkpoint.StaleOutputError):
            ck.restore(_state(), expect=dict(fingerprint="new"))


def test_corrupt_training_checkpoint_is_a_one_line_error(tmp_path):
    with checkpoint.TrainingCheckpoints(tmp_path / "ck") as ck:
        ck.save(1, _state(), dict(epoch=1, fingerprint="f"))
    for f in (tmp_path / "ck" / "1").rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"\x00garbage")
    with checkpoint.TrainingCheckpoints(tmp_path / "ck") as ck:
        with pytest.raises(ValueError, match="corrupt") as err:
            ck.restore(_state(), expect=dict(fingerprint="f"))
    assert str(tmp_path / "ck" / "1") in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ValueError, match="is a file"):
        (tmp_path / "file").write_text("x")
        checkpoint.TrainingCheckpoints(tmp_path / "file")


@pytest.mark.parametrize("history", [True, False])
def test_model_round_trip_is_bit_identical_and_keeps_its_fingerprint(tmp_path, history):
    model = _model(3, history)
    path = checkpoint.save_model(tmp_path / "m", model, extra=dict(note="x"), fingerprint="f123")
    loaded = checkpoint.load_model(path)
    _assert_same(loaded, model)
    assert loaded.config == model.config
    assert checkpoint.model_fingerprint(path) == "f123"
    assert checkpoint.model_info(path)["extra"] == dict(note="x")
    _assert_same(checkpoint.load_model(path, fingerprint="f123"), model)
    with pytest.raises(checkpoint.StaleOutputError, match="--fresh"):
        checkpoint.load_model(path, fingerprint="other")


def test_missing_and_corrupt_models_raise_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no OCCAM model"):
        checkpoint.load_model(tmp_path / "nowhere")
    path = checkpoint.save_model(tmp_path / "m", _model())
    (path / "model.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        checkpoint.load_model(path)
    path = checkpoint.save_model(tmp_path / "m2", _model())
    for f in (path / "arrays").rglob("*"):
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt") as err:
        checkpoint.load_model(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    path = checkpoint.save_model(tmp_path / "m3", _model())
    import shutil

    shutil.rmtree(path / "arrays")
    with pytest.raises(ValueError, match="corrupt or incomplete"):
        checkpoint.load_model(path)


def test_loaded_model_holds_jax_arrays(tmp_path):
    path = checkpoint.save_model(tmp_path / "m", _model(4))
    assert all(isinstance(x, jax.Array) for x in jax.tree.leaves(checkpoint.load_model(path)))


def test_baseline_models_round_trip_through_their_templates(tmp_path):
    """Reptile and F-PACOH models (static configs, arrays through orbax) come back exactly, rebuilt
    from a shape-only template; a stale fingerprint, a missing folder and a corrupt file are refused."""
    from experiments.baselines import baselines, template
    from experiments.configs import get_config
    from sims import get_system

    system = get_system("branin")
    found = baselines(get_config("branin", smoke=True), system)
    assert set(found) == {"reptile", "fpacoh"}
    for name, b in found.items():
        model = _random_like(template(b, system), seed=3)
        checkpoint.save_tree(tmp_path / name, model, fingerprint="fp-1")
        back = checkpoint.load_tree(tmp_path / name, template(b, system), fingerprint="fp-1")
        assert type(back) is type(model)
        for a, c in zip(jax.tree.leaves(model), jax.tree.leaves(back)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
        with pytest.raises(checkpoint.StaleOutputError, match="--fresh"):
            checkpoint.load_tree(tmp_path / name, template(b, system), fingerprint="fp-2")
    with pytest.raises(FileNotFoundError, match="tree.json"):
        checkpoint.load_tree(tmp_path / "nothing", template(found["reptile"], system))
    (tmp_path / "reptile" / "tree.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        checkpoint.load_tree(tmp_path / "reptile", template(found["reptile"], system))
    with pytest.raises(ValueError, match="holds a"):  # an F-PACOH folder read as a Reptile model
        checkpoint.load_tree(tmp_path / "fpacoh", template(found["reptile"], system))


def test_robots_get_reptile_but_not_f_pacoh():
    from experiments.baselines import baselines
    from experiments.configs import get_config
    from sims import get_system

    assert set(baselines(get_config("racecar"), get_system("racecar"))) == {"reptile"}
