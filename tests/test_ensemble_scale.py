"""benchmarks/research/ensemble_scale.py: the sampler against the recording, pre-training improves
the held-out model quality over no pre-training, the curve's files, a resumed run, a dynamic
env."""

from __future__ import annotations

import json
import re

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401
from benchmarks.research import ensemble_scale as es
from benchmarks.research import model_quality as mq

torch.set_num_threads(1)
ENV = "NCPA-StaticSI-v0"


@pytest.fixture(scope="module")
def recording():
    train = mq.record(ENV, episodes=32, closed_fraction=0.25, seed=0, steps=5, batch=32)
    test = mq.record(ENV, episodes=8, closed_fraction=0.25, seed=mq.EVAL_SEED, steps=5, batch=8)
    return train, test


def test_the_sampler_gathers_the_recorded_transitions(recording):
    data, _ = recording
    sampler = es.Sampler(data, n_members=3, bootstrap=True, seed=0)
    tr = data.transitions()
    assert len(sampler) == len(tr["action"])
    idx = torch.arange(len(sampler))
    b = sampler.batch(idx)
    for key in ("images", "prev_action", "action", "next_image"):
        np.testing.assert_array_equal(b[key].numpy(), tr[key])
    w = b["weights"].numpy()
    assert w.shape == (len(sampler), 3) and (w >= 0).all() and 0.8 < w.mean() < 1.2
    assert es.Sampler(data, 3, bootstrap=False).batch(idx).get("weights") is None


def test_default_marks_start_at_zero_and_end_at_the_budget():
    marks = es.default_marks(50_000, every=20_000)
    assert marks[0] == 0 and marks[-1] == 50_000 and 40_000 in marks
    assert marks == sorted(set(marks))


@pytest.mark.training
def test_pretraining_on_a_small_recording_beats_no_pretraining(recording):
    """The held-out explained fraction at steps >= 1 after 300 Adam steps of pre-training is well
    above the untrained model's, and the training loss falls."""
    from po4ncpa_agent import PO4NCPA

    train, test = recording
    env = gym.make(ENV)
    _, cfg = mq.parse_config("cpu-30min:ensemble_size=2,lr_dynamics=0.001")
    agent = PO4NCPA(env, cfg, verbose=0)
    tr = test.transitions()
    sel = tr["step"] >= 1
    curve = []

    def on_mark(model, info):
        pred = mq.predict_batched(model, tr["images"][sel], tr["prev_action"][sel],
                                  tr["action"][sel])
        curve.append((info["steps"], info["loss"],
                      mq.explained(pred, tr["images"][sel, 0], tr["next_image"][sel])))

    out = es.pretrain(agent, train, steps=300, marks=[0, 20, 300], on_mark=on_mark)
    assert out["steps"] == 300 and [c[0] for c in curve] == [0, 20, 300]
    (_, _, before), (_, early_loss, _), (_, late_loss, after) = curve
    assert after > before + 0.3 and after > 0.0, curve
    assert late_loss < early_loss, curve


@pytest.mark.training
def test_the_command_writes_the_curve_the_figure_and_a_checkpoint(tmp_path):
    out, fig, ckpt = tmp_path / "c.json", tmp_path / "c.png", tmp_path / "c.pt"
    assert es.main(["--train-episodes", "16", "--eval-episodes", "6", "--sign-states", "8",
                    "--train-score-episodes", "4", "--steps", "60", "--marks", "0", "30",
                    "--cache", "none", "--json", str(out), "--figure", str(fig),
                    "--checkpoint", str(ckpt)]) == 0
    run = json.loads(out.read_text())["runs"][ENV]
    assert [c["steps"] for c in run["curve"]] == [0, 30, 60]  # the last point is the budget's
    for key in ("explained_step1+", "right_sign_n<=2", "model_gain_n<=4", "train_explained_step1+"):
        assert np.isfinite(run["curve"][-1][key])
    assert fig.stat().st_size > 10_000
    state = torch.load(ckpt, weights_only=False)
    assert state["steps"] == 60 and state["env"] == ENV and state["config"]["ensemble_size"] == 1

    # --resume continues the run: weights, Adam state, steps, training time and curve
    common = ["--train-episodes", "16", "--eval-episodes", "6", "--sign-states", "8",
              "--train-score-episodes", "4", "--cache", "none", "--json", str(out),
              "--checkpoint", str(ckpt)]
    assert es.main(common + ["--steps", "100", "--marks", "0", "30", "80",
                             "--resume", str(ckpt)]) == 0
    resumed = json.loads(out.read_text())["runs"][ENV]["curve"]
    assert [c["steps"] for c in resumed] == [0, 30, 60, 80, 100]
    assert resumed[:3] == run["curve"]
    assert resumed[3]["train_seconds"] > resumed[2]["train_seconds"]
    assert torch.load(ckpt, weights_only=False)["steps"] == 100


@pytest.mark.parametrize("extra, match", [
    (["--config", "cpu-30min:ensemble_size=2,lr_dynamics=0.001"], "another config.*ensemble_size"),
    (["--steps", "50"], "has 60 steps already"),
    (["--env", "NCPA-StaticPC-v0"], "trained on NCPA-StaticSI-v0"),
])
def test_resume_refuses_another_run(tmp_path, capsys, extra, match):
    """A checkpoint of another config, env or budget is refused, naming the difference, and the
    run's files are left as they were."""
    from po4ncpa_agent import PO4NCPA

    out, ckpt = tmp_path / "c.json", tmp_path / "c.pt"
    _, cfg = mq.parse_config(es.DEFAULT_CONFIG)
    es.save_checkpoint(ckpt, PO4NCPA(gym.make(ENV), cfg, verbose=0), ENV, 60)
    out.write_text(json.dumps({"runs": {}}))
    before = ckpt.read_bytes(), out.read_text()
    args = ["--train-episodes", "4", "--eval-episodes", "4", "--sign-states", "4",
            "--train-score-episodes", "2", "--steps", "100", "--cache", "none",
            "--json", str(out), "--resume", str(ckpt)]
    with pytest.raises(SystemExit):
        es.main(args + extra)
    assert re.search(match, capsys.readouterr().err)
    assert (ckpt.read_bytes(), out.read_text()) == before


@pytest.mark.training
def test_a_dynamic_env_gets_the_curve_without_the_sign_test(tmp_path, capsys):
    """A dynamic env has no fixed truth for the sign test: the curve has the explained fractions
    only; a recording that would hold the held-out seeds 100 / 101 is refused."""
    dyn = "NCPA-DynamicSI-v0"
    with pytest.raises(SystemExit):
        es.main(["--env", dyn, "--train-episodes", "200", "--steps", "10", "--cache", "none"])
    assert "held-out 100 / 101" in capsys.readouterr().err
    out = tmp_path / "d.json"
    assert es.main(["--env", dyn, "--record-seed", "10000000", "--train-episodes", "16",
                    "--eval-episodes", "6", "--train-score-episodes", "4", "--steps", "40",
                    "--marks", "0", "40", "--cache", "none", "--json", str(out)]) == 0
    run = json.loads(out.read_text())["runs"][dyn]
    assert run["true_gain"] == {} and [c["steps"] for c in run["curve"]] == [0, 40]
    last = run["curve"][-1]
    assert np.isfinite(last["explained_step1+"]) and "right_sign_n<=2" not in last
    assert "right sign" not in es.table(run)


@pytest.mark.training
def test_algorithm_1_starts_from_a_pretrained_ensemble(recording, tmp_path):
    """"Pre-trained in simulation": the file that the pre-training writes loads into a new agent
    (weights and Adam state, the agent's learning rate), Algorithm 1 runs on from it and its
    checkpoint names the pre-training; a different layout, env or file is refused, naming why."""
    from po4ncpa_agent import PO4NCPA
    from po4ncpa_agent.cli import main as po4ncpa

    train, _ = recording
    spec = "cpu-30min:ensemble_size=1,lr_dynamics=0.001"
    _, cfg = mq.parse_config(spec)
    pre = PO4NCPA(gym.make(ENV), cfg, verbose=0)
    es.pretrain(pre, train, steps=40)
    path = tmp_path / "pre.pt"
    es.save_checkpoint(path, pre, ENV, 40)

    agent = PO4NCPA(ENV, cfg.replace(lr_dynamics=3e-4, warmup_episodes=1, dynamics_iterations=2,
                                     policy_iterations=2), verbose=0)
    assert agent.load_pretrained_dynamics(path) == 40
    for mine, theirs in zip(agent.dynamics.state_dict().values(), pre.dynamics.state_dict().values()):
        torch.testing.assert_close(mine, theirs)
    state = agent.dynamics_optimizer.state_dict()
    assert state["state"] and state["param_groups"][0]["lr"] == 3e-4
    agent.learn(2)
    out = tmp_path / "agent.pt"
    agent.save(out)
    assert PO4NCPA.load(out).pretrained_dynamics == {"path": str(path), "env": ENV, "steps": 40}

    with pytest.raises(ValueError, match="layout differs.*ensemble_size: file 1, agent 2"):
        PO4NCPA(ENV, cfg.replace(ensemble_size=2), verbose=0).load_pretrained_dynamics(path)
    with pytest.raises(ValueError, match="pre-trained on NCPA-StaticSI-v0, not on"):
        PO4NCPA("NCPA-StaticPC-v0", cfg, verbose=0).load_pretrained_dynamics(path)
    with pytest.raises(FileNotFoundError, match="no such pre-trained dynamics file"):
        agent.load_pretrained_dynamics(tmp_path / "none.pt")
    torch.save({"dynamics": {}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a pre-trained dynamics file"):
        agent.load_pretrained_dynamics(tmp_path / "other.pt")
    with pytest.raises(SystemExit, match="--pretrained-dynamics: .*layout differs"):
        po4ncpa(["train", "--env", ENV, "--episodes", "1", "--pretrained-dynamics", str(path),
                 "--no-progress"])
