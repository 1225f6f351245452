"""Two local CPU processes (jax.distributed, gloo collectives) give bit-identical numbers to one.

The script below makes a small dataset (``dataset.generate``: process 0 gathers and writes) and
runs a small evaluation-like sweep (``map_sharded`` with a replicated model: a tiny network
scores random candidate gains, the best is run on the system, for a few trials in a
``lax.scan``).  It runs once as one process and once as two processes started by
``experiments.launch``; every array must be equal bit for bit, on both processes.
"""
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = textwrap.dedent("""
    import sys
    import jax, jax.numpy as jnp, numpy as np
    from occam_jax import dataset, distributed
    from occam_jax.sharding import map_sharded
    from sims import get_system

    out = sys.argv[1]
    s = get_system("hartmann")
    path = dataset.generate(s, out + "/ds", 10, 4, seed=1, chunk_tasks=4, progress=False)
    data = dataset.load(path, s)

    def episode(w, row):  # a stand-in for one robot's evaluation: score candidates, run the best
        def trial(c, key):
            cand = jax.random.uniform(key, (64, s.n_gains))
            score = jnp.tanh(cand @ w["a"] + w["b"]) @ w["c"] + 0.1 * c
            g = s.gains.denormalise(cand[jnp.argmax(score)])
            m = s.run_segment(row["params"], g, None, None, key).metrics[0]
            return c + m, (g, m)
        return jax.lax.scan(trial, 0.0, jax.random.split(row["key"], 5))[1]

    kw = jax.random.split(jax.random.PRNGKey(0), 3)
    w = dict(a=np.asarray(jax.random.normal(kw[0], (s.n_gains, 8))), b=np.asarray(jax.random.normal(kw[1], (8,))),
             c=np.asarray(jax.random.normal(kw[2], (8,))))
    rows = dict(params=np.asarray(s.params.sample_ood(jax.random.PRNGKey(2), (7,))),
                key=np.asarray(jax.random.split(jax.random.PRNGKey(3), 7)))
    gains, metrics = map_sharded(jax.jit(jax.vmap(episode, in_axes=(None, 0))), rows, size=8, shared=w)
    np.savez(f"{out}/out_{jax.process_index()}.npz", eval_gains=gains, eval_metrics=metrics,
             processes=jax.process_count(), devices=jax.device_count(),
             **{"data_" + k: v for k, v in data.items()})
""")


def _run(tmp_path, name, processes):
    out = tmp_path / name
    out.mkdir()
    script = tmp_path / "script.py"
    script.write_text(SCRIPT)
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT, XLA_FLAGS="--xla_force_host_platform_device_count=1")
    cmd = ([sys.executable, str(script), str(out)] if processes == 1 else
           [sys.executable, "-m", "experiments.launch", "-n", str(processes), "--timeout", "300", "--", str(script),
            str(out)])
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return [dict(np.load(out / f"out_{i}.npz")) for i in range(processes)], out


@pytest.mark.slow  # three Python processes that each compile; `make test-dist` runs it
def test_two_processes_match_one_process_bit_for_bit(tmp_path):
    (one,), _ = _run(tmp_path, "one", 1)
    two, out = _run(tmp_path, "two", 2)
    assert int(one["processes"]) == 1 and int(one["devices"]) == 1
    for res in two:
        assert int(res["processes"]) == 2 and int(res["devices"]) == 2
        assert set(res) == set(one)
        for k in set(one) - {"processes", "devices"}:
            np.testing.assert_array_equal(res[k], one[k], err_msg=k)
    assert one["eval_gains"].shape == (7, 5, 6) and one["data_gains"].shape == (10, 4, 6)
    # process 0 wrote the dataset (3 chunks: 4 + 4 + 2 tasks) with its fingerprint
    from occam_jax import dataset
    from sims import get_system
    assert sorted(f.name for f in (out / "ds" / "chunks").glob("chunk_*.npz")) == [
        "chunk_000000.npz", "chunk_000004.npz", "chunk_000008.npz"]
    assert dataset.fingerprint(out / "ds") == dataset.make_fingerprint(get_system("hartmann"), 10, 4, 1)


def test_launcher_reports_a_failing_process_and_bad_settings(tmp_path):
    from experiments import launch
    from occam_jax import distributed

    bad = tmp_path / "bad.py"
    bad.write_text("import os, sys\nsys.exit(3 if os.environ['JAX_PROCESS_ID'] == '1' else 0)\n")
    assert launch.launch(2, [str(bad)], timeout_s=120) == 3
    assert launch.python_args(["dataset", "--system", "branin"]) == ["-m", "experiments.run", "dataset", "--system",
                                                                    "branin"]
    for kwargs, msg in ((dict(num_processes=0), "--num-processes"), (dict(num_processes=2, process_id=2), "--process-id"),
                        (dict(num_processes=2, process_id=0, coordinator=""), "--coordinator"),
                        (dict(num_processes=2, process_id=0, coordinator="nohost"), "host:port")):
        try:
            distributed.settings(**kwargs)
        except ValueError as err:
            assert msg in str(err)
        else:
            raise AssertionError(f"{kwargs} accepted")
    assert distributed.settings(1, 0, None) == (1, 0, None)


TRAIN_SCRIPT = textwrap.dedent("""
    import sys
    import jax, numpy as np
    from occam_jax import dataset
    from occam_jax.model import ModelConfig
    from occam_jax.train import TrainConfig, fit_seeds
    from sims import get_system

    out, interrupt = sys.argv[1], sys.argv[2] == "interrupt"
    s = get_system("branin")
    data = dataset.load(dataset.generate(s, out + "/ds", 40, 16, seed=1, chunk_tasks=40, progress=False), s)
    cfg = TrainConfig(phase1_epochs=2, phase2_epochs=2, checkpoint_every=2, tasks_per_step=4)
    mcfg = ModelConfig.for_system(s, hidden=(8, 8), n_bases=3)
    if interrupt:  # stop after phase 1, then resume from the checkpoint
        fit_seeds(s, mcfg, cfg, data, [0, 1, 2], out + "/ckpt", progress=False, until_epoch=2)
    res = fit_seeds(s, mcfg, cfg, data, [0, 1, 2], out + "/ckpt", progress=False)
    leaves = {f"seed{i}_{j}": np.asarray(x) for i, r in enumerate(res) for j, x in enumerate(jax.tree.leaves(r[0]))}
    np.savez(f"{out}/out_{jax.process_index()}.npz", processes=jax.process_count(), devices=jax.device_count(),
             **leaves)
""")


@pytest.mark.slow  # three Python processes that each compile training; `make test-dist` runs it
def test_seed_sharded_training_over_two_processes_matches_two_devices_of_one(tmp_path):
    """Three seeds, padded to four, two per device: the same per-device program either way."""
    script = tmp_path / "train.py"
    script.write_text(TRAIN_SCRIPT)

    def run(name, processes, devices, mode):
        out = tmp_path / name
        out.mkdir()
        env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT,
                   XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
        cmd = ([sys.executable, str(script), str(out), mode] if processes == 1 else
               [sys.executable, "-m", "experiments.launch", "-n", str(processes), "--timeout", "300", "--",
                str(script), str(out), mode])
        p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=400)
        assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
        return [dict(np.load(out / f"out_{i}.npz")) for i in range(processes)]

    (one,) = run("one", 1, 2, "straight")
    two = run("two", 2, 1, "interrupt")
    assert int(one["devices"]) == 2
    for res in two:
        assert int(res["processes"]) == 2 and int(res["devices"]) == 2 and set(res) == set(one)
        for k in set(one) - {"processes", "devices"}:
            np.testing.assert_array_equal(res[k], one[k], err_msg=k)
    assert not np.array_equal(one["seed0_0"], one["seed1_0"])  # the seeds did differ
