"""The command-line pipeline end to end on a tiny Branin, and its error handling."""
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import run
from experiments.configs import get_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def smoke_results(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    # LK-GP has its own tests (tests/test_lkgp.py); here it would only add a compile
    only = "OCCAM,OCCAM (no-meta),OCCAM (context-only),OCCAM + refine"
    assert run.main(["all", "--system", "branin", "--smoke", "--seeds", "2", "--results", str(out),
                     "--no-progress", "--only", only]) == 0
    return out / "branin"


def test_pipeline_writes_dataset_checkpoint_tables_and_plots(smoke_results):
    r = smoke_results
    for seed in (0, 1):
        for f in ("model/model.json", "model_phase1/model.json", "training.png"):
            assert (r / "models" / f"seed_{seed}" / f).exists(), f
        assert (r / "eval" / "occam" / f"seed_{seed}.npz").exists()
    for f in ("dataset/dataset.npz", "table.md", "table.csv", "search.md", "best_per_trial.png", "provenance.json"):
        assert (r / f).exists(), f
    table = (r / "table.md").read_text()
    for method in ("OCCAM", "OCCAM (no-meta)", "OCCAM (context-only)"):
        row = next(line for line in table.splitlines() if line.startswith(f"| {method} |"))
        assert row.split("|")[3].strip() != "-"  # the spread between the two training seeds
    assert (r / "best_per_trial.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (timing,) = __import__("json").loads((r / "timings.json").read_text())  # one run, its stage times
    assert list(timing["stages"]) == ["dataset", "train", "eval"] and min(timing["stages"].values()) > 0
    assert np.isclose(timing["total_s"], sum(timing["stages"].values()), atol=0.2)


def test_evaluation_values_are_the_true_function_at_the_chosen_gains(smoke_results):
    ep = np.load(smoke_results / "eval" / "occam" / "seed_1.npz")
    params = np.asarray(__import__("json").loads((smoke_results / "eval" / "test_params.json").read_text())["params"])
    from sims import get_system

    s = get_system("branin")
    f = s.evaluate(ep["gains"], params[:, None, None, :])
    np.testing.assert_allclose(ep["metrics"][..., 0], f, rtol=1e-5)
    assert np.all(s.gains.contains(ep["gains"].reshape(-1, 2)))


def test_rerunning_eval_reuses_finished_methods_and_recomputes_stale_ones(smoke_results):
    fresh, stale = smoke_results / "eval" / "occam" / "seed_0.npz", smoke_results / "eval" / "occam" / "seed_1.npz"
    before = fresh.stat().st_mtime_ns
    with np.load(stale) as f:
        arrays = dict(f)
    np.savez(stale, **{**arrays, "fingerprint": np.asarray("made by another model")})
    assert run.main(["eval", "--system", "branin", "--smoke", "--seeds", "2", "--results",
                     str(smoke_results.parent), "--no-progress", "--only", "OCCAM"]) == 0
    assert fresh.stat().st_mtime_ns == before
    with np.load(stale) as f:
        assert str(f["fingerprint"]) == str(arrays["fingerprint"])  # recomputed with the right fingerprint
        np.testing.assert_array_equal(f["gains"], arrays["gains"])


def test_another_test_set_is_evaluated_into_its_own_subfolder_with_the_folders_models(smoke_results, capsys):
    table = smoke_results / "table.md"
    before = (table.read_text(), table.stat().st_mtime_ns)
    assert run.main(["eval", "--system", "branin", "--smoke", "--results", str(smoke_results.parent),
                     "--no-progress", "--only", "OCCAM", "--test-set", "in_distribution"]) == 0
    other = smoke_results / "in_distribution"
    assert "in_distribution test set" in (other / "table.md").read_text()
    assert (other / "eval" / "occam" / "seed_0.npz").exists() and not (other / "models").exists()
    assert (table.read_text(), table.stat().st_mtime_ns) == before  # the protocol's table is untouched
    params = json.loads((other / "eval" / "test_params.json").read_text())["params"]
    box = run.system_of(get_config("branin")).params
    assert np.all((np.asarray(params) >= box.train.low) & (np.asarray(params) <= box.train.high))
    # the benchmarks' test set is already out of distribution: eval-ood says so
    assert run.main(["eval-ood", "--system", "branin", "--smoke", "--results", str(smoke_results.parent),
                     "--no-progress"]) == 2
    assert "already 'ood'" in capsys.readouterr().err


def test_unknown_method_names_list_the_valid_ones(smoke_results, capsys):
    assert run.main(["eval", "--system", "branin", "--smoke", "--results", str(smoke_results.parent),
                     "--only", "NOPE", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "NOPE" in err and "'OCCAM (context-only)'" in err


def test_cli_errors_are_clear(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        run.main(["train", "--system", "rocket"])
    assert exit_.value.code == 2 and "rocket" in capsys.readouterr().err
    assert run.main(["train", "--system", "branin", "--results", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "dataset not found" in err and str(tmp_path) in err
    assert run.main(["dataset", "--system", "branin", "--n-tasks", "5", "--results", str(tmp_path)]) == 2
    assert "--n-tasks" in capsys.readouterr().err
    assert run.main(["dataset", "--system", "racecar", "--system-option", "crash_rule=never",
                     "--results", str(tmp_path)]) == 2
    assert "crash_rule" in capsys.readouterr().err
    assert run.main(["dataset", "--system", "branin", "--system-option", "wings=2", "--results", str(tmp_path)]) == 2
    assert "--system-option" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        run.main(["dataset", "--system", "racecar", "--system-option", "braking"])
    assert exit_.value.code == 2 and "NAME=VALUE" in capsys.readouterr().err
    assert run.system_option("crash_distance=7.5") == ("crash_distance", 7.5)
    assert run.system_option("bank_size=8") == ("bank_size", 8)
    p = subprocess.run([sys.executable, "-m", "experiments.run", "--help"], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0 and "train-baselines" in p.stdout  # the real entry point, once


def test_a_second_run_on_a_folder_in_use_refuses_and_leaves_it_alone(tmp_path, capsys):
    args = ["dataset", "--system", "branin", "--smoke", "--results", str(tmp_path), "--no-progress"]
    held = run.hold_folder(tmp_path / "branin")  # flock: a second open file conflicts as another process's would
    (tmp_path / "branin" / "keep").mkdir(parents=True)
    assert run.main(args + ["--fresh"]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "branin") in err and f"pid {os.getpid()}" in err and "in use" in err
    assert (tmp_path / "branin" / "keep").exists() and not (tmp_path / "branin" / "dataset").exists()
    held.close()
    assert run.main(args) == 0 and (tmp_path / "branin" / "dataset" / "dataset.npz").exists()


def test_n_tasks_runs_another_dataset_size_in_its_own_folder(tmp_path):
    assert run.main(["dataset", "--system", "branin", "--smoke", "--n-tasks", "40", "--results", str(tmp_path),
                     "--no-progress"]) == 0
    data = np.load(tmp_path / "branin_40tasks" / "dataset" / "dataset.npz")
    assert data["gains"].shape[0] == 40 and not (tmp_path / "branin").exists()


def test_paper_protocol_is_the_papers_trial_counts_candidates_and_seeds():
    """supp. Fig. 1: 100 Branin and 40 Hartmann trials, uniform candidates, the authors' datasets;
    Table 11: in-distribution robots."""
    from experiments.configs import PAPER_BETA, PAPER_ROWS, get_config

    last = lambda c: c.search.beta0 + c.search.beta_step * (c.n_trials - 1)  # noqa: E731
    for name, trials in (("branin", 100), ("hartmann", 40)):
        base, paper = get_config(name), get_config(name, protocol="paper")
        assert paper.n_trials == trials and len(paper.train_seeds) >= 5
        # the authors' benchmark datasets (80 x 32 Branin, 100 x 32 Hartmann); the default keeps 1500 x 64
        assert (paper.n_tasks, paper.points_per_task) == {"branin": (80, 32), "hartmann": (100, 32)}[name]
        assert (base.n_tasks, base.points_per_task) == (1500, 64)
        assert paper.search.n_jitter == 0 and paper.search.n_previous == 1
        # the chosen end points over the paper's trial count, else the default schedule's
        beta0, beta_last = PAPER_BETA.get(name, (base.search.beta0, last(base)))
        assert np.isclose(paper.search.beta0, beta0) and np.isclose(last(paper), beta_last)
        for row, b0, b1 in paper.row_beta:  # a row's own schedule spans the paper's trials too
            own = paper.scaled(search=paper.search_for(row))
            assert np.isclose(own.search.beta0, b0) and np.isclose(last(own), b1)
        assert paper.search_for("Reptile") == paper.search
        # a validation grid over one row's schedule (sensitivity --method F-PACOH) evaluates the schedule it
        # names, not the row's chosen one
        grid = dataclasses.replace(paper.search, beta0=7.0, beta_step=-0.25)
        for row, b0, _ in paper.row_beta:
            assert paper.scaled(search=grid).search_for(row).beta0 == b0
            assert paper.with_search(grid).search_for(row) == grid
        assert paper.loss_variant_row() in PAPER_ROWS[name] and "OCCAM" in PAPER_ROWS[name]
    # Hartmann's OCCAM rows run the loss chosen on validation (NLL), the default keeps the paper's MSE
    assert get_config("hartmann", protocol="paper").occam_loss == "nll"
    assert get_config("hartmann").occam_loss == get_config("branin", protocol="paper").occam_loss == "mse"
    robot = get_config("racecar", protocol="paper")
    assert robot.test_set == "in_distribution" and len(robot.train_seeds) >= 3
    # the quadruped runs one evaluation seed per trained model; the other robots keep their configs'
    assert get_config("quadruped", protocol="paper").seeds == (0,) and robot.seeds == get_config("racecar").seeds
    # the car under the original code's braking and crash rules; the default keeps the project's
    car, default_car = run.system_of(robot), run.system_of(get_config("racecar"))
    assert (car.braking, car.crash_rule) == ("steer", "final")
    assert (default_car.braking, default_car.crash_rule) == ("curvature", "any_step")
    # under those rules the car's safe mode is its own (chosen on validation): the paper search with a small
    # safe set, the improvement test and the warm start; the paper-search row is the same search without it
    from experiments.configs import PAPER_SAFE_MODE

    over, warm = PAPER_SAFE_MODE["racecar"]
    assert robot.warm_start == warm and robot.search.safe_mode and robot.search != get_config("racecar").search
    assert all(getattr(robot.search, k) == v for k, v in over.items())
    assert robot.search.paper() == get_config("racecar").search.paper()
    assert get_config("quadrotor", protocol="paper").search == get_config("quadrotor").search
    with pytest.raises(ValueError, match="protocol"):
        get_config("branin", protocol="nope")


def test_paper_runs_the_papers_rows_and_trains_the_nll_model_only_where_a_row_runs_it(tmp_path):
    """supp. Table 10's five rows (with the other loss beside OCCAM) on the benchmarks; Table 11's six rows
    (L1-adaptive on the quadrotor only) and the paper's search on the robots, which then need no NLL
    training; rows named with --only still decide."""
    from experiments.configs import get_config

    table11 = {"Nominal", "LK-GP", "Reptile", "OCCAM (context-only)", "OCCAM"}
    for name in ("racecar", "quadrotor", "quadruped"):
        stages, rows = run.paper_plan(get_config(name, protocol="paper"), tmp_path)
        assert stages == ["dataset", "train", "train-baselines", "eval", "eval-ood"]
        assert set(rows) == table11 | {"OCCAM (paper)"} | ({"L1-adaptive"} if name == "quadrotor" else set())
        stages, _ = run.paper_plan(get_config(name, protocol="paper"), tmp_path, ["OCCAM", "OCCAM (NLL loss)"])
        assert "train-nll" in stages
    for name, variant in (("branin", "OCCAM (NLL loss)"), ("hartmann", "OCCAM (MSE loss)")):
        stages, rows = run.paper_plan(get_config(name, protocol="paper"), tmp_path)
        assert stages == ["dataset", "train", "train-nll", "train-baselines", "eval"]
        assert set(rows) == {"F-PACOH", "Reptile", "OCCAM (no-meta)", "OCCAM (context-only)", "OCCAM", variant}
    # Hartmann's OCCAM runs the NLL model, so its NLL training stays with any rows
    assert "train-nll" in run.paper_plan(get_config("hartmann", protocol="paper"), tmp_path, ["Reptile"])[0]


def test_occam_rows_run_the_model_of_the_configs_phase2_loss_and_the_other_loss_is_the_row_beside(smoke_results):
    """occam_loss='nll' (the paper protocol's Hartmann): OCCAM and context-only load the NLL trainings,
    'OCCAM (MSE loss)' the MSE ones with its own schedule; the default keeps MSE with the NLL row beside."""
    from experiments.configs import get_config
    from occam_jax import checkpoint

    assert run.main(["train-nll", "--system", "branin", "--smoke", "--results", str(smoke_results.parent),
                     "--no-progress"]) == 0
    base = get_config("branin", smoke=True)
    system = run.system_of(base)
    nll = base.scaled(occam_loss="nll", row_beta=(("OCCAM (MSE loss)", 2.0, -1.0),))
    rows = ["OCCAM", "OCCAM (context-only)", "OCCAM (MSE loss)", "OCCAM (NLL loss)"]
    loaded = {k: checkpoint.load_model(run.model_dir(smoke_results, base.train_seeds[0], k))
              for k in ("model", "model_nll")}
    assert not np.allclose(loaded["model"].prior_mean, loaded["model_nll"].prior_mean)  # the test can tell them apart
    for cfg, occam_kind, variant, variant_kind in ((nll, "model_nll", "OCCAM (MSE loss)", "model"),
                                                   (base, "model", "OCCAM (NLL loss)", "model_nll")):
        built = run.methods(cfg, smoke_results, system, rows)
        assert set(built) == {"OCCAM", "OCCAM (context-only)", variant}
        for row, kind in (("OCCAM", occam_kind), ("OCCAM (context-only)", occam_kind), (variant, variant_kind)):
            np.testing.assert_array_equal(built[row].adapters[0].model.prior_mean, loaded[kind].prior_mean)
    assert nll.search_for("OCCAM (MSE loss)").beta0 == 2.0 and nll.search_for("OCCAM").beta0 == base.search.beta0
    with pytest.raises(ValueError, match="phase-2 loss"):
        base.scaled(occam_loss="l1").occam_model()


def test_paper_prints_an_estimate_for_every_system_of_make_paper():
    from experiments.configs import PAPER_MINUTES

    for name in ("branin", "hartmann", "racecar", "quadrotor", "quadruped"):  # the Makefile's PAPER_SYSTEMS
        line = run.paper_estimate(name)
        assert f"about {sum(PAPER_MINUTES[name].values()):.0f} min" in line and "eval" in line
    assert "no measured" in run.paper_estimate("rocket")


def test_stage_times_are_kept_after_every_stage(tmp_path):
    # an interrupted run keeps the times of the stages it finished; a later run gets its own entry
    from experiments.run import record_timings

    first = record_timings(tmp_path, "paper", {"dataset": 10.0})
    assert record_timings(tmp_path, "paper", {"dataset": 10.0, "train": 5.0}, first) == first
    second = record_timings(tmp_path, "paper", {"dataset": 0.1})
    runs = __import__("json").loads((tmp_path / "timings.json").read_text())
    assert (first, second) == (0, 1) and len(runs) == 2
    assert runs[0]["stages"] == {"dataset": 10.0, "train": 5.0} and runs[0]["total_s"] == 15.0
    assert runs[1]["stages"] == {"dataset": 0.1}
