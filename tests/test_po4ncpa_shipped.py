"""The shipped dynamic-env PO4NCPA checkpoints (docs/reproduction.md): small, predict-only,
picked by ``ncpa-bench`` by default from the manifest (``benchmarks/data/models.toml``), trained
with the paper's continuing schedule."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401  (registers the envs)
from benchmarks.agents import DATA_DIR, default_agents, shipped_checkpoint, shipped_r0_checkpoint
from po4ncpa_agent import PO4NCPA
from po4ncpa_agent.controller import TrackedController

torch.set_num_threads(1)
SHIPPED = {"NCPA-DynamicSI-v0": "po4ncpa_dynamic_si.pt",
           "NCPA-DynamicPC-v0": "po4ncpa_dynamic_pc.pt",
           "NCPA-DynamicVVC-v0": "po4ncpa_dynamic_vvc.pt"}
#: the r0 sweep's (dynamic SI, tip/tilt kept): r0 -> file
SHIPPED_R0 = {95.0: "po4ncpa_r0_sweep_95m.pt", 30.0: "po4ncpa_r0_sweep_30m.pt",
              20.0: "po4ncpa_r0_sweep_20m.pt"}


def _check_small_and_continuing(path, env_id, env_kwargs):
    assert path.stat().st_size < 5e6  # inference only: no replay data, no optimiser state
    data = torch.load(path, map_location="cpu", weights_only=True)
    assert data["buffer"] is None and data["optimizers"] is None
    agent = PO4NCPA.load(path, verbose=0)
    assert agent.env_id == env_id and agent.env_kwargs == env_kwargs
    assert agent.buffer.num_episodes == 0
    # trained with the continuing schedule under a time limit: flat resets for the first 80 % of
    # the training time, then every episode continued the last one
    flat = np.array([h["flatten_dm"] for h in agent.history])
    seconds = np.array([h["train_seconds"] for h in agent.history])
    switch = int(np.argmax(flat == 0))
    assert flat[0] == 1 and switch > 0 and not flat[switch:].any()
    assert agent.schedule_seconds is not None
    assert abs(seconds[switch - 1] - 0.8 * agent.schedule_seconds) < 60.0
    assert agent.train_seconds <= agent.schedule_seconds + 120.0
    env = gym.make(env_id, **env_kwargs)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        action, _ = agent.predict(obs)
        assert env.action_space.contains(action)
        obs, *_ = env.step(action)


@pytest.mark.slow
@pytest.mark.parametrize("env_id", sorted(SHIPPED))
def test_shipped_dynamic_checkpoint(env_id):
    path = DATA_DIR / SHIPPED[env_id]
    assert shipped_checkpoint(env_id) == path
    assert any(spec.startswith("po4ncpa:") and spec.endswith(SHIPPED[env_id])
               for spec in default_agents(env_id))
    _check_small_and_continuing(path, env_id, {})


@pytest.mark.slow
@pytest.mark.parametrize("r0", sorted(SHIPPED_R0))
def test_shipped_r0_sweep_checkpoint(r0):
    path = DATA_DIR / SHIPPED_R0[r0]
    assert shipped_r0_checkpoint(r0) == path
    # 95 m is the registered default; the others were trained with r0 given
    kwargs = {"remove_tip_tilt": False} if r0 == 95.0 else {"remove_tip_tilt": False, "r0": r0}
    _check_small_and_continuing(path, "NCPA-DynamicSI-v0", kwargs)


#: the latent-state policies shipped beside them (beyond the paper, ``po4ncpa train-latent``)
SHIPPED_LATENT = {"NCPA-StaticPC-v0": "po4ncpa_latent_static_pc.pt"}
#: and those trained with the frozen-flow forecast (``po4ncpa train-latent --forecast``)
SHIPPED_LATENT_FORECAST = {"NCPA-DynamicPC-v0": "po4ncpa_latent_forecast_dynamic_pc.pt",
                           "NCPA-DynamicVVC-v0": "po4ncpa_latent_forecast_dynamic_vvc.pt"}


@pytest.mark.slow
@pytest.mark.parametrize("env_id,forecast", [(e, False) for e in sorted(SHIPPED_LATENT)]
                         + [(e, True) for e in sorted(SHIPPED_LATENT_FORECAST)])
def test_shipped_latent_checkpoint(env_id, forecast):
    """Small, picked by default, trained on its env (dynamic: flat resets for the first 80 % of
    the training time, then continuing episodes), with the forecast at the env's wind where it
    was trained with one, and it acts in the env."""
    from benchmarks.agents import shipped_models
    from po4ncpa_agent import LatentPolicyAgent
    from po4ncpa_agent.frozen_flow import env_wind

    name = (SHIPPED_LATENT_FORECAST if forecast else SHIPPED_LATENT)[env_id]
    path = DATA_DIR / name
    best = [m for m in shipped_models(env_id) if "best" in m.roles]  # the manifest's
    assert [m.path for m in best] == [path] and path.stat().st_size < 5e6
    assert any(spec.startswith("po4ncpa-tracked:") and spec.endswith(name)
               for spec in default_agents(env_id))
    agent = LatentPolicyAgent.load(path)
    est = agent.controller.config.estimator
    assert agent.controller.env_id == env_id and est.forecast == forecast
    assert est.wind == (env_wind(gym.make(env_id)) if forecast else None)
    if forecast and env_id == "NCPA-DynamicPC-v0":  # trained with the PC FORECAST_DEFAULTS
        assert agent.model.n_modal == 55 + 100 and est.dither == 0.05 and est.twin_of == "state"
    flat = np.array([h["flatten_dm"] for h in agent.history])
    if "Dynamic" in env_id:
        seconds = np.array([h["train_seconds"] for h in agent.history])
        switch = int(np.argmax(flat == 0))
        assert flat[0] == 1 and switch > 0 and not flat[switch:].any()
        assert abs(seconds[switch - 1] - 0.8 * seconds[-1]) < 60.0
    else:
        assert flat.all()
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    for _ in range(8):  # past the probes: the actor's commands
        action, _ = agent.predict(obs)
        assert env.action_space.contains(action)
        obs, *_ = env.step(action)


def test_shipped_dynamic_si_integrator():
    """Dynamic SI's best controller is the integrator on the forecast state with the F&F
    acquisition, the diversity fit and the settings it was measured with (docs/reproduction.md,
    section 3); nothing trained; picked by default, and it hands the start to F&F."""
    from po4ncpa_agent.frozen_flow import env_wind
    from po4ncpa_agent.tracked_config import ACQUIRE_STEPS

    path = DATA_DIR / "po4ncpa_tracked_dynamic_si.pt"
    assert any(spec == f"po4ncpa-tracked:{path.relative_to(DATA_DIR.parents[1])}"
               for spec in default_agents("NCPA-DynamicSI-v0"))
    controller = TrackedController.load(path)
    est, sup = controller.config.estimator, controller.config.supervisor
    assert controller.actor is None and controller.env_id == "NCPA-DynamicSI-v0"
    assert (est.fit, est.prior_weight, est.dither, est.extra_modes) == ("diversity", 0.03, 0.04, 50)
    assert est.forecast and est.wind == env_wind(gym.make("NCPA-DynamicSI-v0"))
    assert sup.acquisition == "fast-and-furious" and sup.probe_steps == ACQUIRE_STEPS
    env = gym.make("NCPA-DynamicSI-v0")
    obs, _ = env.reset(seed=0)
    for _ in range(ACQUIRE_STEPS + 3):
        action, _ = controller.predict(obs)
        assert env.action_space.contains(action)
        obs, *_ = env.step(action)
    assert controller.state is not None  # tracking after the acquisition


#: the latent-state policies with the F&F acquisition shipped for the r0 sweep (beyond the paper)
SHIPPED_LATENT_R0 = {95.0: "po4ncpa_latent_acquired_r0_sweep_95m.pt", 30.0: "po4ncpa_latent_acquired_r0_sweep_30m.pt",
                     20.0: "po4ncpa_latent_acquired_r0_sweep_20m.pt"}


@pytest.mark.slow
@pytest.mark.parametrize("r0", sorted(SHIPPED_LATENT_R0))
def test_shipped_latent_r0_sweep_checkpoint(r0):
    """Run by the r0 sweep at its r0; small; trained with the F&F acquisition and the forecast
    on the env of its r0 (the calibration it keeps has that env's stroke) with the continuing
    schedule; it loads without the env and hands the start to F&F."""
    from benchmarks.agents import r0_sweep_agents
    from po4ncpa_agent import LatentPolicyAgent
    from po4ncpa_agent.tracked_config import ACQUIRE_STEPS

    path = DATA_DIR / SHIPPED_LATENT_R0[r0]
    assert shipped_r0_checkpoint(r0, "po4ncpa-tracked") == path and path.stat().st_size < 5e6
    assert r0_sweep_agents(r0)["po4ncpa-tracked (trained at this r0)"].endswith(path.name)
    agent = LatentPolicyAgent.load(path)
    env = gym.make("NCPA-DynamicSI-v0", remove_tip_tilt=False, r0=r0)
    controller = agent.controller
    sup = controller.config.supervisor
    assert sup.acquisition == "fast-and-furious" and sup.probe_steps == ACQUIRE_STEPS
    if r0 == 20.0:  # the rules it is documented with (docs/reproduction.md, section 6)
        assert sup.relock_from == "flat" and controller.config.estimator.twin_of == "state" and sup.relock_twin
    np.testing.assert_allclose(controller.calibration.z_max, env.unwrapped.core.z_max, rtol=1e-6)
    flat = np.array([h["flatten_dm"] for h in agent.history])
    seconds = np.array([h["train_seconds"] for h in agent.history])
    switch = int(np.argmax(flat == 0))
    assert flat[0] == 1 and switch > 0 and not flat[switch:].any()
    assert abs(seconds[switch - 1] - 0.8 * seconds[-1]) < 60.0
    obs, _ = env.reset(seed=0)
    for _ in range(ACQUIRE_STEPS + 3):  # F&F's commands, then the actor's
        action, _ = agent.predict(obs)
        assert env.action_space.contains(action)
        obs, *_ = env.step(action)
    assert controller.state is not None
