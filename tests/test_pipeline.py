"""The command-line pipeline end to end on a tiny Branin, and its error handling."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import run

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def smoke_results(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    assert run.main(["all", "--system", "branin", "--smoke", "--results", str(out), "--no-progress"]) == 0
    return out / "branin"


def test_pipeline_writes_dataset_checkpoint_tables_and_plots(smoke_results):
    r = smoke_results
    for f in ("dataset/dataset.npz", "model/model.json", "model_phase1/model.json", "table.md", "table.csv",
              "search.md", "best_per_trial.png", "training.png", "eval/occam.npz"):
        assert (r / f).exists(), f
    table = (r / "table.md").read_text()
    for method in ("OCCAM", "OCCAM (no-meta)", "OCCAM (context-only)"):
        assert f"| {method} |" in table
    assert (r / "best_per_trial.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluation_values_are_the_true_function_at_the_chosen_gains(smoke_results):
    ep = run.load_episode(smoke_results / "eval" / "occam.npz")
    params = np.asarray(__import__("json").loads((smoke_results / "eval" / "test_params.json").read_text())["params"])
    from sims import get_system

    s = get_system("branin")
    f = s.evaluate(ep.gains, params[:, None, None, :])
    np.testing.assert_allclose(ep.metrics[..., 0], f, rtol=1e-5)
    assert np.all(s.gains.contains(ep.gains.reshape(-1, 2)))


def test_rerunning_eval_reuses_finished_methods(smoke_results):
    before = (smoke_results / "eval" / "occam.npz").stat().st_mtime_ns
    assert run.main(["eval", "--system", "branin", "--smoke", "--results", str(smoke_results.parent),
                     "--no-progress"]) == 0
    assert (smoke_results / "eval" / "occam.npz").stat().st_mtime_ns == before


def test_cli_errors_are_clear(tmp_path):
    p = subprocess.run([sys.executable, "-m", "experiments.run", "train", "--system", "rocket"], cwd=ROOT,
                       capture_output=True, text=True)
    assert p.returncode == 2 and "rocket" in p.stderr
    p = subprocess.run([sys.executable, "-m", "experiments.run", "train", "--system", "branin", "--results",
                        str(tmp_path)], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 2 and "dataset not found" in p.stderr
    p = subprocess.run([sys.executable, "-m", "experiments.run", "dataset", "--system", "branin", "--n-tasks", "5",
                        "--results", str(tmp_path)], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 2 and "--n-tasks" in p.stderr


def test_n_tasks_runs_another_dataset_size_in_its_own_folder(tmp_path):
    assert run.main(["dataset", "--system", "branin", "--smoke", "--n-tasks", "40", "--results", str(tmp_path),
                     "--no-progress"]) == 0
    data = np.load(tmp_path / "branin_40tasks" / "dataset" / "dataset.npz")
    assert data["gains"].shape[0] == 40 and not (tmp_path / "branin").exists()
