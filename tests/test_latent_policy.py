"""po4ncpa_agent.latent_policy: the PO4NCPA policy on the optics model's tracked state, on the real env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401
from benchmarks.registry import make_agent
from benchmarks.agents import parse_agent_specs
from po4ncpa_agent import LatentPolicyAgent, LatentPolicyConfig
from po4ncpa_agent.cli import main as po4ncpa_main
from po4ncpa_agent.control_law import LatentActor
from po4ncpa_agent.controller import TrackedController
from po4ncpa_agent.latent_policy import imagined_return
from po4ncpa_agent.optics_model import OpticsDynamics
from po4ncpa_agent.tracked_config import TrackedConfig

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def env():
    return gym.make("NCPA-DynamicSI-v0", max_episode_steps=10)


@pytest.fixture(scope="module")
def model(env):
    return OpticsDynamics.from_env(env, extra_modes=10)


def test_an_untrained_actor_commands_nothing(model):
    actor = LatentActor(model.n_modal, model.n_commands, hidden=16)
    z = torch.randn(4, model.n_modal)
    assert torch.equal(actor(z, torch.zeros(4, model.n_commands)), torch.zeros(4, model.n_commands))


@pytest.mark.slow
def test_a_dm_input_actor_ignores_the_extra_modes(model):
    actor = LatentActor(model.n_modal, model.n_commands, hidden=8, inputs="dm")
    torch.nn.init.normal_(actor.linear.weight)
    z, d = torch.randn(3, model.n_modal), torch.zeros(3, model.n_commands)
    moved = z.clone()
    moved[:, model.n_commands:] += 1.0
    torch.testing.assert_close(actor(z, d), actor(moved, d))
    assert not torch.equal(actor(z, d), actor(2 * z, d))
    with pytest.raises(ValueError, match="inputs"):
        LatentActor(model.n_modal, model.n_commands, inputs="images")


def test_the_imagined_step_is_the_env_clip_and_the_models_image(model, env):
    """One imagined step of an actor commanding -z: the DM modes of the state are removed (up to the
    clip), and the return is the env's reward of the model's image of the moved state."""
    class Integrator(torch.nn.Module):
        n_modal, n_commands = model.n_modal, model.n_commands

        def forward(self, z, d):
            return -z[:, : model.n_commands]

    z = torch.cat([0.1 * torch.randn(3, model.n_commands), torch.randn(3, model.n_extra)], 1)
    z[0, 0] = 1.5  # beyond the stroke: the action is clipped to -1, the state keeps 0.5
    ret = imagined_return(model, Integrator(), z, torch.zeros(3, model.n_commands), 1,
                          env.unwrapped.reward_fn)
    moved = z.clone()
    moved[:, : model.n_commands] = 0
    moved[0, 0] = 0.5
    torch.testing.assert_close(ret, env.unwrapped.reward_fn(model.render(moved)))


@pytest.mark.slow
def test_actor_steps_approach_the_integrators_return(env, model):
    """Adam steps through the optics model alone take an actor from zero to more than half-way to
    the return of the exact correction -z of held-out states (seeded; measured 73 %)."""
    agent = LatentPolicyAgent(env, LatentPolicyConfig(hidden=16, batch_size=64, lr=3e-3), model=model)
    g = torch.Generator().manual_seed(0)
    z = torch.cat([0.1 * torch.randn(600, model.n_commands, generator=g),
                   0.3 * torch.randn(600, model.n_extra, generator=g)], 1)
    agent._states, agent._positions = z[100:], torch.zeros(500, model.n_commands)
    held, d = z[:100], torch.zeros(100, model.n_commands)
    reward_fn = env.unwrapped.reward_fn
    corrected = held.clone()
    corrected[:, : model.n_commands] = 0
    with torch.no_grad():
        before = imagined_return(model, agent.actor, held, d, 2, reward_fn).mean()
        best = 2 * reward_fn(model.render(corrected)).mean()
    agent.train_actor(120)
    with torch.no_grad():
        after = imagined_return(model, agent.actor, held, d, 2, reward_fn).mean()
    assert (after - before) / (best - before) > 0.5


@pytest.mark.training
def test_learn_follows_the_continuing_schedule_and_round_trips(env, model, tmp_path):
    """4 episodes at flatten_dm_fraction 0.5: two from a flat DM, then two that continue; the
    tracked states after the probes are stored; save / load gives the same commands."""
    cfg = LatentPolicyConfig(hidden=16, batch_size=16, policy_iterations=2, flatten_dm_fraction=0.5)
    agent = LatentPolicyAgent(env, cfg, model=model, tensorboard_log=tmp_path / "tb")
    agent.learn(4, progress_bar=False, checkpoint_path=tmp_path / "a.pt", checkpoint_every=2)
    assert [h["flatten_dm"] for h in agent.history] == [1.0, 1.0, 0.0, 0.0]
    assert agent.num_timesteps == 40 and len(agent._states) == 2 * 4 + 2 * 10
    assert all(0.5 < h["strehl_last"] <= 1.0 for h in agent.history)
    loaded = LatentPolicyAgent.load(tmp_path / "a.pt")
    assert loaded.num_episodes == 4 and loaded.controller.env_id == "NCPA-DynamicSI-v0"
    obs, _ = env.reset(seed=5)
    for _ in range(8):
        a, _ = agent.predict(obs)
        b, _ = loaded.predict(obs)
        np.testing.assert_array_equal(a, b)
        obs, *_ = env.step(a)


@pytest.mark.training
def test_behind_the_vortex_the_checkpoint_stays_small_and_round_trips(tmp_path):
    """On a VVC env the model's vortex operators are not saved (rebuilt from the sampling in
    the checkpoint's model meta): a small file that loads without the env and acts the same."""
    env = gym.make("NCPA-StaticVVC-v0", max_episode_steps=8)
    model = OpticsDynamics.from_env(env, extra_modes=2)
    agent = LatentPolicyAgent(env, LatentPolicyConfig(hidden=8, batch_size=4, policy_iterations=1),
                              model=model)
    agent.learn(1, progress_bar=False, checkpoint_path=tmp_path / "v.pt")
    assert agent.figure_key == "coronagraphic_light_last"
    assert (tmp_path / "v.pt").stat().st_size < 1_500_000
    loaded = LatentPolicyAgent.load(tmp_path / "v.pt")
    assert loaded.model.coronagraph == "vortex"
    obs, _ = env.reset(seed=3)
    for _ in range(8):  # the same to float32 rounding (the products' blocking may differ)
        a, _ = agent.predict(obs)
        np.testing.assert_allclose(a, loaded.predict(obs)[0], rtol=0, atol=1e-6)
        obs, *_ = env.step(a)


@pytest.mark.training
def test_the_cli_the_spec_and_the_learning_curve(tmp_path):
    """``po4ncpa train-latent`` on static PC writes a checkpoint that the agent spec loads (with
    ``--forecast``'s wind, ``--dither`` and the calibration model of ``--extra-modes``) and
    ``po4ncpa plot`` draws (its history has PO4NCPA's keys, the coronagraphic light included)."""
    path = tmp_path / "cli.pt"
    assert po4ncpa_main(["train-latent", "--env", "NCPA-StaticPC-v0", "--env-kwargs",
                         '{"max_episode_steps": 8}', "--episodes", "1", "--hidden", "8",
                         "--policy-iterations", "1", "--checkpoint", str(path), "--no-progress",
                         "--threads", "1", "--forecast", "--extra-modes", "4",
                         "--dither", "0.03"]) == 0
    assert parse_agent_specs(f"po4ncpa-tracked:{path}") == [f"po4ncpa-tracked:{path}"]
    controller = make_agent(f"po4ncpa_tracked:{path}")
    assert isinstance(controller, TrackedController) and controller.action_dim == 55
    assert controller.env_id == "NCPA-StaticPC-v0" and controller.image_shape == (33, 33)
    est = controller.config.estimator
    assert est.forecast and est.wind == (0.0, 0.0)  # --forecast: a static env's wind
    assert controller.model.n_modal == 55 + 4 and est.dither == 0.03
    agent = LatentPolicyAgent.load(path)
    assert agent.figure_key == "coronagraphic_light_last"
    assert 0 < agent.history[0]["coronagraphic_light_last"] < 1
    assert po4ncpa_main(["plot", "--checkpoint", str(path), "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").stat().st_size > 10_000


@pytest.mark.training
def test_the_cli_sets_the_acquisition_and_its_relock(tmp_path):
    """``--acquisition fast-and-furious --relock-from flat --relock 1.4 --twin-of state
    --relock-twin --fit gauss-newton`` reach the saved controller's config, which the loaded
    agent rebuilds; ``--law integrator`` saves the integrator's controller at once, and training
    flags with it are refused."""
    path = tmp_path / "acq_cli.pt"
    assert po4ncpa_main(["train-latent", "--env", "NCPA-DynamicSI-v0", "--env-kwargs",
                         '{"remove_tip_tilt": false, "r0": 30, "max_episode_steps": 22}',
                         "--episodes", "1", "--hidden", "8", "--policy-iterations", "1",
                         "--acquisition", "fast-and-furious", "--relock-from", "flat",
                         "--relock", "1.4", "--twin-of", "state", "--relock-twin", "--fit", "gauss-newton",
                         "--checkpoint", str(path), "--no-progress", "--threads", "1"]) == 0
    config = LatentPolicyAgent.load(path).controller.config
    assert config.supervisor.acquisition == "fast-and-furious" and config.supervisor.relock_twin
    assert config.supervisor.relock_from == "flat" and config.supervisor.relock == 1.4
    assert config.estimator.twin_of == "state" and config.estimator.fit == "gauss-newton"
    integrator = tmp_path / "integrator.pt"
    assert po4ncpa_main(["train-latent", "--env", "NCPA-DynamicPC-v0", "--law", "integrator",
                         "--extra-modes", "4", "--gain", "0.8", "--checkpoint", str(integrator)]) == 0
    saved = TrackedController.load(integrator)
    assert saved.actor is None and saved.config.control.gain == 0.8 and saved.model.n_extra == 4
    assert saved.config.estimator.forecast and saved.env_id == "NCPA-DynamicPC-v0"
    with pytest.raises(ValueError, match="holds no trained policy"):
        LatentPolicyAgent.load(integrator)
    with pytest.raises(SystemExit, match="--law integrator trains nothing: --hidden do not apply"):
        po4ncpa_main(["train-latent", "--env", "NCPA-DynamicPC-v0", "--law", "integrator",
                      "--hidden", "8", "--checkpoint", str(integrator)])


def test_bad_input_is_refused(env, model, tmp_path):
    with pytest.raises(ValueError, match="horizon"):
        LatentPolicyConfig(horizon=(3, 2))
    with pytest.raises(ValueError, match="lr"):
        LatentPolicyConfig(lr_final=0.0)
    with pytest.raises(ValueError, match="actor_inputs"):
        LatentPolicyConfig(actor_inputs="pixels")
    with pytest.raises(ValueError, match="needs an env"):
        LatentPolicyAgent()
    torch.save({"format": "something else"}, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="not a tracked-controller checkpoint"):
        LatentPolicyAgent.load(tmp_path / "x.pt")
    with pytest.raises(SystemExit, match="no such file"):
        po4ncpa_main(["train-latent", "--env", "NCPA-StaticSI-v0", "--model", str(tmp_path / "no.pt"),
                      "--checkpoint", str(tmp_path / "y.pt")])
    with pytest.raises(SystemExit, match="extra_modes must be >= 0, got -1"):
        po4ncpa_main(["train-latent", "--env", "NCPA-StaticSI-v0", "--extra-modes", "-1",
                      "--checkpoint", str(tmp_path / "y.pt")])


@pytest.mark.training
def test_with_an_acquisition_the_checkpoint_keeps_its_calibration(tmp_path):
    """``--acquisition fast-and-furious``: the controller's calibration is saved as tensors (the
    checkpoint loads with ``weights_only=True``) and rebuilt at load, without the env; the loaded agent hands the start to F&F and then acts as
    the trained one, command for command (r0 = 30 m, tip/tilt kept)."""
    env = gym.make("NCPA-DynamicSI-v0", remove_tip_tilt=False, r0=30.0, max_episode_steps=24)
    model = OpticsDynamics.from_env(env, extra_modes=4)
    agent = LatentPolicyAgent(env, LatentPolicyConfig(hidden=8, batch_size=4, policy_iterations=1),
                              model=model, tracked=TrackedConfig.from_options(acquisition="fast-and-furious"))
    agent.learn(1, progress_bar=False, checkpoint_path=tmp_path / "acq.pt")
    assert len(agent._states) == 4  # the tracked steps after the 20 of the acquisition
    saved = torch.load(tmp_path / "acq.pt", weights_only=True)  # tensors and plain data only
    assert saved["format"] == "po4ncpa-tracked" and saved["version"] == 3
    assert saved["env_kwargs"] == {"remove_tip_tilt": False, "r0": 30.0, "max_episode_steps": 24}
    calibration = saved["calibration"]
    assert isinstance(calibration["m1"], torch.Tensor) and calibration["m1"].dtype == torch.complex128
    assert saved["config"]["supervisor"]["acquisition"] == "fast-and-furious"
    assert saved["config"]["supervisor"]["probe_steps"] == 20
    loaded = LatentPolicyAgent.load(tmp_path / "acq.pt")
    np.testing.assert_array_equal(loaded.controller.calibration.z_max, agent.controller.calibration.z_max)
    obs, _ = env.reset(seed=3)
    for _ in range(23):
        a, _ = agent.predict(obs)
        np.testing.assert_array_equal(a, loaded.predict(obs)[0])
        obs, *_ = env.step(a)
