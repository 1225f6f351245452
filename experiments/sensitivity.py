"""Sensitivity of OCCAM to the uncertainty-weight schedule beta_t = beta0 + t * beta_step and,
on the robots, to the survival weight (the reward a crash is taken to cost, ``SearchConfig``).

The paper does not give its schedule, so we choose it here on *in-distribution validation*
parameters (drawn from the training box with their own seed, never the test set) and report
the test-set numbers beside them for transparency.  With ``--train-seeds K`` every setting is run
with the models of the first K training seeds and scored by the mean over them (the MSE loss
leaves the scale of the predicted std free, so one schedule means something different for each
training); ``--protocol paper`` reads ``results/<system>_paper/`` and uses the paper's trial count.
Writes ``<results folder>/sensitivity[_<model>].{md,csv}``.

    python -m experiments.sensitivity --system branin
    python -m experiments.sensitivity --system hartmann --protocol paper --train-seeds 5 --model model_nll
    python -m experiments.sensitivity --system racecar --schedules=-1:-3:0,-1:-3:5   # b0:b_last[:w_s]

Safe mode (robots, ``--safe``): a grid over the chance constraint (``min_survival``,
``survival_kappa``), the improvement constraint (``improve_kappa``), the survival-drop constraint
(``survival_drop``), the safe set (``trust_radius``) and its best-measured centre (``best_margin``), the survival
weight and the warm start, on
validation vehicles drawn from the training box that complete the nominal initial segment with the
nominal gains.  The chosen setting is the one with the highest validation final reward among those
whose paired crash excess over Nominal plus one standard error is at most 2 percentage points (the
lowest such bound if none is; ``choose_safe``).  Writes results/<system>/safe_validation.{md,csv}.  ``--safe-test`` then evaluates the
config's search (the chosen safe mode), the paper's method (``SearchConfig.paper()``) and Nominal
on the test set and on further draws (``--test-seeds``); writes safe_test.{md,csv}.  With
``--train-seeds K`` both pool the runs of the first K training seeds' models (``run train --seeds K``)
and add the spread of the final reward between them.  ``--settings`` / ``--settings-with`` pick the
grid's rows by label / by a text their labels contain.

    python -m experiments.sensitivity --system racecar --safe
    python -m experiments.sensitivity --system racecar --safe-test --test-seeds 1234,1235
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import numpy as np

from experiments import baselines, report
from experiments.configs import PROTOCOLS, get_config, linear_beta, with_system_options
from experiments.run import commit_label, model_dir, system_of, system_option, test_set
from occam_jax import adapters, checkpoint
from occam_jax.evaluate import compile_count, evaluate

BETA0 = (0.0, 0.5, 1.0, 2.0)
BETA_END = (0.0, -0.5, -1.0)
# Robots: a crash ends the run, so the grid leans risk-averse (beta < 0 penalises uncertainty)
# and values survival (third entry: survival weight in reward units).
ROBOT_SCHEDULES = ((-0.5, -0.5, 0.0), (-0.5, -0.5, 3.0), (-0.5, -0.5, 10.0), (0.0, -1.0, 10.0),
                   (-1.0, -3.0, 10.0), (-1.0, -3.0, 20.0))


# Safe-mode grid: (label, overrides of the config's search with the safe mode off, warm start or None = the config's)
SAFE_GRID = (
    ("paper (safe mode off)", dict(), None),
    ("chance 0.5", dict(min_survival=0.5), None),
    ("chance 0.8", dict(min_survival=0.8), None),
    ("chance 0.8, kappa 1", dict(min_survival=0.8, survival_kappa=1.0), None),
    ("chance 0.95, kappa 1", dict(min_survival=0.95, survival_kappa=1.0), None),
    ("trust 0.1", dict(trust_radius=0.1), None),
    ("trust 0.2", dict(trust_radius=0.2), None),
    ("trust 0.2 + chance 0.8", dict(trust_radius=0.2, min_survival=0.8), None),
    ("trust 0.1 + chance 0.8, kappa 1", dict(trust_radius=0.1, min_survival=0.8, survival_kappa=1.0), None),
    ("trust 0.2 + chance 0.8, w_s 10", dict(trust_radius=0.2, min_survival=0.8, survival_weight=10.0), None),
    ("w_s 10", dict(survival_weight=10.0), None),
    ("chance 0.8, kappa 1, w_s 10", dict(min_survival=0.8, survival_kappa=1.0, survival_weight=10.0), None),
    ("trust 0.1 + chance 0.8, kappa 1, w_s 10",
     dict(trust_radius=0.1, min_survival=0.8, survival_kappa=1.0, survival_weight=10.0), None),
    ("trust 0.05 + chance 0.9, kappa 1", dict(trust_radius=0.05, min_survival=0.9, survival_kappa=1.0), None),
    ("improve 0", dict(improve_kappa=0.0), None),
    ("improve 1", dict(improve_kappa=1.0), None),
    ("improve 2", dict(improve_kappa=2.0), None),
    ("improve 1 + chance 0.8, kappa 1", dict(improve_kappa=1.0, min_survival=0.8, survival_kappa=1.0), None),
    ("improve 1 + trust 0.1 + chance 0.8, kappa 1",
     dict(improve_kappa=1.0, trust_radius=0.1, min_survival=0.8, survival_kappa=1.0), None),
    ("improve 0.5 + trust 0.1 + chance 0.8, kappa 1",
     dict(improve_kappa=0.5, trust_radius=0.1, min_survival=0.8, survival_kappa=1.0), None),
    ("improve 1 + trust 0.2 + chance 0.8, kappa 1",
     dict(improve_kappa=1.0, trust_radius=0.2, min_survival=0.8, survival_kappa=1.0), None),
    ("improve 2 + trust 0.1 + chance 0.8, kappa 1",
     dict(improve_kappa=2.0, trust_radius=0.1, min_survival=0.8, survival_kappa=1.0), None),
    ("improve 1 + chance 0.95, kappa 1", dict(improve_kappa=1.0, min_survival=0.95, survival_kappa=1.0), None),
    ("warm + trust 0.1", dict(trust_radius=0.1), True),
    ("warm + trust 0.2 + chance 0.8", dict(trust_radius=0.2, min_survival=0.8), True),
    ("warm + improve 1", dict(improve_kappa=1.0), True),
    ("warm + improve 1 + trust 0.2 + chance 0.8, kappa 1",
     dict(improve_kappa=1.0, trust_radius=0.2, min_survival=0.8, survival_kappa=1.0), True),
    ("improve 1 + drop 0", dict(improve_kappa=1.0, survival_drop=0.0), None),
    ("improve 1 + drop 0, kappa 2", dict(improve_kappa=1.0, survival_drop=0.0, survival_kappa=2.0), None),
    ("improve 1 + drop 0, kappa 1 + chance 0.8",
     dict(improve_kappa=1.0, survival_drop=0.0, survival_kappa=1.0, min_survival=0.8), None),
    # close to the nominal gains: the warm start with a stricter improvement test or a small safe set
    ("warm + improve 2", dict(improve_kappa=2.0), True),
    ("warm + improve 1 + trust 0.1", dict(improve_kappa=1.0, trust_radius=0.1), True),
    ("warm + improve 1 + drop 0, kappa 2", dict(improve_kappa=1.0, survival_drop=0.0, survival_kappa=2.0), True),
    ("improve 1 + trust 0.05 + chance 0.9, kappa 1",
     dict(improve_kappa=1.0, trust_radius=0.05, min_survival=0.9, survival_kappa=1.0), None),
    ("warm + improve 1 + trust 0.1 + chance 0.9, kappa 1",
     dict(improve_kappa=1.0, trust_radius=0.1, min_survival=0.9, survival_kappa=1.0), True),
    ("warm + improve 1 + trust 0.05 + chance 0.9, kappa 1",
     dict(improve_kappa=1.0, trust_radius=0.05, min_survival=0.9, survival_kappa=1.0), True),
) + tuple(  # the warm start with a small safe set around the gains driven (the race car under the original rules)
    ("warm + " + " + ".join(([f"improve {imp:g}"] if imp is not None else []) + ([f"trust {r:g}"] if r else [])),
     dict(**({"improve_kappa": imp} if imp is not None else {}), **({"trust_radius": r} if r else {})), True)
    for imp, r in ((1.0, 0.05), (2.0, 0.1), (2.0, 0.05), (3.0, None), (3.0, 0.1), (None, 0.05), (0.5, 0.05),
                   (1.0, 0.03), (1.0, 0.02), (1.0, 0.01), (2.0, 0.03), (0.5, 0.03), (None, 0.03))
) + tuple(  # the safe set centred on the best measured gains ("best"), with and without the improvement test
    ((f"improve {imp:g} + " if imp else "") + f"trust {radius:g} + best + chance {p:g}, kappa 1",
     dict(trust_radius=radius, best_margin=0.0, min_survival=p, survival_kappa=1.0,
          **({"improve_kappa": imp} if imp else {})), None)
    for imp, radius, p in ((None, 0.05, 0.9), (None, 0.1, 0.8), (1.0, 0.05, 0.9), (1.0, 0.1, 0.8), (2.0, 0.1, 0.8))
) + tuple(  # the survival-drop constraint: drop x its kappa x the improvement constraint x the warm start
    (("warm + " if warm else "") + (f"improve {imp:g} + " if imp is not None else "") + f"drop {drop:g}, kappa {kap:g}",
     dict(survival_drop=drop, survival_kappa=kap, **({} if imp is None else dict(improve_kappa=imp))), warm or None)
    for warm in (False, True) for imp in (None, 0.0, 1.0) for drop in (0.0, 0.02) for kap in (0.5, 1.0, 1.5))


def robot_stats(ep, last_k: int) -> dict:
    """Final reward (crash = 0), crash %, survivors' final reward and fallback % over launched runs."""
    launched = ep.launched.reshape(-1)
    T = ep.reward.shape[-1]
    r = report.trial_rewards(ep).reshape(-1, T)[launched][:, -last_k:].mean(-1)
    crashed = ep.crashed.reshape(-1, T)[launched].any(-1)
    surv = ep.reward.reshape(-1, T)[launched][~crashed][:, -last_k:].mean(-1)
    alive = ep.alive.reshape(-1, T)[launched]
    fb = ep.fallback.reshape(-1, T)[launched][alive]
    return dict(reward=float(r.mean()), reward_std=float(r.std()), crash=float(100 * crashed.mean()),
                survivors=float(surv.mean()) if surv.size else float("nan"),
                fallback=float(100 * fb.mean()) if fb.size else 0.0, runs=int(launched.sum()), crashed_runs=crashed)


def survival_mismatches(system, ep) -> tuple[int, int]:
    """(trials whose survival metric differs from 1 - crashed, trials checked), over the alive trials."""
    k = system.survival_metric
    alive = np.asarray(ep.alive)
    s = np.asarray(ep.metrics)[..., k]
    bad = alive & (s != 1.0 - np.asarray(ep.crashed, np.float32))
    return int(bad.sum()), int(alive.sum())


def _fmt(st: dict) -> dict:
    return {"final reward (crash = 0)": f"{st['reward']:.3f} ± {st['reward_std']:.3f}", "crash %": f"{st['crash']:.1f}",
            "runs without a crash": f"{st['survivors']:.3f}", "fallback % of trials": f"{st['fallback']:.1f}",
            "runs": st["runs"]}


def crash_excess(st: dict, nominal: dict) -> tuple[float, float]:
    """A setting's crash rate minus Nominal's, in points, and its standard error, from paired runs:
    run i of every training seed pairs with Nominal's run i (same vehicle, task and evaluation seed)."""
    nom = np.asarray(nominal["crashed_runs"], np.float64)
    runs = np.asarray(st["crashed_runs"], np.float64)
    if runs.size % nom.size:
        raise ValueError(f"{runs.size} runs do not pair with Nominal's {nom.size}")
    d = runs - np.tile(nom, runs.size // nom.size)
    se = d.std(ddof=1) / np.sqrt(d.size) if d.size > 1 else 0.0
    return float(100 * d.mean()), float(100 * se)


def choose_safe(stats: list[dict], nominal: dict, margin: float = 2.0, z: float = 1.0) -> int:
    """Index of the highest final reward among settings whose paired crash excess over Nominal, plus
    ``z`` standard errors, is at most ``margin`` points (the lowest such bound when none is).

    The bound asks the validation runs to show the margin with room for their own noise: a setting
    only just inside the margin on one draw of vehicles is often outside it on another."""
    bound = [excess + z * se for excess, se in (crash_excess(st, nominal) for st in stats)]
    ok = [i for i in range(len(stats)) if bound[i] <= margin]
    if ok:
        return max(ok, key=lambda i: stats[i]["reward"])
    return min(range(len(stats)), key=lambda i: (bound[i], -stats[i]["reward"]))


VALIDATION_SEEDS = (999, 998)  # parameters, tasks: the validation draws' own keys, never the test set's


def validation_draw(system, n_val: int, edge: float | None = None):
    """``n_val`` training-box parameter vectors (``edge``: in that outer fraction of every range) and
    their tasks: (params (n_val, P) numpy, tasks pytree with leading axis n_val)."""
    key = jax.random.PRNGKey(VALIDATION_SEEDS[0])
    params = np.asarray(system.params.sample_train(key, (n_val,)) if edge is None
                        else system.params.sample_edge(key, (n_val,), edge))
    tasks = jax.vmap(system.sample_task)(jax.random.split(jax.random.PRNGKey(VALIDATION_SEEDS[1]), n_val))
    return params, tasks


# which validation vehicles a grid keeps: rule -> what the nominal gains do on them under every evaluation seed
VALIDATION_KEEP = {"initial": "complete the nominal initial segment",
                   "whole": "fly every trial without a crash with the nominal gains"}


def validation_vehicles(system, cfg, seeds, n_val: int, edge: float | None = None, keep_rule: str = "initial"):
    """Training-box vehicles (their own seed, never the test set) on which the nominal gains complete,
    under every evaluation seed, the nominal initial segment (``keep_rule="initial"``) or every trial
    without a crash (``"whole"``): (params, tasks, Nominal's episode on them).
    ``edge``: draw them in that outer fraction of the box (``ParamSpace.sample_edge``) instead of uniformly."""
    if keep_rule not in VALIDATION_KEEP:
        raise ValueError(f"keep_rule must be one of {tuple(VALIDATION_KEEP)}, got {keep_rule!r}")
    params, tasks = validation_draw(system, n_val, edge)
    ep = evaluate(system, adapters.nominal(system), params, tasks, seeds, cfg.n_trials, progress=False)
    keep = np.asarray(ep.launched).all(1)
    if keep_rule == "whole":
        keep &= ~np.asarray(ep.crashed).any(-1).any(-1)
    sub = lambda x: np.asarray(x)[keep]  # noqa: E731
    return params[keep], jax.tree.map(sub, tasks), jax.tree.map(sub, ep)


def _adapter(model, system, search, warm: bool):
    return adapters.occam(model, search, first_gains=adapters.nominal(system).gains_unit if warm else None)


def evaluate_models(system, models, make_adapter, params, tasks, seeds, n_trials) -> list:
    """One evaluation per model (training seed): a list of Episodes (``report.pool`` joins their runs)."""
    return [evaluate(system, make_adapter(m), params, tasks, seeds, n_trials, progress=False) for m in models]


def per_seed_rewards(eps: list, last_k: int) -> list[float]:
    """The final reward (crash = 0) of each training seed's Episode."""
    return [robot_stats(ep, last_k)["reward"] for ep in eps]


def _seed_spread(eps: list, last_k: int) -> dict:
    """The spread of the final reward between training seeds, as a table column (none for one seed)."""
    return {} if len(eps) < 2 else {"final reward between training seeds": report.spread(per_seed_rewards(eps, last_k))}


def _fill(rows: list[dict]) -> list[dict]:
    """``rows`` with every key of any row, "-" where a row lacks it (one table, one column set)."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    return [{k: r.get(k, "-") for k in keys} for r in rows]


def safe_grid(cfg, system, models, root: Path, seeds, n_val: int, only=None, edge: float | None = None,
              keep_rule: str = "initial") -> str:
    """The safe-mode grid on validation vehicles (``edge``: near the training box's faces; ``keep_rule``:
    see ``validation_vehicles``); with several models (training seeds) every setting's numbers pool the
    runs of all of them."""
    params, tasks, nominal_ep = validation_vehicles(system, cfg, seeds, n_val, edge, keep_rule)
    kept = VALIDATION_KEEP[keep_rule]
    print(f"[safe] {params.shape[0]} of {n_val} validation vehicles {kept}")
    base = cfg.search.paper()
    nominal = robot_stats(nominal_ep, cfg.last_k)
    checks = [survival_mismatches(system, nominal_ep)]
    rows, stats = [], []
    for label, over, warm in SAFE_GRID:
        if only and label not in only:
            continue
        search = dataclasses.replace(base, **over)
        warm = cfg.warm_start if warm is None else warm
        t0 = time.time()
        eps = evaluate_models(system, models, lambda m: _adapter(m, system, search, warm), params, tasks, seeds,
                              cfg.n_trials)
        ep = report.pool(eps)
        st, spread = robot_stats(ep, cfg.last_k), _seed_spread(eps, cfg.last_k)
        checks.append(survival_mismatches(system, ep))
        stats.append(st)
        excess = crash_excess(st, nominal)
        rows.append(dict(setting=label, min_survival=search.min_survival, survival_kappa=search.survival_kappa,
                         trust_radius=search.trust_radius, improve_kappa=search.improve_kappa,
                         survival_drop=search.survival_drop, best_margin=search.best_margin,
                         survival_weight=search.survival_weight, warm_start=warm, **_fmt(st),
                         **{"crash excess over Nominal (points ± SE)": "{:+.1f} ± {:.1f}".format(*excess)},
                         **spread))
        print(f"[safe] {label}: {_fmt(st)} excess {excess} {spread} ({time.time() - t0:.0f} s)", flush=True)
    best = choose_safe(stats, nominal)
    rows.append(dict(setting="Nominal", min_survival="-", survival_kappa="-", trust_radius="-", improve_kappa="-",
                     survival_drop="-", best_margin="-", survival_weight="-", warm_start="-", **_fmt(nominal)))
    for i, r in enumerate(rows):
        r["chosen"] = "<-" if i == best else ""
    bad, total = (sum(c[j] for c in checks) for j in (0, 1))
    print(f"[safe] survival metric != 1 - crashed in {bad} of {total} alive trials")
    where = "training box" if edge is None else f"training box, outer {edge:g} of every range"
    stem = "safe_validation" + ("" if edge is None else "_edge") + ("" if keep_rule == "initial" else "_whole")
    md = report.write_table(_fill(rows), root / stem,
                            f"{system.name}: safe mode on {params.shape[0]} validation vehicles ({where}, "
                            f"{kept}) x {len(seeds)} seeds x {len(models)} training "
                            f"seed(s); chosen: highest final reward whose paired crash excess over Nominal "
                            f"+ 1 SE <= 2 points (else the lowest such bound)")
    print(md)
    return md


def safe_test(cfg, system, models, root: Path, test_seeds, seeds, safe_only: bool = False) -> str:
    """The config's search (safe mode), the paper's method and Nominal on each test draw (``safe_only``:
    the safe mode and Nominal); learned rows pool the runs of every model (training seed)."""
    rows = []
    for ts in test_seeds:
        params, tasks = system.test_set(cfg.test_set, jax.random.PRNGKey(ts), cfg.n_test)
        searches = [("OCCAM (safe mode)", cfg.search)] + ([] if safe_only else [("OCCAM (paper)", cfg.search.paper())])
        if cfg.search.survival_weight != 0.0 and not safe_only:  # the paper's acquisition has no survival term
            searches.append(("OCCAM (paper, no survival term)",
                             dataclasses.replace(cfg.search.paper(), survival_weight=0.0)))
        runs = [(name, lambda m, s=s: _adapter(m, system, s, cfg.warm_start), models) for name, s in searches]
        for name, make, ms in (*runs, ("Nominal", lambda m: adapters.nominal(system), models[:1])):
            t0 = time.time()
            eps = evaluate_models(system, ms, make, params, tasks, seeds, cfg.n_trials)
            st = robot_stats(report.pool(eps), cfg.last_k)
            rows.append(dict(test_seed=ts, method=name, **_fmt(st), **_seed_spread(eps, cfg.last_k)))
            print(f"[safe-test] {ts} {name}: {_fmt(st)} ({time.time() - t0:.0f} s)", flush=True)
    md = report.write_table(_fill(rows), root / "safe_test",
                            f"{system.name}: {cfg.test_set} test set (test seeds {list(test_seeds)}), "
                            f"{len(seeds)} seeds x {len(models)} training seed(s); safe mode = {cfg.search}, warm "
                            f"start {cfg.warm_start}")
    print(md)
    return md


def robot_score(ep, last_k: int) -> tuple[str, float]:
    """("mean ± std (crash %)", mean) of the final reward over launched runs, crashes counted as 0."""
    r = report.trial_rewards(ep)[ep.launched][:, -last_k:].mean(-1)
    crash = 100 * ep.crashed[ep.launched].any(-1).mean()
    return f"{r.mean():.3f} ± {r.std():.3f} ({crash:.0f}% crash)", float(r.mean())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.sensitivity")
    ap.add_argument("--system", default="branin")
    ap.add_argument("--results", default="results")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--protocol", default="default", choices=PROTOCOLS,
                    help="'paper': the paper's trial count and search candidates (results/<system>_paper/)")
    ap.add_argument("--train-seeds", type=int, default=1,
                    help="score every setting by the mean over the models of the first K training seeds")
    ap.add_argument("--model", default="model", choices=("model", "model_nll", "model_cal"),
                    help="which trained OCCAM model: the MSE phase-2 loss (model), the NLL one (model_nll) or the "
                         "MSE one with its uncertainty calibrated on the validation tasks (model_cal)")
    ap.add_argument("--method", default="OCCAM", choices=("OCCAM", "F-PACOH"),
                    help="whose schedule: OCCAM's, or F-PACOH's (benchmarks; `make baselines` first)")
    ap.add_argument("--schedules", default=None,
                    help="'b0:b1[:w_s],...' instead of the default grid (w_s: survival weight, default the config's)")
    ap.add_argument("--warm-start", action="store_true", help="trial 0 runs the nominal gains (ExperimentConfig.warm_start)")
    ap.add_argument("--validation-only", action="store_true", help="skip the test-set columns (faster)")
    ap.add_argument("--safe", action="store_true", help="the safe-mode validation grid (robots)")
    ap.add_argument("--safe-test", action="store_true",
                    help="the config's safe mode vs the paper's method vs Nominal on the test set(s)")
    ap.add_argument("--safe-only", action="store_true", help="--safe-test: only the safe mode and Nominal")
    ap.add_argument("--test-seeds", default=None, help="comma-separated test-set seeds (default: the config's)")
    ap.add_argument("--settings", default=None, help="';'-separated labels of SAFE_GRID to run (default: all)")
    ap.add_argument("--settings-with", default=None,
                    help="also run every SAFE_GRID setting whose label contains this text (e.g. 'drop')")
    ap.add_argument("--n-val", type=int, default=64, help="validation vehicles drawn (robots)")
    ap.add_argument("--val-edge", type=float, default=None, metavar="F",
                    help="--safe: draw the validation vehicles in the outer fraction F of every training range "
                         "(ParamSpace.sample_edge; writes safe_validation_edge.*) instead of uniformly")
    ap.add_argument("--val-keep", default="initial", choices=tuple(VALIDATION_KEEP),
                    help="--safe: keep the validation vehicles on which the nominal gains complete the initial "
                         "segment ('initial') or every trial without a crash ('whole': writes *_whole.*), "
                         "under every evaluation seed")
    ap.add_argument("--folder", default=None, help="results sub-folder (default: the system name)")
    ap.add_argument("--system-option", action="append", default=[], metavar="NAME=VALUE", type=system_option,
                    help="set a system option over the config's (repeatable), e.g. backend=analytic")
    args = ap.parse_args(argv)
    cfg = get_config(args.system, protocol=args.protocol)
    if args.train_seeds < 1:
        ap.error("--train-seeds must be >= 1")
    if args.train_seeds > len(cfg.train_seeds):  # models trained with `run train --seeds K`
        cfg = cfg.scaled(train_seeds=tuple(range(args.train_seeds)))
    if args.warm_start:
        cfg = cfg.scaled(warm_start=True)
    if args.system_option:
        cfg = with_system_options(cfg, args.system_option)
    folder = args.system if args.protocol == "default" else f"{args.system}_{args.protocol}"
    root = Path(args.results) / (args.folder or folder)
    system = system_of(cfg)
    models = [checkpoint.load_model(model_dir(root, s, args.model)) for s in cfg.train_seeds[:args.train_seeds]]
    warm = adapters.nominal(system).gains_unit if cfg.warm_start else None
    if args.method == "F-PACOH":
        fpacoh = baselines.baselines(cfg, system)["fpacoh"]
        some = cfg.scaled(train_seeds=cfg.train_seeds[:args.train_seeds])
        adapters_for = lambda search: baselines.load_adapters(  # noqa: E731
            some.with_search(search), root, system, model_dir, [fpacoh])[fpacoh.row][0]
    else:
        adapters_for = lambda search: [adapters.occam(m, search, first_gains=warm) for m in models]  # noqa: E731
    if args.safe or args.safe_test:
        seeds = list(range(100, 100 + args.seeds))
        if args.safe:
            only = args.settings.split(";") if args.settings else []
            if args.settings_with:
                only += [label for label, _, _ in SAFE_GRID if args.settings_with in label]
            safe_grid(cfg, system, models, root, seeds, args.n_val, only or None, args.val_edge, args.val_keep)
        if args.safe_test:
            test_seeds = [int(v) for v in args.test_seeds.split(",")] if args.test_seeds else [cfg.test_seed]
            safe_test(cfg, system, models, root, test_seeds, list(cfg.seeds), args.safe_only)
        return 0
    robot = system.is_robot
    n_val = 64 if robot else cfg.n_test  # robots: one task per vector, so more vectors
    val_params, val_tasks = validation_draw(system, n_val)
    test_params, test_tasks = test_set(cfg, system)
    seeds = list(range(100, 100 + args.seeds))
    scale = report.BENCH_SCALE.get(system.name, 1.0)
    schedules = ROBOT_SCHEDULES if robot else [(b0, b1) for b0 in BETA0 for b1 in BETA_END]
    if args.schedules:
        schedules = [tuple(float(v) for v in item.split(":")) for item in args.schedules.split(",")]
    sets = dict(validation=(val_params, val_tasks))
    if not args.validation_only:
        sets["test"] = (test_params, test_tasks)
    rows = []
    for b0, b1, *rest in schedules:
        w_s = rest[0] if rest else cfg.search.survival_weight
        search = dataclasses.replace(cfg.search, **linear_beta(b0, b1, cfg.n_trials), survival_weight=w_s)
        row = dict(beta0=b0, beta_last=b1, survival_weight=w_s)
        for name, (p, t) in sets.items():
            eps = [evaluate(system, a, p, t, seeds, cfg.n_trials, progress=False) for a in adapters_for(search)]
            if robot:  # higher is better; several training seeds: the mean of their means
                scores = [robot_score(ep, cfg.last_k) for ep in eps]
                mean = float(np.mean([m for _, m in scores]))
                row[f"{name} final reward"] = scores[0][0] if len(eps) == 1 else f"{mean:.3f}"
                row[f"_{name}"] = -mean
            else:  # lower is better: raw value over the last trials, per training seed
                finals = [ep.metrics[..., -cfg.last_k:, 0].mean(-1) * scale for ep in eps]
                final = np.concatenate([f.ravel() for f in finals])
                row[f"{name} last-{cfg.last_k}"] = f"{final.mean():.3g} ± {final.std():.3g}"
                if args.train_seeds > 1:
                    per_seed = np.asarray([f.mean() for f in finals])
                    row[f"{name} between training seeds"] = f"{per_seed.mean():.3g} ± {per_seed.std():.3g}"
                row[f"_{name}"] = float(final.mean())
        rows.append(row)
        print(row)
    best = min(rows, key=lambda r: r["_validation"])
    if robot:  # the fixed nominal gains, for reference (not a candidate)
        nominal = adapters.nominal(system)
        ref = dict(beta0="Nominal", beta_last="-", survival_weight="-")
        for name, (p, t) in sets.items():
            ep = evaluate(system, nominal, p, t, seeds, cfg.n_trials, progress=False)
            ref[f"{name} final reward"] = robot_score(ep, cfg.last_k)[0]
        ref["_validation"] = ref["_test"] = 0.0
        rows.append(ref)
    for r in rows:
        r["chosen"] = "<-" if r is best else ""
        r.pop("_validation"), r.pop("_test", None)
    who = args.model if args.method == "OCCAM" else "f_pacoh"
    name = "sensitivity" if who == "model" else f"sensitivity_{who}"
    command = "python -m experiments.sensitivity " + " ".join(sys.argv[1:] if argv is None else argv)
    md = report.write_table(rows, root / name,
                            f"{system.name} ({who}, {args.train_seeds} training seed(s)): beta schedule (linear "
                            f"beta0 -> beta_last over {cfg.n_trials} trials) and survival weight, chosen on "
                            f"validation\n\nMade by `{command}` at commit `{commit_label()}`.")
    print(md)
    print(f"[sensitivity] {len(schedules)} settings x {len(sets)} sets: {compile_count()} compiled evaluation programs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
