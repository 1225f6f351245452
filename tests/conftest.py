import os
import sys

# one BLAS thread: small LAPACK calls (GP solves, Cholesky gradients) run 100x slower with thread contention
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# the suite is mostly compiling small programs: without LLVM's optimisation passes XLA compiles them
# faster than the optimised code runs slower (on a 2-core CPU, alone: tests/test_adapt.py 83 s -> 55 s,
# the quadruped and search tests 126 s -> 104 s, `make test` 857 s -> 578 s).  The pipeline and
# `make bench` keep XLA's default level.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_branin(tmp_path_factory):
    """A small Branin dataset and a briefly trained model, shared by the tests."""
    from occam_jax import dataset
    from occam_jax.model import ModelConfig
    from occam_jax.train import TrainConfig, fit_seeds
    from sims import get_system

    system = get_system("branin")
    root = tmp_path_factory.mktemp("branin")
    path = dataset.generate(system, root / "dataset", n_tasks=80, points_per_task=32, seed=0, chunk_tasks=40,
                            progress=False)
    data = dataset.load(path, system)
    cfg = TrainConfig(phase1_epochs=6, phase2_epochs=6, phase1_lr=1e-2, tasks_per_step=4, checkpoint_every=3,
                      val_fraction=0.1)
    mcfg = ModelConfig.for_system(system, hidden=(16, 16, 16), n_bases=5)
    [(model, phase1, log)] = fit_seeds(system, mcfg, cfg, data, [0], root / "ckpt", progress=False)
    return dict(system=system, data=data, model=model, phase1=phase1, log=log, cfg=cfg, root=root)
