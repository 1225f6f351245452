"""One experiment config per system, with the paper's numbers and a reason for every other one.

Paper numbers: network sizes and epochs (supp. Table 2), dataset size N=1500 x B=64 (supp.
section 3), parameter ranges (Tables 5-9, in ``sims/``), 20 out-of-distribution test vectors
and 10 seeds for the benchmarks (the authors' evaluation code).  Everything else is our choice and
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
    test_set: str = "ood"  # the system's evaluation set (System.test_set): "ood", "in_distribution", ...
    train_seeds: tuple[int, ...] = (0,)  # one model per training seed, trained in one vmapped program
    seeds: tuple[int, ...] = tuple(range(10))
    n_trials: int = 20
    last_k: int = 5  # Table 10: "average value over the last 5 trials"
    search: SearchConfig = SearchConfig()
    n_replay: int = 0  # the authors' default: no replay steps
    warm_start: bool = False  # OCCAM runs the nominal gains at trial 0, then searches (as adapt_gains users do)
    # robot reports
    x_per_trial: float = 1.0  # x-axis unit of one trial in the reward curves
    x_label: str = "trial"
    embed_param: int = 0  # which parameter colours the weight embedding (supp. Fig. 6)
    extras: tuple[str, ...] = ()  # extra experiments run by the eval stage (e.g. "mass_drop")
    smoke_system_options: tuple = ()  # system options for the --smoke run (e.g. a faster backend)
    # baselines: (field, value) overrides of ReptileConfig.for_system / FPACOHConfig.for_system
    reptile: tuple = ()
    fpacoh: tuple = ()
    # (row, beta0, beta_last): a table row whose search runs its own linear beta schedule over n_trials
    row_beta: tuple = ()
    # phase-2 loss of the model that the OCCAM rows (OCCAM, its search variants, context-only) run:
    # "mse" (the paper's, `train` -> models/seed_k/model) or "nll" (`train-nll` -> model_nll); the other
    # loss's model, when trained, is the row `loss_variant_row()`
    occam_loss: str = "mse"

    def model_sizes(self) -> dict:
        return dict(hidden=self.hidden, n_bases=self.n_bases, encoder_hidden=self.encoder_hidden,
                    latent_dim=self.latent_dim)

    def scaled(self, **changes) -> "ExperimentConfig":
        return dataclasses.replace(self, **changes)

    def with_search(self, search: SearchConfig) -> "ExperimentConfig":
        """This config with ``search`` for every row: the rows' own schedules (``row_beta``) are dropped,
        so a validation grid over one method's schedule evaluates the schedule it names."""
        return dataclasses.replace(self, search=search, row_beta=())

    def search_for(self, row: str) -> SearchConfig:
        """The search of table row ``row``: the config's, with the row's own beta schedule if it has one."""
        for name, beta0, beta_last in self.row_beta:
            if name == row:
                return dataclasses.replace(self.search, **linear_beta(beta0, beta_last, self.n_trials))
        return self.search

    def occam_model(self) -> str:
        """The model folder name of the OCCAM rows."""
        return model_kind(self.occam_loss)

    def loss_variant(self) -> str:
        """The phase-2 loss that is not OCCAM's: its model is the row ``loss_variant_row()``."""
        return "nll" if self.occam_loss == "mse" else "mse"

    def loss_variant_row(self) -> str:
        return f"OCCAM ({self.loss_variant().upper()} loss)"


def model_kind(phase2_loss: str) -> str:
    """The model folder name of a training with ``phase2_loss``: ``model`` (MSE) or ``model_nll``."""
    if phase2_loss not in ("mse", "nll"):
        raise ValueError(f"phase-2 loss must be 'mse' or 'nll', got {phase2_loss!r}")
    return "model" if phase2_loss == "mse" else "model_nll"


# Benchmarks: beta schedule chosen by `python -m experiments.sensitivity` on in-distribution
# validation parameters (results/<system>/sensitivity.md): optimistic at trial 0, linearly to
# risk-averse at the last trial, so the last trials exploit what was learned.
_N_TRIALS = 20


def linear_beta(beta0: float, beta_last: float, n_trials: int = _N_TRIALS) -> dict:
    """The SearchConfig fields of the linear schedule from ``beta0`` at trial 0 to ``beta_last`` at the last trial."""
    return dict(beta0=beta0, beta_step=(beta_last - beta0) / max(n_trials - 1, 1))


# Search: 2048 uniform candidates (the original's num_search_samples hint) plus the previous
# optima with 5 jittered copies each (sigma 0.03, the car runner's values).
_SEARCH = dict(n_samples=2048, n_previous=32, n_jitter=5, jitter_std=0.03)

CONFIGS = {
    "branin": ExperimentConfig(
        system="branin",
        hidden=(16, 16, 16),
        n_bases=5,
        # 8 tasks per Adam step at lr 1e-3 instead of one task per step at 1e-4: the same number of
        # task visits per epoch, 8x fewer sequential steps (the 2 s/epoch target).
        train=TrainConfig(phase1_epochs=50, phase2_epochs=45, phase1_lr=1e-3, phase2_lr=1e-3, tasks_per_step=8),
        search=SearchConfig(**_SEARCH, **linear_beta(1.0, -1.0)),
    ),
    "hartmann": ExperimentConfig(
        system="hartmann",
        hidden=(32, 32, 32),
        n_bases=15,
        train=TrainConfig(phase1_epochs=75, phase2_epochs=45, phase1_lr=1e-3, phase2_lr=1e-3, tasks_per_step=8),
        search=SearchConfig(**_SEARCH, **linear_beta(0.5, 0.0)),
    ),
    "racecar": ExperimentConfig(
        system="racecar",
        # chunks of the default 100 tasks (6,400 cars per call): the 1500-task dataset in 85 s instead of
        # 117 s with 25 on a 2-core CPU, bit for bit the same data
        hidden=(32, 32, 32),
        n_bases=5,
        encoder_hidden=(32, 32),
        latent_dim=15,
        train=TrainConfig(phase1_epochs=40, phase2_epochs=55, phase1_lr=1e-3, phase2_lr=1e-3, tasks_per_step=8),
        n_test=16,  # x 6 test tracks (seeds 10001-10006), as the original ood_tasks_4
        seeds=(0, 1, 2),
        n_trials=20,  # 20 segments of 75 waypoints = 5 laps
        # chosen on validation (results/racecar/sensitivity.md): a constant mild risk aversion, and a
        # crash valued at 10 reward units (~ the reward of the 10-20 segments a crash forfeits).
        # Safe mode (docs/safety.md, chosen over three training seeds on validation cars near the
        # training box's faces, by the paired crash-excess rule): once a lap segment was driven without
        # a crash, only gains predicted better than the best such gains at two posterior stds of the
        # difference, else those gains again; search.paper() is the paper's method.
        search=SearchConfig(**_SEARCH, **linear_beta(-0.5, -0.5), survival_weight=10.0, improve_kappa=2.0),
        x_per_trial=75 / 300,
        x_label="laps driven",
        embed_param=2,  # friction limit
        extras=("friction_sweep", "drifting_grip"),
    ),
    "quadrotor": ExperimentConfig(
        system="quadrotor",
        # Training ellipses up to 0.35 Hz instead of the original 0.7 Hz: at 0.7 Hz and 2.5 m radius
        # the reference needs ~50 m/s^2, which no Crazyflie-class vehicle follows (60% of such draws
        # crash with the nominal robot and gains; sims/quadrotor/NOTES.md).  The test ellipses
        # (0.15-0.2 Hz) lie well inside the narrowed range.
        system_options=(("task_max_freq", 0.35),),
        hidden=(64, 64, 64),
        n_bases=15,
        encoder_hidden=(64, 64),
        latent_dim=15,
        train=TrainConfig(phase1_epochs=50, phase2_epochs=40, phase1_lr=1e-3, phase2_lr=1e-3, tasks_per_step=8),
        n_test=16,  # 15 out-of-distribution vectors + a Hummingbird-class vehicle, x 3 test ellipses
        seeds=(0, 1, 2, 3, 4),
        n_trials=20,  # as the real-Crazyflie runs of the paper
        # chosen on validation (results/quadrotor/sensitivity.md): constant mild risk aversion and the
        # nominal gains at trial 0 (validation 0.963 vs 0.761 without them).  Safe mode (docs/safety.md,
        # chosen over three training seeds on validation vehicles that the nominal gains fly throughout,
        # by the paired crash-excess rule): candidates within 0.1 (normalised) of the best-measured gains
        # flown without a crash, predicted better than the best of them at one posterior std and with
        # P(survive) - 1 std >= 0.8, else that incumbent again; survival at 10
        # reward units; search.paper() is the search without the safe mode.
        search=SearchConfig(**_SEARCH, **linear_beta(-0.5, -0.5), survival_weight=10.0, min_survival=0.8,
                            survival_kappa=1.0, trust_radius=0.1, best_margin=0.0, improve_kappa=1.0),
        warm_start=True,
        x_per_trial=4.0,
        x_label="flight time (s)",
        embed_param=0,  # mass
        extras=("mass_drop",),
        smoke_system_options=(("task_max_freq", 0.35), ("backend", "analytic")),
    ),
    "quadruped": ExperimentConfig(
        system="quadruped",
        # 64 points of 6 s per task.  With four Newton iterations per contact solve 200 tasks took 20.1 min
        # on a 2-core CPU (58 s per 10-task chunk after a 62 s compile), over the 20 min limit, so the
        # default is 180 tasks (~11.5k points); a chunk's time varies with its robots and the machine (on
        # another 2-core CPU, 60-98 s per chunk with five line-search steps, about 23 min; 52-74 s with
        # two, 20.9 min).  The paper's size is one flag away
        # (`make dataset train eval SYSTEM=quadruped N_TASKS=1500`).
        n_tasks=180,
        chunk_tasks=10,
        hidden=(64, 64, 64),
        n_bases=15,
        encoder_hidden=(64, 64),
        latent_dim=15,
        train=TrainConfig(phase1_epochs=50, phase2_epochs=15, phase1_lr=1e-3, phase2_lr=1e-3, tasks_per_step=8),
        n_test=15,  # x the 8 test commands
        seeds=(0, 1, 2),
        n_trials=20,
        # the race car's validated schedule and survival weight.  Safe mode (docs/safety.md, chosen over
        # three training seeds on validation robots that the nominal behaviour walks throughout, by the
        # paired crash-excess rule): the nominal behaviour first, then only behaviours within 0.1
        # (normalised) of ones already walked, predicted better than the best of them at two posterior
        # std and to survive with probability >= 0.8 at one, else the best behaviour walked so far
        warm_start=True,
        search=SearchConfig(**_SEARCH, **linear_beta(-0.5, -0.5), survival_weight=10.0, improve_kappa=2.0,
                            trust_radius=0.1, min_survival=0.8, survival_kappa=1.0),
        x_per_trial=3.0,
        x_label="time (s)",
        embed_param=0,  # payload
    ),
}

# A tiny version of each config for the tests and the quick demo.
SMOKE = dict(n_tasks=64, points_per_task=32, chunk_tasks=32, n_test=4, seeds=(0, 1), n_trials=6, last_k=3,
             train=TrainConfig(phase1_epochs=4, phase2_epochs=4, checkpoint_every=2),
             reptile=(("meta_epochs", 2), ("inner_steps", 2)), fpacoh=(("n_steps", 20),))


# The paper's evaluation protocol (supp. Tables 10-11, Fig. 1): 100 trials on Branin and 40 on
# Hartmann with uniform search candidates only (the authors' benchmark runners), the in-distribution
# test sets on the robots, and five training seeds on the benchmarks, three on the robots.
PAPER_TRIALS = {"branin": 100, "hartmann": 40}
# the authors' benchmark datasets (tasks, points per task; their generation scripts): every method of the
# benchmarks' paper protocol meta-trains on this much data (the default pipeline keeps 1500 x 64)
PAPER_DATA = {"branin": (80, 32), "hartmann": (100, 32)}
# OCCAM's meta-training on those datasets (TrainConfig fields over the config's; the authors' learning rates
# are not published), chosen on validation parameters over five training seeds at each variant's best
# schedule (docs/results.md).  Branin: one task per Adam step at lr 1e-3 for four times supp. Table 2's
# epochs, 1.00 (between training seeds +- 0.31), against 3.16 with the default 8 tasks per step, 1.96 /
# 1.28 / 1.17 at one, two and eight times the epochs, and 6.37 / 2.78 at lr 1e-4 / 3e-4 (at one and twice
# the epochs).  Hartmann: one task per step at Table 2's epochs with the NLL loss, 0.88e-4 (+- 1.07),
# against 13.3e-4 with 8 tasks per step and 1.69e-4 at twice the epochs; the MSE loss scores 5.57e-4 at
# its best (8 tasks per step), 7.67e-4 at one task per step and 10.3e-4 / 7.27e-4 at two / four times the
# epochs.  Both losses of a system train with the same settings.
PAPER_TRAIN = {"branin": dict(tasks_per_step=1, phase1_epochs=200, phase2_epochs=180),
               "hartmann": dict(tasks_per_step=1)}
PROTOCOLS = ("default", "paper")
# OCCAM's phase-2 loss at the paper's trial counts, chosen on validation parameters over five training
# seeds at each loss's own validated schedule (`python -m experiments.sensitivity --protocol paper
# --train-seeds 5 --model model|model_nll`, docs/results.md), with the training of PAPER_TRAIN.
# Hartmann: NLL 0.88e-4 (between training seeds +- 1.07) against MSE 5.57e-4 at its best training.
# A system not listed keeps the paper's MSE.
PAPER_OCCAM_LOSS = {"hartmann": "nll"}
# the rows of supp. Table 10 (benchmarks), and OCCAM with the other phase-2 loss beside it;
# the robots' paper runs evaluate every method
PAPER_ROWS = {s: ("F-PACOH", "Reptile", "OCCAM (no-meta)", "OCCAM (context-only)", "OCCAM",
                  "OCCAM (MSE loss)" if PAPER_OCCAM_LOSS.get(s) == "nll" else "OCCAM (NLL loss)")
              for s in PAPER_TRIALS}
# the robots' rows: supp. Table 11's (Nominal, LK-GP, Reptile, L1-adaptive on the quadrotor, context-only,
# OCCAM) and OCCAM with the paper's search beside the safe mode that the OCCAM row runs.  No-meta, the
# gradient-refinement row and the other phase-2 loss's row are `make eval`'s ablations, not Table 11's;
# without them `make paper` runs no `train-nll` on the robots and three evaluation rows fewer per test set
_TABLE11 = ("Nominal", "LK-GP", "Reptile", "OCCAM (context-only)", "OCCAM", "OCCAM (paper)")
PAPER_ROWS.update({"racecar": _TABLE11, "quadruped": _TABLE11, "quadrotor": ("Nominal", "L1-adaptive") + _TABLE11[1:]})


# (beta0, beta_last) of the OCCAM rows' linear schedule at the paper's trial counts, chosen on validation
# parameters over the five training seeds' models of OCCAM's loss (the sensitivity command above; docs/
# results.md); a system not listed keeps its default schedule's end points
PAPER_BETA = {"branin": (0.5, 0.0), "hartmann": (0.5, -1.0)}
# rows with their own schedule at the paper's trial counts, each chosen on the same validation parameters
# over five trainings (the other loss's models; `--method F-PACOH` over beta0 0.5-4 on Branin and 0-4 on
# Hartmann, each with beta_last 0, -0.5, -1).  F-PACOH: Branin 0.468 at 2 -> -0.5 (0.473-0.52 for beta0
# 1-4, 1.83-2.35 at 0.5); Hartmann 33.5e-4 at 4 -> 0 (39.1e-4 at 2 -> -0.5; the grid's edge, the spread
# between training seeds +- 9-31e-4)
PAPER_ROW_BETA = {"branin": (("OCCAM (NLL loss)", 2.0, -0.5), ("F-PACOH", 2.0, -0.5)),
                  "hartmann": (("OCCAM (MSE loss)", 0.5, -0.5), ("F-PACOH", 4.0, 0.0))}


# system options of the paper's protocol: the race car with the original code's braking and crash
# rules (steering-magnitude braking; a segment crashes only when it times out far from its target)
PAPER_SYSTEM_OPTIONS = {"racecar": (("braking", "steer"), ("crash_rule", "final"))}

# the safe mode of a robot's paper protocol where its system options change what a crash is: overrides of
# the paper search (SearchConfig.paper()) and the warm start.  The race car under the original rules,
# chosen on 64 validation cars near the training box's faces over three training seeds (`python -m
# experiments.sensitivity --system racecar --protocol paper --train-seeds 3 --safe --val-edge 0.2`,
# docs/safety.md): the nominal gains at trial 0, then only gains within 0.03 (normalised) of gains driven
# without a crash and predicted better than the best of them at two posterior std, else those gains
# again.  Validation: 1.636 at 0.3 % crashes (Nominal 1.168 at 0 %), against 1.384 at 9.4 % for the
# project rules' safe mode (improve 2, no warm start) and 1.410 at 11.3 % for the paper search.
PAPER_SAFE_MODE = {"racecar": (dict(improve_kappa=2.0, trust_radius=0.03), True)}


# The quadruped's paper protocol runs one evaluation seed per trained model (3 runs per robot and
# command and row, one per training seed; 360 per row): its evaluation is the costliest stage of
# `make paper` (about 14 min per test set with one seed, three times that with three), and in the three-seed
# run (641c2cd, docs/results.md) the seeds were nearly copies for the safe-mode rows (Nominal, OCCAM,
# context-only, no-meta: 95-97 % of robot-command pairs gave the same rewards on all three).  For
# LK-GP, Reptile and the paper search the seeds differ (5-6 % the same); seed 0 alone moved their
# final reward by up to 0.08 and their crash rate by up to 4 points from the three-seed means, the
# price of the cut for those rows.  The other robots keep their configs' seeds.
PAPER_EVAL_SEEDS = {"quadruped": (0,)}


# minutes per stage of `python -m experiments.run paper --system <name>` from scratch on the project's
# 2-core CPU with one JAX CPU device per core, as `make paper` runs it, alone; `paper` prints them as its
# estimate (docs/results.md, "`make paper`: time"): one `make paper` in a fresh clone of affea4e, 84.9 min.
# The CPU's speed varies between runs (the same code's Branin evaluation took 150 s in one run and 302 s
# in another), so these are the times of that run.
PAPER_MINUTES: dict[str, dict[str, float]] = {
    "branin": {"dataset": 0.1, "train": 0.6, "train-nll": 0.9, "train-baselines": 0.5, "eval": 5.0},
    "hartmann": {"dataset": 0.1, "train": 0.5, "train-nll": 0.5, "train-baselines": 0.4, "eval": 2.2},
    "racecar": {"dataset": 0.9, "train": 1.5, "train-baselines": 2.8, "eval": 3.6, "eval-ood": 3.1},
    "quadrotor": {"dataset": 6.2, "train": 2.9, "train-baselines": 3.6, "eval": 3.9, "eval-ood": 7.9},
    "quadruped": {"dataset": 8.0, "train": 0.8, "train-baselines": 1.1, "eval": 14.4, "eval-ood": 13.0},
}


def with_system_options(cfg: ExperimentConfig, options) -> ExperimentConfig:
    """``cfg`` with the (name, value) pairs ``options`` set over its system options."""
    return cfg.scaled(system_options=tuple({**dict(cfg.system_options), **dict(options)}.items()))


def paper_protocol(cfg: ExperimentConfig) -> ExperimentConfig:
    """``cfg`` under the paper's protocol (dataset and training: ``PAPER_DATA``, ``PAPER_TRAIN``; beta
    schedule: ``PAPER_BETA`` over the new trial count; OCCAM's phase-2 loss: ``PAPER_OCCAM_LOSS``; system
    options: ``PAPER_SYSTEM_OPTIONS``; safe mode: ``PAPER_SAFE_MODE``; evaluation seeds:
    ``PAPER_EVAL_SEEDS``)."""
    cfg = with_system_options(cfg, PAPER_SYSTEM_OPTIONS.get(cfg.system, ()))
    if cfg.system in PAPER_TRIALS:
        n, s = PAPER_TRIALS[cfg.system], cfg.search
        beta0, beta_last = PAPER_BETA.get(cfg.system, (s.beta0, s.beta0 + s.beta_step * (cfg.n_trials - 1)))
        # uniform candidates plus only the last chosen gains (no jittered copies of previous optima)
        search = dataclasses.replace(s, n_previous=1, n_jitter=0, **linear_beta(beta0, beta_last, n))
        n_tasks, points = PAPER_DATA[cfg.system]
        train = dataclasses.replace(cfg.train, **PAPER_TRAIN.get(cfg.system, {}))
        return cfg.scaled(n_trials=n, search=search, train_seeds=tuple(range(5)), n_tasks=n_tasks,
                          points_per_task=points, train=train,
                          row_beta=PAPER_ROW_BETA.get(cfg.system, ()),
                          occam_loss=PAPER_OCCAM_LOSS.get(cfg.system, cfg.occam_loss))
    if cfg.system in PAPER_SAFE_MODE:
        over, warm = PAPER_SAFE_MODE[cfg.system]
        cfg = cfg.scaled(search=dataclasses.replace(cfg.search.paper(), **over), warm_start=warm)
    return cfg.scaled(test_set="in_distribution", train_seeds=tuple(range(3)),
                      seeds=PAPER_EVAL_SEEDS.get(cfg.system, cfg.seeds))


def get_config(system: str, smoke: bool = False, protocol: str = "default") -> ExperimentConfig:
    if system not in CONFIGS:
        raise ValueError(f"no experiment config for system {system!r}; choose one of {sorted(CONFIGS)}")
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    cfg = CONFIGS[system]
    if protocol == "paper":
        cfg = paper_protocol(cfg)
    if not smoke:
        return cfg
    opts = cfg.smoke_system_options or cfg.system_options
    return cfg.scaled(**SMOKE, system_options=opts)
