"""benchmarks/research/model_quality.py: the metrics on hand cases, the sign test's truth, a comparison."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401
from benchmarks.research import model_quality as mq

torch.set_num_threads(1)
ENV = "NCPA-StaticSI-v0"


@pytest.fixture(scope="module")
def data():
    return mq.record(ENV, episodes=6, closed_fraction=0.34, seed=mq.EVAL_SEED, steps=5, batch=6)


def test_explained_fraction_on_hand_cases(data):
    tr = data.transitions()
    cur, nxt = tr["images"][:, 0], tr["next_image"]
    assert mq.explained(cur, cur, nxt) == 0.0
    assert mq.explained(nxt, cur, nxt) == 1.0
    assert mq.explained(cur + 2 * (nxt - cur), cur, nxt) == pytest.approx(0.0, abs=1e-5)
    with pytest.raises(ValueError, match="undefined"):
        mq.explained(cur, cur, cur)


def test_dataset_is_seeded_and_consistent(data):
    again = mq.record(ENV, episodes=6, closed_fraction=0.34, seed=mq.EVAL_SEED, steps=5, batch=4)
    np.testing.assert_allclose(again.frames, data.frames, atol=1e-4)  # BLAS rounding only
    assert data.frames.shape == (6, 6, 33, 33) and data.closed.sum() == 2
    tr = data.transitions()
    # o_{t-1} of step 0 is o_0, as the env reports it; o_{t+1} of step t is o_t of step t + 1
    np.testing.assert_array_equal(tr["images"][0, 1], tr["images"][0, 0])
    np.testing.assert_array_equal(tr["next_image"][0], tr["images"][1, 0])
    np.testing.assert_array_equal(tr["prev_action"][1], tr["action"][0])


def test_the_sign_test_truth_ranks_the_correcting_command_first(data):
    env = gym.make(ENV)
    u = env.unwrapped
    order = mq.radial_orders(u.mode_indices)
    states = mq.sign_states(data, 12, seed=0)
    cand = mq.sign_candidates(data, states, np.asarray(u.core.z_max), (order % 2 == 0) & (order <= 2))
    true = mq.true_rewards(env, data, states, cand)
    assert (true.argmax(axis=1) == 0).mean() >= 0.9  # +e corrects: the best of +e, -e, 0
    assert (true[:, 1] < true[:, 2]).all()  # -e doubles the error: worse than doing nothing


@pytest.mark.training
def test_the_optics_model_beats_the_paper_layout_on_a_small_dataset(data):
    env = gym.make(ENV)
    train_set = mq.record(ENV, episodes=24, closed_fraction=0.25, seed=0, steps=5, batch=24)
    tr = data.transitions()
    step1 = tr["step"] >= 1
    figures = {}
    for spec in ("cpu-30min:ensemble_size=2", "optics:optics_zonal_iterations=0"):
        _, cfg = mq.parse_config(spec)
        model, info = mq.train(env, cfg, train_set, minutes=0.5, max_steps=150, progress=False)
        assert info["steps"] == 150
        pred = mq.predict_batched(model, tr["images"], tr["prev_action"], tr["action"])
        figures[spec] = mq.explained(pred[step1], tr["images"][step1, 0], tr["next_image"][step1])
    old, new = figures.values()
    assert new > old + 0.2, figures


def test_config_specs_are_checked():
    label, cfg = mq.parse_config("paper:dyn_hidden=64,ensemble_size=2")
    assert cfg.dyn_hidden == 64 and cfg.ensemble_size == 2 and label.startswith("paper")
    with pytest.raises(ValueError, match="unknown preset"):
        mq.parse_config("nope")
    with pytest.raises(ValueError, match="FIELD=VALUE"):
        mq.parse_config("paper:dyn_hidden")


@pytest.mark.training
def test_the_learning_curve_rises_with_pretraining_on_a_recording(data, tmp_path):
    """``--curve``: the ensemble pre-trained on a small recording scores at each mark; the
    explained fraction after 300 Adam steps beats the one after 5 (what pre-training buys), and
    the JSON and the figure are written."""
    import json

    out, fig = tmp_path / "curve.json", tmp_path / "curve.png"
    assert mq.main(["--configs", "cpu-30min:ensemble_size=2", "--train-episodes", "24",
                    "--eval-episodes", "6", "--sign-states", "8", "--max-steps", "300",
                    "--train-minutes", "5", "--curve", "5", "300", "--cache", "none",
                    "--json", str(out), "--figure", str(fig), "--no-progress"]) == 0
    curve = json.loads(out.read_text())["results"]["cpu-30min:ensemble_size=2"]["curve"]
    assert [row["steps"] for row in curve] == [5, 300]
    assert all(row["cpu_seconds"] > 0 for row in curve)
    assert curve[1]["explained_step1+"] > curve[0]["explained_step1+"] + 0.1, curve
    assert fig.stat().st_size > 10_000
