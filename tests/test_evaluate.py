"""The evaluation loop's crash semantics and the robot table, on a toy system with known answers."""
import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from experiments import report
from occam_jax.adapters import NominalAdapter, occam
from occam_jax.evaluate import Episode, balanced_chunk, evaluate
from occam_jax.model import ModelConfig, init_model
from occam_jax.search import SearchConfig
from toys import SCALERS, SYSTEM


def test_a_crash_ends_the_run_and_is_never_observed():
    cfg = ModelConfig.for_system(SYSTEM, hidden=(8,), n_bases=3, encoder_hidden=(4,), latent_dim=2)
    model = init_model(cfg, SCALERS, jax.random.PRNGKey(0))
    adapter = occam(model, SearchConfig(n_samples=16, n_previous=4))
    ep = evaluate(SYSTEM, adapter, np.full((1, 1), 0.5, np.float32), jnp.zeros((1, 0)), [0], 6,
                  progress=False)
    # trial t runs segment t+1; segment 3 (trial 2) crashes
    np.testing.assert_array_equal(ep.alive[0, 0], [True, True, True, False, False, False])
    np.testing.assert_array_equal(ep.crashed[0, 0], [False, False, True, False, False, False])
    assert ep.launched[0, 0]
    w = ep.weights[0, 0]
    assert not np.allclose(w[0], w[1]) and not np.allclose(w[1], w[2])  # trials 0 and 1 were observed
    for t in range(3, 6):  # the crashed trial and everything after it: no update
        np.testing.assert_array_equal(w[t], w[2])
    # the history the model saw is the real segment log: the count of the segment before
    np.testing.assert_array_equal(ep.metrics[0, 0, :, 1], np.arange(1, 7))


def test_launch_failure_is_reported():
    s = dataclasses.replace(SYSTEM, crash_at=0)
    ep = evaluate(s, NominalAdapter(jnp.asarray([0.5])), np.full((2, 1), 0.5, np.float32),
                  jnp.zeros((2, 0)), [0, 1], 3, progress=False)
    assert not ep.launched.any() and not ep.alive.any()


def test_robot_table_counts_crashes_and_zeroes_crashed_rewards():
    T = 4
    alive = np.array([[[1, 1, 1, 1]], [[1, 1, 0, 0]]], bool)
    crashed = np.array([[[0, 0, 0, 0]], [[0, 1, 0, 0]]], bool)
    reward = np.array([[[1.0, 2.0, 3.0, 4.0]], [[5.0, 6.0, 7.0, 8.0]]])
    z = np.zeros((2, 1, T, 1))
    ep = Episode(z, z, reward, reward, reward, crashed, alive, z, reward, crashed, np.ones((2, 1), bool))
    row = report.robot_rows({"m": ep}, last_k=2)[0]
    assert row["crash %"] == "50.0"
    # run 1: (3+4)/2 = 3.5; run 2 crashed in trial 1, so its last two count 0 -> mean 1.75
    assert row["final reward (last 2, crash = 0)"].startswith("1.750")
    assert row["final reward (runs without crash)"].startswith("3.500")


def test_gain_class_table_counts_the_trials_each_run_ran_before_its_crash():
    # gains (R=3, S=1, T=4, 1) classified by sign; run 2 crashed in trial 1, run 3 never launched
    gains = np.array([[1, 1, -1, 1], [-1, -1, 1, 1], [1, 1, 1, 1]], np.float32).reshape(3, 1, 4, 1)
    alive = np.array([[1, 1, 1, 1], [1, 1, 0, 0], [0, 0, 0, 0]], bool).reshape(3, 1, 4)
    z = np.zeros((3, 1, 4))
    ep = Episode(gains, z, z, z, z, z.astype(bool), alive, z, z, z.astype(bool), np.array([[1], [1], [0]], bool))
    row = report.gain_class_rows({"m": ep}, ("neg", "pos"), lambda g: (g[..., 0] > 0).astype(int))[0]
    # 6 trials ran: run 1 (pos, pos, neg, pos), run 2 (neg, neg) -> 3 neg, 3 pos
    assert row == {"method": "m", "trials": 6, "neg": "50.0%", "pos": "50.0%"}


def test_chunks_are_as_few_as_the_limit_allows_and_pad_less_than_one_row_per_call():
    for n in (1, 7, 200, 256, 257, 360, 512, 513, 5000):
        for limit in (1, 64, 256):
            size = balanced_chunk(n, limit)
            calls = -(-n // size)
            assert size <= limit and calls == -(-n // limit)  # no more calls than the limit forces
            assert calls * size - n < calls  # the padding is under one row per call
    assert balanced_chunk(360, 256) == 180


def test_an_evaluation_in_several_calls_equals_one_call():
    cfg = ModelConfig.for_system(SYSTEM, hidden=(8,), n_bases=3, encoder_hidden=(4,), latent_dim=2)
    adapter = occam(init_model(cfg, SCALERS, jax.random.PRNGKey(0)), SearchConfig(n_samples=16, n_previous=4))
    params = np.linspace(0.1, 0.9, 5, dtype=np.float32)[:, None]
    one, split = (evaluate(SYSTEM, adapter, params, jnp.zeros((5, 0)), [0, 1], 4, chunk=c, progress=False)
                  for c in (10, 3))
    for a, b in zip(one, split):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)


class NominalAfterSearch(NamedTuple):
    """Runs OCCAM's whole search and belief update but always proposes the nominal gains."""

    inner: Any
    gains_unit: jax.Array

    def init(self, context, key):
        return self.inner.init(context, key)

    def propose(self, state, context, key):
        _, state, info = self.inner.propose(state, context, key)
        return self.gains_unit, state, info

    def observe(self, state, gains_unit, metrics_raw, valid, key):
        return self.inner.observe(state, gains_unit, metrics_raw, valid, key)


def test_equal_gains_give_equal_bits_whichever_adapter_chose_them():
    """The physics is one program shared by every adapter: an adapter that computes a whole search
    and then runs the nominal gains measures exactly what the Nominal row measures."""
    system = dataclasses.replace(SYSTEM, crash_at=1000)
    cfg = ModelConfig.for_system(system, hidden=(8,), n_bases=3, encoder_hidden=(4,), latent_dim=2)
    nominal = NominalAdapter(jnp.asarray([0.3]))
    searching = NominalAfterSearch(occam(init_model(cfg, SCALERS, jax.random.PRNGKey(0)),
                                         SearchConfig(n_samples=16, n_previous=4)), nominal.gains_unit)
    params = np.linspace(0.1, 0.9, 6, dtype=np.float32)[:, None]
    a, b = (evaluate(system, ad, params, jnp.zeros((6, 0)), [0, 1], 5, progress=False) for ad in (nominal, searching))
    for field in ("gains", "metrics", "reward", "alive"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.predicted, b.predicted)  # the second adapter did predict


def test_benchmark_curve_table_averages_the_paper_windows_over_runs_and_training_seeds():
    # value per trial = trial index (seed 0) and trial index + 2 (seed 1), 3 runs x 2 run seeds, 100 trials
    T = 100
    def ep(offset):
        m = np.broadcast_to(np.arange(T, dtype=float) + offset, (3, 2, T)).copy()[..., None]
        z = np.zeros((3, 2, T))
        return Episode(z, m, z, z, z, z.astype(bool), z.astype(bool), z, z, z.astype(bool), np.ones((3, 2), bool))
    rows = report.benchmark_curve_rows("branin", {"OCCAM": [ep(0.0), ep(2.0)], "new": [ep(0.0)]})
    occam = {r["trials"]: r for r in rows if r["method"] == "OCCAM"}
    # trials 15-19: mean 17 on seed 0, 19 on seed 1 -> 18 pooled, between seeds 18 ± 1
    assert occam["15-19"]["ours: value"] == "18" and occam["15-19"]["between training seeds"] == "18 ± 1"
    assert occam["15-19"]["paper (read off supp. Fig. 1)"] == "3.2"
    assert occam["0"]["ours: value"] == "1" and occam["95-99"]["ours: value"] == "98"
    # a method the paper has no curve for is read at OCCAM's windows, with no paper value
    new = [r for r in rows if r["method"] == "new"]
    assert [r["trials"] for r in new] == list(occam) and {r["paper (read off supp. Fig. 1)"] for r in new} == {"-"}
    # Hartmann's unit is 1e-4, and a read-off band prints as a range
    h = report.benchmark_curve_rows("hartmann", {"Reptile": [ep(0.0)]})
    assert h == [{"method": "Reptile", "trials": "0-39", "ours: value (x 1e-4)": f"{19.5e4:.3g}",
                  "between training seeds": "-", "paper (read off supp. Fig. 1) (x 1e-4)": "1-2"}]
