"""The frozen-flow forecast (beyond the paper) against the env's own moving screen."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401
from po4ncpa_agent.controller import TrackedController, calibration_model
from po4ncpa_agent.tracked_config import TrackedConfig
from po4ncpa_agent.frozen_flow import FrozenFlowForecast, env_wind


@pytest.fixture(scope="module")
def env():
    env = gym.make("NCPA-DynamicSI-v0", max_episode_steps=200)
    yield env
    env.close()


@pytest.fixture(scope="module")
def model(env):
    return calibration_model(env, extra_modes=50)


def true_coefficients(env, model, frames: int) -> np.ndarray:
    """The open-loop screen's coefficients on the model's maps, frame by frame: a plain
    aperture-weighted least squares of the env's residual phase (DM flat)."""
    core = env.unwrapped.core
    maps = torch.cat([model.command_maps, model.extra_maps]).detach().double().flatten(1).numpy()
    w = np.asarray(core.optics.aperture, dtype=np.float64)
    basis = np.vstack([np.ones_like(w), maps])  # piston kept out, as the env removes it
    solve = np.linalg.solve((basis * w) @ basis.T, basis * w)[1:]
    env.reset(seed=3)
    out = []
    for _ in range(frames):
        phase = np.nan_to_num(core.residual_phase_nm(0).ravel()) * core.rad_per_nm
        out.append(solve @ phase)
        env.step(np.zeros(env.action_space.shape, np.float32))
    return np.array(out)


def test_the_env_wind_is_its_configured_flow(env):
    # 10 m/s at 10 frames/s over 39.3 m / 48 pixels: 1.221 pixels per frame along +x
    assert env_wind(env) == pytest.approx((10.0 / 10.0 * 48 / 39.3, 0.0))
    assert env_wind(gym.make("NCPA-StaticSI-v0")) == (0.0, 0.0)
    with pytest.raises(ValueError, match="ncpa_gym env"):
        env_wind(gym.make("CartPole-v1"))


def test_the_forecast_predicts_the_moving_screen(env, model):
    """On the env's own screen, the forecast at its wind errs on the DM modes 10x less than
    holding the last frame; at a wrong wind (against the flow) more than holding."""
    forecast = FrozenFlowForecast.for_model(model, screens=100)
    a = true_coefficients(env, model, 40)
    now, later = a[:-1], a[1:]
    k = model.n_commands
    dm_maps = model.command_maps.detach().double().flatten(1).numpy()

    def error(t):  # the phase (sum of squares over the pupil) of the error on the DM modes
        return float((((later - now @ t)[:, :k] @ dm_maps) ** 2).sum())

    hold = error(np.eye(len(a[0])))
    right = error(forecast.transition(env_wind(env)).double().numpy())
    wrong = error(forecast.transition((-1.22, 0.0)).double().numpy())
    assert right < 0.1 * hold, (right, hold)
    assert wrong > hold
    # no wind: the forecast holds
    np.testing.assert_allclose(forecast.transition((0.0, 0.0)).numpy(), np.eye(len(a[0])),
                               atol=1e-3)
    with pytest.raises(ValueError, match="shift"):
        forecast.transition(1.2)


@pytest.mark.slow
def test_the_controller_corrects_the_forecast(env, model):
    """With a forecast, the command corrects the tracked state moved by ``a @ T - a``; without
    one, the tracked state itself."""
    plain = TrackedController(model, TrackedConfig.from_options(forecast=False))
    ahead = TrackedController(model, TrackedConfig.from_options(wind=env_wind(env)))
    transition = FrozenFlowForecast.for_model(model).transition(env_wind(env))
    obs, _ = env.reset(seed=0)
    for _ in range(10):
        plain.predict(obs)
        action, _ = ahead.predict(obs)
        obs, *_ = env.step(action)
    assert torch.equal(plain.command_state, plain.state)
    aberration = ahead.state - model.pad(ahead.frame_position, model.n_modal)
    drift = aberration @ transition - aberration
    torch.testing.assert_close(ahead.command_state, ahead.state + drift)
    assert drift.abs().max() > 1e-3
    for bad in ((1.0,), (np.nan, 0.0), "east"):
        with pytest.raises(ValueError, match="wind must be None or"):
            TrackedConfig.from_options(wind=bad)
