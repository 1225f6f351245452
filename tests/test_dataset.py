"""Dataset generation: right shapes and values, resumable chunks, clear errors."""
import numpy as np
import pytest

from occam_jax import dataset
from sims import get_system


def test_dataset_values_are_the_true_function(tiny_branin):
    system, data = tiny_branin["system"], tiny_branin["data"]
    f = system.evaluate(data["gains"], data["params"][:, None, :])
    np.testing.assert_allclose(data["metrics"][..., 0], f, rtol=1e-5)
    assert np.all(system.params.train.contains(data["params"]))
    assert np.all(system.gains.contains(data["gains"].reshape(-1, 2)))
    assert data["valid"].all()


def test_interrupted_generation_resumes_identically(tmp_path):
    system = get_system("hartmann")
    a = dataset.generate(system, tmp_path / "a", 30, 8, seed=3, chunk_tasks=10, progress=False)
    b_dir = tmp_path / "b"
    dataset.generate(system, b_dir, 30, 8, seed=3, chunk_tasks=10, progress=False)
    # simulate an interruption: the final file and one chunk are gone, another chunk is torn
    (b_dir / "dataset.npz").unlink()
    (b_dir / "dataset.json").unlink()
    (b_dir / "chunks" / "chunk_000010.npz").unlink()
    (b_dir / "chunks" / "chunk_000020.npz").write_bytes(b"torn")
    b = dataset.generate(system, b_dir, 30, 8, seed=3, chunk_tasks=10, progress=False)
    da, db = dataset.load(a, system), dataset.load(b, system)
    for k in dataset.FIELDS:
        np.testing.assert_array_equal(da[k], db[k])


def test_dataset_errors(tmp_path):
    system = get_system("branin")
    with pytest.raises(FileNotFoundError, match="make dataset"):
        dataset.load(tmp_path / "none", system)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="corrupt"):
        dataset.load(bad, system)
    path = dataset.generate(system, tmp_path / "d", 4, 4, seed=0, chunk_tasks=4, progress=False)
    with pytest.raises(ValueError, match="shape"):
        dataset.load(path, get_system("hartmann"))
    with pytest.raises(ValueError, match="different settings"):
        dataset.generate(system, tmp_path / "d", 5, 4, seed=0, chunk_tasks=4, progress=False)
