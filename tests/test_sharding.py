"""Dataset generation, evaluation and a baseline's seed-split training give the same numbers on 1
and on 4 (forced CPU) devices, and a batched program split over the devices runs without a
cross-device step."""
import os
import subprocess
import sys
import textwrap

import numpy as np

SCRIPT = textwrap.dedent("""
    import sys, jax, jax.numpy as jnp, numpy as np
    sys.path.insert(0, {root!r})
    from sims import get_system
    from occam_jax import dataset
    from occam_jax.adapters import occam
    from occam_jax.evaluate import evaluate
    from occam_jax.model import ModelConfig, init_model
    from occam_jax.train import training_scalers
    from occam_jax.search import SearchConfig
    from occam_jax.sharding import replicate
    s = get_system("hartmann")
    data = dataset.load(dataset.generate(s, {out!r} + "/ds", 10, 8, seed=1, chunk_tasks=10, progress=False), s)
    sc = training_scalers(s, data, 0.2)
    m = init_model(ModelConfig.for_system(s, hidden=(8,), n_bases=3), sc, jax.random.PRNGKey(0))
    ad = occam(m, SearchConfig(n_samples=64, n_previous=4, beta0=0.5))
    params = s.params.sample_ood(jax.random.PRNGKey(2), (3,))
    ep = evaluate(s, ad, params, jnp.zeros((3, 0)), [0, 1, 2], 4, progress=False)
    # a vmapped while_loop with a row-dependent trip count: row n sums 0..n-1 = n (n - 1) / 2.  jit's
    # partitioner all-reduces the loop condition over the devices; per_device's program must not
    from jax.sharding import NamedSharding, PartitionSpec
    from occam_jax.sharding import AXIS, batch_mesh, map_sharded, per_device
    body = lambda c: (c[0] + 1, c[1] + c[0])
    count = jax.jit(jax.vmap(lambda n: jax.lax.while_loop(lambda c: c[0] < n, body, (0, 0))[1]))
    ns = np.arange(8, dtype=np.int32) * 3
    arg = jax.ShapeDtypeStruct((8,), jnp.int32, sharding=NamedSharding(batch_mesh(), PartitionSpec(AXIS)))
    hlo = lambda f: f.lower(arg).compile().as_text()
    # a baseline's seeds split over the devices (3 seeds: padded to 4 on four devices)
    from experiments.baselines import baselines, train_seeds
    from experiments.configs import get_config
    from occam_jax.train import prepare, raw_fields, split_tasks
    rep = baselines(get_config("hartmann", smoke=True), s)["reptile"]
    td, _ = split_tasks(prepare(s, {{k: jnp.asarray(v) for k, v in raw_fields(data).items()}}, sc), 0.2)
    rep_models, rep_losses = train_seeds(rep, [0, 1, 2], td, sc)
    placed = replicate(ad)  # a replicated tree passes through replicate again unmoved
    kept = all(a is b for a, b in zip(jax.tree.leaves(placed), jax.tree.leaves(replicate(placed))))
    np.savez({out!r} + "/out.npz", metrics=data["metrics"], gains=data["gains"], eval_gains=ep.gains,
             eval_reward=ep.reward, n=len(jax.devices()), kept=kept,
             on_all=all(len(x.sharding.device_set) == len(jax.devices()) for x in jax.tree.leaves(placed)),
             tri=map_sharded(count, ns), ns=ns, reduce_jit="all-reduce" in hlo(count),
             reduce_local="all-reduce" in hlo(per_device(count)),
             rewrapped=per_device(per_device(count)) is per_device(count), rep_losses=rep_losses,
             rep_params=np.concatenate([np.reshape(x, (3, -1)) for x in jax.tree.leaves(rep_models.params)], 1))
""")


def _start(tmp_path, devices):
    out = tmp_path / f"d{devices}"
    out.mkdir()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu")
    return out, subprocess.Popen([sys.executable, "-c", SCRIPT.format(root=root, out=str(out))], env=env)


def _result(out, proc):
    assert proc.wait(timeout=900) == 0
    return np.load(out / "out.npz")


def test_one_and_four_devices_agree(tmp_path):
    runs = [_start(tmp_path, 1), _start(tmp_path, 4)]  # both at once: each compiles on its own core
    one, four = (_result(*r) for r in runs)
    assert int(one["n"]) == 1 and int(four["n"]) == 4
    assert bool(four["kept"]) and bool(four["on_all"])
    for run in (one, four):
        np.testing.assert_array_equal(run["tri"], run["ns"] * (run["ns"] - 1) // 2)
    assert bool(four["reduce_jit"]) and not bool(four["reduce_local"]) and bool(four["rewrapped"])
    assert one["rep_params"].shape[0] == 3 and not np.allclose(one["rep_params"][0], one["rep_params"][1])
    for k in ("metrics", "gains", "eval_gains", "eval_reward", "rep_losses", "rep_params"):
        np.testing.assert_allclose(one[k], four[k], rtol=1e-5, atol=1e-6, err_msg=k)
