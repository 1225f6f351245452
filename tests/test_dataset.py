"""Dataset generation: true values, per-task keys, resumable chunks, fingerprints, healing, errors."""
import json

import jax
import numpy as np
import pytest

from occam_jax import dataset
from sims import get_system


def test_dataset_values_are_the_true_function(tmp_path):
    system = get_system("branin")
    data = dataset.load(dataset.generate(system, tmp_path / "d", 8, 4, seed=0, chunk_tasks=4, progress=False),
                        system)
    f = system.evaluate(data["gains"], data["params"][:, None, :])
    np.testing.assert_allclose(data["metrics"][..., 0], f, rtol=1e-5)
    assert np.all(system.params.train.contains(data["params"]))
    assert np.all(system.gains.contains(data["gains"].reshape(-1, 2)))
    assert data["valid"].all()


def test_task_i_draws_from_fold_in_of_the_seed_so_a_larger_dataset_extends_a_smaller(tmp_path):
    system = get_system("hartmann")
    small = dataset.load(dataset.generate(system, tmp_path / "s", 6, 4, seed=5, chunk_tasks=4, progress=False),
                         system)
    large = dataset.load(dataset.generate(system, tmp_path / "l", 12, 4, seed=5, chunk_tasks=4, progress=False),
                         system)
    for k in dataset.FIELDS:
        np.testing.assert_array_equal(large[k][:6], small[k], err_msg=k)
    # the documented key scheme, rebuilt by hand: theta_i from the first half of fold_in(PRNGKey(seed), i)
    for i in (0, 6, 11):
        k_theta = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(5), i))[0]
        np.testing.assert_array_equal(large["params"][i], np.asarray(system.params.sample_train(k_theta)))
    other = dataset.load(dataset.generate(system, tmp_path / "o", 6, 4, seed=6, chunk_tasks=4, progress=False),
                         system)
    assert not np.array_equal(other["params"], small["params"])


def test_interrupted_generation_resumes_identically(tmp_path):
    system = get_system("hartmann")
    a = dataset.generate(system, tmp_path / "a", 12, 4, seed=3, chunk_tasks=4, progress=False)
    b_dir = tmp_path / "b"
    dataset.generate(system, b_dir, 12, 4, seed=3, chunk_tasks=4, progress=False)
    # simulate an interruption: the final file and one chunk are gone, another chunk is torn
    (b_dir / "dataset.npz").unlink()
    (b_dir / "dataset.json").unlink()
    (b_dir / "chunks" / "chunk_000004.npz").unlink()
    (b_dir / "chunks" / "chunk_000008.npz").write_bytes(b"torn")
    b = dataset.generate(system, b_dir, 12, 4, seed=3, chunk_tasks=4, progress=False)
    da, db = dataset.load(a, system), dataset.load(b, system)
    for k in dataset.FIELDS:
        np.testing.assert_array_equal(da[k], db[k])


@pytest.mark.parametrize("recorded", [True, False])  # False: a chunks/meta.json written before the size was recorded
def test_a_resumed_run_keeps_the_chunk_size_its_folder_was_started_with(tmp_path, recorded):
    system = get_system("hartmann")
    ref = dataset.load(dataset.generate(system, tmp_path / "ref", 12, 4, seed=3, chunk_tasks=12, progress=False),
                       system)
    d = tmp_path / "d"
    dataset.generate(system, d, 12, 4, seed=3, chunk_tasks=4, progress=False)
    (d / "dataset.npz").unlink()  # interrupted before the last chunk and the merge
    (d / "dataset.json").unlink()
    (d / "chunks" / "chunk_000008.npz").unlink()
    if not recorded:
        meta = json.loads((d / "chunks" / "meta.json").read_text())
        del meta["chunk_tasks"]
        (d / "chunks" / "meta.json").write_text(json.dumps(meta))
    # resumed with another chunk size (a changed config): chunks 0 and 4 (4 tasks each) must not pass for chunks
    # of 8 tasks; the run finishes in the folder's size
    out = dataset.load(dataset.generate(system, d, 12, 4, seed=3, chunk_tasks=8, progress=False), system)
    for k in dataset.FIELDS:
        np.testing.assert_array_equal(out[k], ref[k], err_msg=k)


def test_a_chunk_with_the_wrong_tasks_is_refused_at_the_merge(tmp_path):
    system = get_system("branin")
    d = tmp_path / "d"
    dataset.generate(system, d, 8, 4, seed=0, chunk_tasks=4, progress=False)
    (d / "dataset.npz").unlink()
    (d / "dataset.json").unlink()
    chunk = d / "chunks" / "chunk_000004.npz"
    short = {k: v[:2] for k, v in np.load(chunk).items()}
    np.savez(chunk, **short)
    with pytest.raises(dataset.StaleOutputError, match="chunk_000004.npz holds 2 tasks where 4 belong"):
        dataset.generate(system, d, 8, 4, seed=0, chunk_tasks=4, progress=False)


def test_complete_npz_without_its_json_is_healed_from_the_chunks(tmp_path):
    system = get_system("branin")
    d = tmp_path / "d"
    path = dataset.generate(system, d, 8, 4, seed=0, chunk_tasks=4, progress=False)
    before = dataset.load(path, system)
    (d / "dataset.json").unlink()  # killed between writing dataset.npz and dataset.json
    assert dataset.generate(system, d, 8, 4, seed=0, chunk_tasks=4, progress=False) == path
    assert dataset.fingerprint(d) == dataset.make_fingerprint(system, 8, 4, 0)
    after = dataset.load(path, system)
    for k in dataset.FIELDS:
        np.testing.assert_array_equal(after[k], before[k])
    # without chunks there is nothing to tell what made the file: refuse, do not guess
    (d / "dataset.json").unlink()
    for f in (d / "chunks").iterdir():
        f.unlink()
    (d / "chunks").rmdir()
    with pytest.raises(dataset.StaleOutputError, match="--fresh"):
        dataset.generate(system, d, 8, 4, seed=0, chunk_tasks=4, progress=False)


def test_fingerprint_is_a_hash_of_system_options_sizes_and_seed(tmp_path):
    branin, hartmann = get_system("branin"), get_system("hartmann")
    base = dataset.make_fingerprint(hartmann, 12, 4, 0)
    variants = [dataset.make_fingerprint(branin, 12, 4, 0),
                dataset.make_fingerprint(get_system("hartmann", form="signed"), 12, 4, 0),
                dataset.make_fingerprint(hartmann, 13, 4, 0), dataset.make_fingerprint(hartmann, 12, 5, 0),
                dataset.make_fingerprint(hartmann, 12, 4, 1)]
    assert len({base, *variants}) == 6
    assert dataset.make_fingerprint(get_system("hartmann"), 12, 4, 0) == base  # a fresh but equal system
    path = dataset.generate(hartmann, tmp_path / "d", 12, 4, seed=0, chunk_tasks=4, progress=False)
    assert dataset.fingerprint(path) == dataset.fingerprint(tmp_path / "d") == base


def test_an_option_field_added_later_keeps_old_fingerprints_at_its_default():
    """The quadruped's Tuning gained ``swing_end_speed`` (0: the earlier controller bit for bit): at 0
    the spec and repr are those of a Tuning without it; any other value changes the fingerprint, as
    does any ordinary field's (the trot swing slope and the swing-leg reaction, whose defaults changed
    the rollouts)."""
    from sims.quadruped.gait import Tuning

    quadruped = get_system("quadruped")
    tuning = dataset.system_spec(quadruped)["tuning"]
    assert tuning == [v for k, v in zip(Tuning._fields, Tuning()) if k != "swing_end_speed"]
    assert "swing_end_speed=" not in repr(quadruped).replace("trot_swing_end_speed=", "")
    prints = {dataset.make_fingerprint(quadruped, 8, 4, 0)}
    for k in ("swing_end_speed", "trot_swing_end_speed", "m_swing"):
        other = get_system("quadruped", tuning=Tuning(**{k: 0.5}))
        n_kept = len(Tuning._fields) - (k != "swing_end_speed")  # swing_end_speed off its default is kept too
        assert f"{k}=0.5" in repr(other) and len(dataset.system_spec(other)["tuning"]) == n_kept
        prints.add(dataset.make_fingerprint(other, 8, 4, 0))
    assert len(prints) == 4


def test_stale_fingerprint_refuses_with_one_line_naming_folder_and_fix(tmp_path):
    system = get_system("branin")
    d = tmp_path / "d"
    dataset.generate(system, d, 4, 4, seed=0, chunk_tasks=4, progress=False)
    assert issubclass(dataset.StaleOutputError, ValueError)
    for kwargs in (dict(seed=1), dict(n_tasks=5), dict(points_per_task=5)):
        args = dict(n_tasks=4, points_per_task=4, seed=0) | kwargs
        with pytest.raises(dataset.StaleOutputError) as err:
            dataset.generate(system, d, chunk_tasks=4, progress=False, **args)
        msg = str(err.value)
        assert "\n" not in msg and str(d) in msg and "--fresh" in msg
    # chunks left by an interrupted run of other settings are not mixed into a new dataset
    (d / "dataset.npz").unlink()
    (d / "dataset.json").unlink()
    with pytest.raises(dataset.StaleOutputError, match="chunks"):
        dataset.generate(system, d, 4, 4, seed=1, chunk_tasks=4, progress=False)
    # a dataset recorded before fingerprints existed is stale too
    e = tmp_path / "e"
    dataset.generate(system, e, 4, 4, seed=0, chunk_tasks=4, progress=False)
    (e / "dataset.json").write_text(json.dumps(dict(system="branin", n_tasks=4, points_per_task=4, seed=0)))
    with pytest.raises(dataset.StaleOutputError, match="fingerprint"):
        dataset.fingerprint(e)
    with pytest.raises(dataset.StaleOutputError, match="--fresh"):
        dataset.generate(system, e, 4, 4, seed=0, chunk_tasks=4, progress=False)


def test_dataset_errors(tmp_path):
    system = get_system("branin")
    with pytest.raises(FileNotFoundError, match="make dataset"):
        dataset.load(tmp_path / "none", system)
    with pytest.raises(FileNotFoundError, match="dataset.json"):
        dataset.fingerprint(tmp_path / "none")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="corrupt"):
        dataset.load(bad, system)
    path = dataset.generate(system, tmp_path / "d", 4, 4, seed=0, chunk_tasks=4, progress=False)
    with pytest.raises(ValueError, match="shape"):
        dataset.load(path, get_system("hartmann"))
    with pytest.raises(ValueError, match=">= 1"):
        dataset.generate(system, tmp_path / "z", 0, 4, seed=0, progress=False)


@pytest.mark.slow  # two race-car compilations
def test_race_car_pooled_points_equal_the_plain_vmapped_recipe():
    """RaceCar.run_points (lanes refilled from a queue) = vmapping run_initial then run_segment,
    bit for bit, with the pool's 256 lanes against the recipe's 2,048 rows at once (so the
    result must not depend on the batch size either)."""
    system = get_system("racecar", bank_size=8, segment_length=30, task_dim=10, max_steps=300)
    n = 2048
    k = jax.random.split(jax.random.PRNGKey(0), 5)
    params = system.params.sample_train(k[0], (n,))
    tasks = jax.vmap(system.sample_task)(jax.random.split(k[1], n))
    states = jax.vmap(system.init_state)(params, tasks)
    g0, g1 = system.gains.sample(k[2], (n,)), system.gains.sample(k[3], (n,))
    keys = jax.random.split(k[4], n)
    args = (params, g0, g1, tasks, states, keys, keys)
    ref = jax.jit(lambda *a: dataset._run_points_vmapped(system, *a))(*args)
    pool = jax.jit(lambda *a: system.run_points(*a, lanes=256, block=16))(*args)
    for key in ("history", "task", "crashed", "metrics"):
        np.testing.assert_array_equal(np.asarray(pool[key]), np.asarray(ref[key]), err_msg=key)
    crashed = np.asarray(ref["crashed"])
    assert 0.05 < crashed.mean() < 0.95  # both outcomes occur, so segment ends of both kinds are covered
