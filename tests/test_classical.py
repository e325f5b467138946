"""The classical focal-plane controllers: Fast & Furious (SI) and pair-wise probing + EFC (PC, VVC).

- the sensing is checked on images computed independently with HCIPy's Fraunhofer propagator
  (a Zernike aberration of known sign and size), not with the controllers' own model;
- EFC's field estimate is checked against the true focal field of the env's frame;
- closed loops on the real envs, with and without noise, reach the issue's figures;
- bad configurations and wrong envs give clear errors.
"""

from __future__ import annotations

import gymnasium as gym
import hcipy
import numpy as np
import pytest

import ncpa_gym  # noqa: F401
from ncpa_gym.calibration import BenchCalibration, frames_from_observation
from baselines.efc import EFC
from ncpa_gym.evaluation import evaluate, make_eval_env
from baselines.fast_and_furious import FastAndFurious
from benchmarks.registry import make_agent

WAVELENGTH = 11e-6
D = 39.3
NOLL = {n: n - 4 for n in range(4, 59)}  # Noll number -> DM mode index (tip/tilt removed)


@pytest.fixture(scope="module")
def si_env():
    return gym.make("NCPA-StaticSI-v0")


@pytest.fixture(scope="module")
def hcipy_imager(si_env):
    """Images of a Zernike aberration (nm per Noll mode), by HCIPy alone, normalised by the ideal peak."""
    cfg = si_env.unwrapped.core.config
    grid = hcipy.make_pupil_grid(cfg.pupil_pixels, D)
    aperture = hcipy.evaluate_supersampled(hcipy.make_circular_aperture(D), grid, 8)
    zernike = np.asarray(hcipy.make_zernike_basis(55, D, grid, starting_mode=4).transformation_matrix)
    focal = hcipy.make_focal_grid(3, 5.5, spatial_resolution=WAVELENGTH / D)
    prop = hcipy.FraunhoferPropagator(grid, focal)
    peak = prop(hcipy.Wavefront(aperture, WAVELENGTH)).power.max()

    def image(coeffs_nm: dict[int, float]) -> np.ndarray:
        phase = sum(c * zernike[:, NOLL[n]] for n, c in coeffs_nm.items()) * 2 * np.pi * 1e-9 / WAVELENGTH
        wf = hcipy.Wavefront(hcipy.Field(aperture * np.exp(1j * phase), grid), WAVELENGTH)
        return np.asarray(prop(wf).power).reshape(33, 33) / peak

    return image


# ------------------------------------------------------------------------------ Fast & Furious
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_ff_even_mode_sign_after_one_diversity_step(si_env, hcipy_imager, sign):
    """An even mode (astigmatism, 30 nm) of either sign: after one known focus step, the estimate
    has the right sign and size; from one frame alone, the even part is not estimated."""
    ff = FastAndFurious(si_env)
    aberration = {6: 30.0 * sign}
    before = hcipy_imager(aberration)
    one, even = ff.estimate(np.stack([before, before]), None)
    assert not even and abs(one[NOLL[6]]) < 1e-9
    step = np.zeros(55)
    step[NOLL[4]] = 40.0  # the DM adds 40 nm of focus: the residual's focus becomes -40 nm
    after = hcipy_imager({**aberration, 4: -40.0})
    r, even = ff.estimate(np.stack([after, before]), step)
    assert even
    assert np.sign(r[NOLL[6]]) == sign and abs(r[NOLL[6]] - 30.0 * sign) < 6.0, r[NOLL[6]]
    assert abs(r[NOLL[4]] + 40.0) < 8.0, r[NOLL[4]]
    # second-order cross-talk into the other even modes (spherical...) stays small: the loop's
    # next steps see it as a new residual
    assert np.linalg.norm(np.delete(r, [NOLL[4], NOLL[6]])) < 0.5 * np.hypot(30.0, 40.0)  # 0.43 measured


@pytest.mark.slow
def test_ff_odd_modes_from_one_frame(si_env, hcipy_imager):
    aberration = {7: 25.0, 10: -15.0, 17: 10.0}  # coma, trefoil, secondary coma
    image = hcipy_imager(aberration)
    r, even = FastAndFurious(si_env).estimate(np.stack([image, image]), None)
    assert not even
    for n, c in aberration.items():
        assert abs(r[NOLL[n]] - c) < 0.1 * abs(c) + 1.0, (n, r[NOLL[n]], c)
    assert np.abs(np.delete(r, [NOLL[n] for n in aberration])).max() < 2.0


@pytest.mark.slow
def test_ff_on_the_elt_pupil(si_env):
    """The ELT pupil (segments, spiders, one thicker; HCIPy images through that pupil): odd modes
    from one frame, an even mode's sign and size after one focus step."""
    from ncpa_gym.optics import make_aperture

    cfg = si_env.unwrapped.core.config
    grid = hcipy.make_pupil_grid(cfg.pupil_pixels, D)
    elt = np.asarray(make_aperture("elt", grid))
    ff = FastAndFurious(BenchCalibration.from_env(si_env).with_aperture(elt))
    zernike = np.asarray(hcipy.make_zernike_basis(55, D, grid, starting_mode=4).transformation_matrix)
    focal = hcipy.make_focal_grid(3, 5.5, spatial_resolution=WAVELENGTH / D)
    prop = hcipy.FraunhoferPropagator(grid, focal)
    peak = prop(hcipy.Wavefront(hcipy.Field(elt, grid), WAVELENGTH)).power.max()

    def image(coeffs_nm):
        phase = sum(c * zernike[:, NOLL[n]] for n, c in coeffs_nm.items()) * 2 * np.pi * 1e-9 / WAVELENGTH
        wf = hcipy.Wavefront(hcipy.Field(elt * np.exp(1j * phase), grid), WAVELENGTH)
        return np.asarray(prop(wf).power).reshape(33, 33) / peak

    odd = image({7: 25.0, 10: -15.0})
    r, _ = ff.estimate(np.stack([odd, odd]), None)
    assert abs(r[NOLL[7]] - 25.0) < 3.5 and abs(r[NOLL[10]] + 15.0) < 2.5, (r[NOLL[7]], r[NOLL[10]])
    step = np.zeros(55)
    step[NOLL[4]] = 40.0
    r, even = ff.estimate(np.stack([image({6: -30.0, 4: -40.0}), image({6: -30.0})]), step)
    assert even and abs(r[NOLL[6]] + 30.0) < 6.0, r[NOLL[6]]


@pytest.mark.slow
@pytest.mark.parametrize("noise", [False, True])
def test_ff_closes_the_loop_on_static_si(noise):
    """Mean last-step Strehl above 99.4 % (99.6 % measured on 30 episodes) and above 99 % within
    5 frames, on seeds no tuning used."""
    env = make_eval_env("NCPA-StaticSI-v0", noise=noise)
    res = evaluate(FastAndFurious(env), env, n_episodes=6, seed=0, progress=False)
    trace = res.trace("strehl").mean(axis=0)
    assert res.strehl_mean > 0.994, res.strehl_mean
    assert trace[5] > 0.99, trace[:6]
    open_loop = evaluate(make_agent("open-loop", env), env, n_episodes=6, seed=0, progress=False)
    assert res.strehl_mean > open_loop.strehl_mean + 0.02


def test_ff_refuses_bad_configurations(si_env):
    with pytest.raises(ValueError, match="diversity"):
        FastAndFurious(si_env, diversity_nm=0.0)
    with pytest.raises(ValueError, match="gain"):
        FastAndFurious(si_env, gain=0.0)
    with pytest.raises(ValueError, match="standard imaging"):
        FastAndFurious(gym.make("NCPA-StaticPC-v0"))
    with pytest.raises(TypeError, match="vector env"):
        FastAndFurious(gym.make_vec("NCPA-StaticSI-v0", num_envs=2))
    obs, _ = si_env.reset(seed=0)
    batched = {k: np.stack([v, v]) for k, v in obs.items()}
    with pytest.raises(ValueError, match="one env"):
        FastAndFurious(si_env).predict(batched)


@pytest.mark.slow
def test_ff_uses_no_privileged_information(si_env):
    """Same frames, same actions: the controller's output depends on observations only."""
    env = gym.make("NCPA-StaticSI-v0")
    ff = FastAndFurious(env)
    assert not hasattr(ff, "observe_info")
    obs, _ = env.reset(seed=3)
    actions = []
    for _ in range(4):
        a, _ = ff.predict(obs)
        actions.append(a)
        obs, *_ = env.step(a)
    replay = FastAndFurious(si_env)  # another env object, never stepped with these frames
    obs, _ = env.reset(seed=3)
    for a in actions:
        b, _ = replay.predict(obs)
        np.testing.assert_array_equal(a, b)
        obs, *_ = env.step(b)


# --------------------------------------------------------------------------------------- EFC
def _true_fields(env) -> np.ndarray:
    """The true focal fields of the frame the env will show next (its screen minus the DM)."""
    core = env.unwrapped.core
    cal = BenchCalibration.from_env(env)
    phase = core.screen_rad[0].astype(np.float64) - core.dm[0] @ cal.mode_maps
    return cal.fields(phase)


def test_pc_field_model_matches_hcipy():
    """The instrument model's PC field equals a plain HCIPy Fraunhofer computation of
    F(A e^{i phi}) - mean(A^2 e^{i phi}) / mean(A^2) F(A)."""
    env = gym.make("NCPA-StaticPC-v0")
    env.reset(seed=5)
    core = env.unwrapped.core
    cal = BenchCalibration.from_env(env)
    grid = hcipy.make_pupil_grid(core.config.pupil_pixels, D)
    focal = hcipy.make_focal_grid(3, 5.5, spatial_resolution=WAVELENGTH / D)
    prop = hcipy.FraunhoferPropagator(grid, focal)
    a = hcipy.Field(cal.aperture.ravel(), grid)
    phase = core.screen_rad[0].astype(np.float64)
    ideal = prop(hcipy.Wavefront(a, WAVELENGTH)).electric_field
    field = prop(hcipy.Wavefront(hcipy.Field(a * np.exp(1j * phase), grid), WAVELENGTH)).electric_field
    mean = (a * a * np.exp(1j * phase)).sum() / (a * a).sum()
    expected = np.asarray(field - mean * ideal).reshape(33, 33) / np.abs(ideal).max()
    model = cal.fields(phase)[0]
    # HCIPy's focal field carries a global phase and scale of its own convention: compare intensities
    # and the field up to one complex factor.
    factor = (np.conj(expected) * model).sum() / (np.abs(expected) ** 2).sum()
    np.testing.assert_allclose(abs(factor), 1.0, rtol=1e-3)
    assert np.abs(model - factor * expected).max() < 1e-3 * np.abs(expected).max()


@pytest.mark.slow
@pytest.mark.parametrize("env_id,tolerance", [("NCPA-StaticPC-v0", 0.15), ("NCPA-StaticVVC-v0", 0.35)])
def test_efc_field_estimate_matches_true_field(env_id, tolerance):
    """Small aberrations (r0 = 400 m, ~90 nm RMS), noiseless: the probe-pair estimate of the
    focal field is close to the true field (squared error over the field's energy; measured on
    seeds 11..15: PC 0.05-0.1, VVC 0.22-0.25 with its four pairs for two incoherent channels,
    0.12 with eight), and the model's image equals the env's image."""
    env = gym.make(env_id, r0=400.0, noise=False)
    efc = EFC(env)
    obs, info = env.reset(seed=11)
    true = _true_fields(env)
    np.testing.assert_allclose((np.abs(true) ** 2).sum(0), info["image"], rtol=1e-4, atol=1e-7)
    frames = []
    for _ in range(2 * efc.n_probes):  # one probing sequence, through the env's own steps
        action, _ = efc.predict(obs)
        obs, *_ = env.step(action)
        frames.append(frames_from_observation(efc.calibration, obs)[0])
    frames = np.array(frames)
    estimate = efc.estimate_field(frames[0::2] - frames[1::2])
    error = (np.abs(estimate - true) ** 2).sum() / (np.abs(true) ** 2).sum()
    assert error < tolerance, error


@pytest.mark.parametrize("probing", ["pairs", "single"])
def test_efc_closes_the_loop_on_static_pc(probing):
    """Within 2x the fitting-error light (0.10 %) by step 20 (measured 0.09 % either way)."""
    env = make_eval_env("NCPA-StaticPC-v0")
    res = evaluate(EFC(env, probing=probing), env, n_episodes=4, seed=0, progress=False)
    assert res.coronagraphic_light_mean < 0.002, res.coronagraphic_light_mean


def test_efc_runs_with_noise_on_vvc():
    env = make_eval_env("NCPA-StaticVVC-v0")  # ELT pupil, photon + background noise
    efc = EFC(env)
    assert efc.n_probes == 4  # two incoherent channels: four pairs
    res = evaluate(efc, env, n_episodes=3, seed=0, progress=False)
    open_loop = evaluate(make_agent("open-loop", env), env, n_episodes=3, seed=0, progress=False)
    assert res.coronagraphic_light_mean < 0.7 * open_loop.coronagraphic_light_mean


def test_efc_refuses_bad_configurations():
    env = gym.make("NCPA-StaticPC-v0")
    with pytest.raises(ValueError, match="probe"):
        EFC(env, probe_nm=0.0)
    with pytest.raises(ValueError, match="probes"):
        EFC(env, probes=1)  # one pair cannot determine a complex field
    with pytest.raises(ValueError, match="leak"):
        EFC(env, leak=0.0)
    with pytest.raises(ValueError, match="probing"):
        EFC(env, probing="triple")
    with pytest.raises(ValueError, match="coronagraph"):
        EFC(gym.make("NCPA-StaticSI-v0"))


# ---------------------------------------------------------------------------- factory and CLI
def test_make_agent_builds_the_classical_controllers():
    si, pc = gym.make("NCPA-StaticSI-v0"), gym.make("NCPA-StaticPC-v0")
    assert isinstance(make_agent("fast-and-furious", si, gain=0.5), FastAndFurious)
    assert isinstance(make_agent("efc", pc), EFC)
    with pytest.raises(ValueError, match="takes no path"):
        make_agent("efc:foo.pt", pc)
    with pytest.raises(ValueError, match="needs the env"):
        make_agent("fast-and-furious")


def test_bench_defaults_and_one_line_error(capsys, tmp_path):
    from benchmarks.agents import default_agents
    from benchmarks.cli import main

    assert "fast-and-furious" in default_agents("NCPA-StaticSI-v0")
    assert "efc" in default_agents("NCPA-DynamicPC-v0") and "efc" in default_agents("NCPA-DynamicVVC-v0")
    with pytest.raises(SystemExit) as stop:
        main(["compare", "--env", "NCPA-StaticSI-v0", "--agents", "efc,open-loop", "--episodes", "1",
              "--no-progress", "--no-figures", "--out", str(tmp_path)])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "efc works behind a coronagraph" in err[-1], err

