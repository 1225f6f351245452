"""One experiment config per system, with the paper's numbers and a reason for every other one.

Paper numbers: network sizes and epochs (supp. Table 2), dataset size N=1500 x B=64 (supp.
section 3), parameter ranges (Tables 5-9, in ``sims/``), 20 out-of-distribution test vectors
and 10 seeds for the benchmarks (facts file section 3.9).  Everything else is our choice and
says why.
"""
from __future__ import annotations

import dataclasses

from occam_jax.search import SearchConfig
from occam_jax.train import TrainConfig


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    system: str
    system_options: tuple = ()  # (name, value) pairs passed to sims.get_system
    # dataset (supp. section 3: 1500 tasks x 64 points)
    n_tasks: int = 1500
    points_per_task: int = 64
    dataset_seed: int = 0
    chunk_tasks: int = 100  # one progress tick / resumable file per chunk
    # model (supp. Table 2)
    hidden: tuple[int, ...] = (16, 16, 16)
    n_bases: int = 5
    encoder_hidden: tuple[int, ...] = ()
    latent_dim: int = 0
    train: TrainConfig = TrainConfig()
    # evaluation
    n_test: int = 20
    test_seed: int = 1234  # fixed: every method sees the same test set
    seeds: tuple[int, ...] = tuple(range(10))
    n_trials: int = 20
    last_k: int = 5  # Table 10: "average value over the last 5 trials"
    search: SearchConfig = SearchConfig()
    n_replay: int = 0  # facts file hint: num_replay_steps = 0

    def model_sizes(self) -> dict:
        return dict(hidden=self.hidden, n_bases=self.n_bases, encoder_hidden=self.encoder_hidden,
                    latent_dim=self.latent_dim)

    def scaled(self, **changes) -> "ExperimentConfig":
        return dataclasses.replace(self, **changes)


# Shared benchmark search: 2048 uniform candidates (the original's num_search_samples hint)
# plus previous optima with 5 jittered copies each (sigma 0.03, the car runner's values).
# beta: optimistic start that decays to pure exploitation at the last trial (the paper does not
# give its schedule; 1.0 -> 0.0 over 20 trials was picked on in-distribution parameters, not the
# test set; see `make sensitivity`).
_BENCH_SEARCH = SearchConfig(n_samples=2048, n_previous=32, n_jitter=5, jitter_std=0.03, beta0=1.0, beta_step=-0.05)

CONFIGS = {
    "branin": ExperimentConfig(
        system="branin",
        hidden=(16, 16, 16),
        n_bases=5,
        # 8 tasks per Adam step at lr 1e-3 instead of one task per step at 1e-4: the same number of
        # task visits per epoch, 8x fewer sequential steps (the 2 s/epoch target).
        train=TrainConfig(phase1_epochs=50, phase2_epochs=45, phase1_lr=1e-3, phase2_lr=1e-3, tasks_per_step=8),
        search=_BENCH_SEARCH,
    ),
    "hartmann": ExperimentConfig(
        system="hartmann",
        hidden=(32, 32, 32),
        n_bases=15,
        train=TrainConfig(phase1_epochs=75, phase2_epochs=45, phase1_lr=1e-3, phase2_lr=1e-3, tasks_per_step=8),
        search=_BENCH_SEARCH,
    ),
}

# A tiny version of each config for the tests and the quick demo.
SMOKE = dict(n_tasks=64, points_per_task=32, chunk_tasks=32, n_test=4, seeds=(0, 1), n_trials=6, last_k=3,
             train=TrainConfig(phase1_epochs=4, phase2_epochs=4, checkpoint_every=2))


def get_config(system: str, smoke: bool = False) -> ExperimentConfig:
    if system not in CONFIGS:
        raise ValueError(f"no experiment config for system {system!r}; choose one of {sorted(CONFIGS)}")
    cfg = CONFIGS[system]
    return cfg.scaled(**SMOKE) if smoke else cfg
