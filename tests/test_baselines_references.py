"""References (open-loop, fitting, fitting-delay) on the real NCPA envs, and the agent factory.

- ordering: static: fitting and fitting-delay end at the same floor, both better than open loop;
  dynamic: fitting better than fitting-delay better than open loop (Strehl on SI,
  coronagraphic light on PC and VVC);
- fitting leaves no residual in control space (to float precision) except what the DM stroke
  clip |c| <= z_max cannot reach, computed here independently;
- its Strehl matches an independent HCIPy computation: project the NCPA phase on Zernike modes
  ourselves, subtract, propagate with HCIPy's Fraunhofer propagator.
"""

from __future__ import annotations

import gymnasium as gym
import hcipy
import numpy as np
import pytest

import ncpa_gym  # noqa: F401
from ncpa_gym.evaluation import evaluate, make_eval_env
from baselines.interface import Agent, InfoConsumer
from baselines.references import Fitting, FittingDelay, OpenLoop
from benchmarks.registry import AGENT_LOADERS, make_agent

FAMILIES = ("SI", "PC", "VVC")


def _figure(res, family):
    """Higher is better: Strehl on SI, minus the coronagraphic light on PC/VVC."""
    return res.strehl_mean if family == "SI" else -res.coronagraphic_light_mean


def _run_all(env, **kw):
    out = {}
    for spec in ("open-loop", "fitting", "fitting-delay"):
        out[spec] = evaluate(make_agent(spec, env), env, progress=False, **kw)
    return out


@pytest.mark.parametrize("family", FAMILIES)
def test_static_ordering(family):
    env = gym.make(f"NCPA-Static{family}-v0")
    n_ep = 1 if family == "VVC" else 3
    res = _run_all(env, n_episodes=n_ep, seed=11)
    fit, dly, ol = res["fitting"], res["fitting-delay"], res["open-loop"]
    # same floor at the end of the 20 steps (the integrator's error shrinks as 0.2^t)
    np.testing.assert_allclose(fit.trace("strehl")[:, -1], dly.trace("strehl")[:, -1], rtol=0, atol=1e-6)
    # and the same control-space residual (zero, or what the stroke clip leaves to both)
    np.testing.assert_allclose(dly.trace("residual_rms_control_nm")[:, -1],
                               fit.trace("residual_rms_control_nm")[:, -1], rtol=0, atol=1e-3)
    assert _figure(fit, family) > _figure(ol, family)
    assert _figure(dly, family) > _figure(ol, family)
    assert fit.residual_rms_nm_median < 0.5 * ol.residual_rms_nm_median
    # fitting reaches its floor at the first step: frames 1..20 identical, frame 0 open loop
    tr = fit.trace("strehl")
    np.testing.assert_allclose(tr[:, 1:], tr[:, 1:2] * np.ones_like(tr[:, 1:]), atol=1e-6)
    np.testing.assert_allclose(tr[:, 0], ol.trace("strehl")[:, 0], rtol=1e-6)


@pytest.mark.parametrize("family", FAMILIES)
def test_dynamic_ordering(family):
    n = 30 if family == "VVC" else 60
    env = make_eval_env(f"NCPA-Dynamic{family}-v0", n_steps=n)
    res = _run_all(env, n_steps=n, discard=10, seed=5)
    fit, dly, ol = res["fitting"], res["fitting-delay"], res["open-loop"]
    assert _figure(fit, family) > _figure(dly, family) > _figure(ol, family)
    assert fit.residual_rms_control_nm_median < 1e-3 < dly.residual_rms_control_nm_median
    assert dly.residual_rms_control_nm_median < 0.5 * ol.residual_rms_control_nm_median


def _clipped_residual(ncpa, z_max):
    return ncpa - np.clip(ncpa, -z_max, z_max)


def test_fitting_residual_is_zero_up_to_the_stroke_clip():
    env = gym.make("NCPA-StaticSI-v0")
    agent = Fitting(env)
    z_max = env.unwrapped.z_max
    n_clipped = 0
    for seed in range(12):
        obs, info = env.reset(seed=seed)
        agent.observe_info(info)
        ncpa = info["ncpa_coeffs"]
        for _ in range(3):
            action, _ = agent.predict(obs)
            obs, _, _, _, info = env.step(action)
            agent.observe_info(info)
        residual = info["ncpa_coeffs"] - info["dm_coeffs"]
        expected = _clipped_residual(ncpa, z_max)
        np.testing.assert_allclose(residual, expected, rtol=0, atol=1e-4)
        if np.any(expected != 0):
            n_clipped += 1
            # the control-space residual is then that of the unreachable part alone
            assert info["residual_rms_control_nm"] > 0
            assert info["residual_rms_control_nm"] <= np.sqrt(np.sum(expected**2)) * 1.2 + 1e-3
        else:
            assert info["residual_rms_control_nm"] < 1e-3
    assert n_clipped < 12  # z_max = 3 sigma per mode: most screens are fully reachable


def test_fitting_strehl_matches_independent_projection():
    """Project the NCPA phase on HCIPy Zernike modes ourselves and propagate with HCIPy."""
    env = gym.make("NCPA-StaticSI-v0")
    u = env.unwrapped
    cfg = u.config
    wavelength = cfg.wavelength
    grid = hcipy.make_pupil_grid(cfg.pupil_pixels, 39.3)
    aperture = hcipy.evaluate_supersampled(hcipy.make_circular_aperture(39.3), grid, 8)
    modes = np.asarray(hcipy.make_zernike_basis(cfg.num_modes, 39.3, grid, starting_mode=4).transformation_matrix)
    focal = hcipy.make_focal_grid(3, 5.5, spatial_resolution=wavelength / 39.3)
    prop = hcipy.FraunhoferPropagator(grid, focal)
    ideal_peak = prop(hcipy.Wavefront(aperture, wavelength)).power.max()
    agent = Fitting(env)
    for seed in (0, 1, 2):
        obs, info = env.reset(seed=seed)
        # the NCPA screen of this frame (flat DM): nm, NaN outside the pupil
        screen = np.nan_to_num(u.core.residual_phase_nm(0).ravel())
        w = np.asarray(aperture)
        coeffs = np.linalg.lstsq(modes * np.sqrt(w)[:, None], screen * np.sqrt(w), rcond=None)[0]
        # same projection up to the pupil discretisation: the env projects before removing the
        # weighted mean, we project the mean-removed map, and on a coarse pupil the m = 0 Zernikes
        # are not exactly orthogonal to piston (~0.1 nm on coefficients of ~100 nm)
        np.testing.assert_allclose(coeffs, info["ncpa_coeffs"], rtol=0, atol=0.5)
        dm = np.clip(coeffs, -u.z_max, u.z_max)
        fitted = screen - modes @ dm  # nm
        wf = hcipy.Wavefront(hcipy.Field(w * np.exp(1j * 2 * np.pi * fitted * 1e-9 / wavelength), grid), wavelength)
        strehl = prop(wf).power.max() / ideal_peak
        agent.observe_info(info)
        action, _ = agent.predict(obs)
        _, _, _, _, info = env.step(action)
        assert info["strehl"] == pytest.approx(strehl, abs=2e-5)
        # Marechal for the fitting error as a sanity check of scale
        rms_rad = info["residual_rms_nm"] * 1e-9 * 2 * np.pi / wavelength
        assert info["strehl"] == pytest.approx(np.exp(-rms_rad**2), abs=2e-3)


def test_fitting_delay_is_an_integrator():
    env = make_eval_env("NCPA-DynamicSI-v0", n_steps=10)
    agent = FittingDelay(env, gain=0.8)
    obs, info = env.reset(seed=0)
    agent.observe_info(info)
    for _ in range(5):
        expected = info["dm_coeffs"] + 0.8 * (info["ncpa_coeffs"] - info["dm_coeffs"])
        action, _ = agent.predict(obs)
        obs, _, _, _, info = env.step(action)
        agent.observe_info(info)
        np.testing.assert_allclose(info["dm_coeffs"], expected, rtol=0, atol=1e-4)


def test_protocols_and_factory():
    env = gym.make("NCPA-StaticPC-v0")
    for spec in ("open-loop", "fitting", "fitting-delay", "Fitting_Delay"):
        agent = make_agent(spec, env)
        assert isinstance(agent, Agent)
    assert isinstance(make_agent("fitting", env), InfoConsumer)
    assert not isinstance(OpenLoop(env), InfoConsumer)
    assert make_agent("fitting-delay", env, gain=0.5).gain == 0.5
    obs, _ = env.reset(seed=0)
    a, state = OpenLoop(env).predict(obs)
    assert a.shape == env.action_space.shape and a.dtype == np.float32 and not a.any() and state is None
    batched = {k: np.stack([v, v]) for k, v in obs.items()}
    assert OpenLoop(env).predict(batched)[0].shape == (2,) + env.action_space.shape
    with pytest.raises(RuntimeError, match="observe_info"):
        Fitting(env).predict(obs)
    with pytest.raises(ValueError, match="unknown agent"):
        make_agent("pid", env)
    with pytest.raises(ValueError, match="needs saved parameters"):
        make_agent("ppo", env)
    with pytest.raises(ValueError, match="takes no path"):
        make_agent("fitting:foo.zip", env)
    with pytest.raises(FileNotFoundError):
        make_agent("sac:/nonexistent/model.zip", env)
    assert "po4ncpa" in AGENT_LOADERS


def test_dynamic_run_continues_across_a_short_time_limit():
    """A dynamic env made with the default 20-step limit gives the same long run (with a warning)."""
    short = gym.make("NCPA-DynamicSI-v0")  # max_episode_steps=20
    long = make_eval_env("NCPA-DynamicSI-v0", n_steps=45)
    with pytest.warns(UserWarning, match="truncates"):
        a = evaluate(make_agent("fitting-delay", short), short, n_steps=45, seed=2, progress=False)
    b = evaluate(make_agent("fitting-delay", long), long, n_steps=45, seed=2, progress=False)
    assert a.metadata["continued_after_truncation"] == 2
    np.testing.assert_allclose(a.trace("strehl"), b.trace("strehl"), rtol=0, atol=1e-7)
    np.testing.assert_allclose(a.trace("reward"), b.trace("reward"), rtol=1e-6)
