"""Bench errors (``ncpa_gym.bench_errors``): off by default and then bit for bit the error-free envs;
each error against plain HCIPy (or a closed form); bad magnitudes refused; controllers calibrated
from the nominal design, never from the perturbed truth."""

import io
import pickle
import subprocess
import tarfile
from pathlib import Path

import gymnasium as gym
import hcipy
import numpy as np
import pytest

import ncpa_gym
from ncpa_gym.calibration import BenchCalibration
from ncpa_gym.bench_errors import LYOT_OFFSET_LIMIT, BenchErrors
from ncpa_gym.optics import TELESCOPE_DIAMETER, VORTEX_Q, make_lyot_stop

WAVELENGTH = 11e-6
REPO = Path(__file__).resolve().parents[1]
ERROR_FREE_COMMIT = "0660145"
"""The last commit of the envs before bench errors existed: the defaults must reproduce it bit for bit."""


# ------------------------------------------------------------------------------------------ helpers
def hcipy_optics(core, spatial_resolution=WAVELENGTH / TELESCOPE_DIAMETER, shift=(0.0, 0.0)):
    """Plain HCIPy pupil grid, aperture and a propagator onto the 33 x 33 focal grid in radians
    (``spatial_resolution`` the angle of lambda/D of its pixels' unit; ``shift`` in those units)."""
    grid = hcipy.make_pupil_grid(core.config.pupil_pixels, TELESCOPE_DIAMETER)
    aperture = hcipy.Field(core.optics.aperture, grid)
    focal = hcipy.make_focal_grid(3, 5.5, spatial_resolution=spatial_resolution)
    focal = focal.shifted(np.asarray(shift) * spatial_resolution)
    return grid, aperture, hcipy.FraunhoferPropagator(grid, focal)


def nominal_peak(core):
    grid, aperture, prop = hcipy_optics(core)
    return prop(hcipy.Wavefront(aperture + 0j, WAVELENGTH)).power.max()


def step_known(env, seed=0, scale=0.3):
    """Reset, remember the coming frame's screen (rad at 11 um), step one random action: returns
    (screen, DM command in nm, observation, info) of the frame observed."""
    env.reset(seed=seed)
    core = env.unwrapped.core
    screen = core.screen_rad[0].astype(np.float64).copy()
    action = np.random.default_rng(seed).uniform(-scale, scale, env.action_space.shape).astype(np.float32)
    obs, _, _, _, info = env.step(action)
    return screen, info["dm_coeffs"], obs, info


def zernike_surface(grid_coords, config, command_nm):
    """HCIPy DM (Noll-normalised Zernike influence functions on ``grid_coords``): its phase at 11 um
    for a command of ``command_nm`` nm of wavefront (a surface of half of it)."""
    modes = hcipy.make_zernike_basis(config.num_modes, TELESCOPE_DIAMETER, grid_coords, config.first_noll)
    dm = hcipy.DeformableMirror(modes)
    dm.actuators = np.asarray(command_nm) * 1e-9 / 2
    return np.asarray(dm.phase_for(WAVELENGTH))


# ------------------------------------------------------------------------------- bit-identity
@pytest.fixture(scope="module")
def error_free_package(tmp_path_factory):
    """The envs as they were before bench errors (``git archive`` of ``ERROR_FREE_COMMIT``)."""
    try:
        archive = subprocess.run(["git", "-C", str(REPO), "archive", ERROR_FREE_COMMIT, "ncpa_gym"],
                                 capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as error:
        pytest.skip(f"the error-free commit {ERROR_FREE_COMMIT} is not reachable with git here: {error}")
    folder = tmp_path_factory.mktemp("error_free")
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:  # (the data filter where Python has it)
        tar.extractall(folder, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
    from benchmarks.env_speed import load_baseline

    load_baseline(str(folder))
    return "Baseline-"


def rollout(env, seed=3, steps=6, continue_dynamic=True):
    """Observations, rewards and infos of a seeded episode (and, for dynamic envs, a continued one)."""
    out = []
    obs, info = env.reset(seed=seed)
    out.append((obs, info))
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        obs, reward, _, _, info = env.step(rng.uniform(-0.4, 0.4, env.action_space.shape).astype(np.float32))
        out.append((obs, reward, info))
    if continue_dynamic and env.unwrapped.dynamic:
        out.append(env.reset(options={"flatten_dm": False}))
        obs, reward, _, _, info = env.step(np.full(env.action_space.shape, 0.2, np.float32))
        out.append((obs, reward, info))
    return out


def assert_bitwise_equal(a, b):
    if isinstance(a, dict):
        assert sorted(a) == sorted(b)
        for key in a:
            assert_bitwise_equal(a[key], b[key])
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_bitwise_equal(x, y)
    else:
        x, y = np.asarray(a), np.asarray(b)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


@pytest.mark.parametrize("env_id", ncpa_gym.ENV_IDS)
def test_defaults_are_bit_identical_to_the_error_free_envs(env_id, error_free_package):
    before = rollout(gym.make(error_free_package + env_id))
    assert_bitwise_equal(rollout(gym.make(env_id)), before)
    # the same with every error named at zero, and with noise on (SI / PC: off by default)
    zeros = {name: getattr(BenchErrors(), name) for name in BenchErrors.field_names()}
    assert_bitwise_equal(rollout(gym.make(env_id, **zeros)), before)
    if "VVC" not in env_id:
        assert_bitwise_equal(rollout(gym.make(env_id, noise=True)),
                             rollout(gym.make(error_free_package + env_id, noise=True)))


def test_default_vector_env_is_bit_identical_to_the_error_free_one(error_free_package):
    for env_id in ("NCPA-DynamicPC-v0", "NCPA-StaticVVC-v0"):
        results = []
        for prefix in ("", error_free_package):
            envs = gym.make_vec(prefix + env_id, num_envs=3)
            obs, info = envs.reset(seed=5)
            out = [(obs, info)]
            for _ in range(3):
                obs, reward, _, _, info = envs.step(np.full(envs.action_space.shape, -0.3, np.float32))
                out.append((obs, reward, info))
            results.append(out)
        assert_bitwise_equal(*results)


# ---------------------------------------------------------------------------------- the DM
def test_dm_gain_error_is_a_scaled_command():
    """A DM of gain 1 + g given c shows the frame of an exact DM given (1 + g) c (same screen)."""
    gain = 0.15
    screen, command, _, info = step_known(gym.make("NCPA-StaticSI-v0", dm_gain_error=gain))
    core = gym.make("NCPA-StaticSI-v0").unwrapped.core
    phase = screen - (1 + gain) * command @ np.asarray(core.dm_modes_rad, dtype=np.float64)
    grid, aperture, prop = hcipy_optics(core)
    reference = prop(hcipy.Wavefront(aperture * np.exp(1j * phase), WAVELENGTH)).power / nominal_peak(core)
    np.testing.assert_allclose(info["psf"].ravel(), reference, atol=1e-6)


def test_dm_per_mode_gains_are_a_seeded_draw():
    def gains(**kw):
        core = gym.make("NCPA-StaticSI-v0", **kw).unwrapped.core
        nominal = np.asarray(core.dm_modes_rad, dtype=np.float64)
        true = core._true_dm_modes.astype(np.float64)
        ratio = (true * nominal).sum(axis=1) / (nominal * nominal).sum(axis=1)
        np.testing.assert_allclose(true, ratio[:, None] * nominal, atol=1e-6 * np.abs(nominal).max())
        return ratio

    a = gains(dm_mode_gain_rms=0.1, dm_gain_error=-0.05)
    assert a.std() == pytest.approx(0.095, rel=0.3)  # 55 draws of an RMS of 0.1 times 0.95
    assert a.mean() == pytest.approx(0.95, abs=0.04)
    assert np.abs(a / 0.95 - 1).max() <= 0.3 + 1e-6  # truncated at 3 sigma
    np.testing.assert_array_equal(a, gains(dm_mode_gain_rms=0.1, dm_gain_error=-0.05))  # one bench
    assert not np.allclose(a, gains(dm_mode_gain_rms=0.1, dm_gain_error=-0.05, bench_seed=1))


@pytest.mark.parametrize("shift, rotation, magnification", [
    ((0.03, 0.0), 0.0, 0.0), ((-0.01, 0.02), 0.0, 0.0), ((0.0, 0.0), 7.0, 0.0),
    ((0.0, 0.0), 0.0, -0.04), ((0.02, -0.015), -5.0, 0.03)])
def test_moved_dm_equals_hcipy_dm_on_the_moved_grid(shift, rotation, magnification):
    """The frame through a moved DM equals HCIPy's: a ``DeformableMirror`` of HCIPy's Zernike modes
    evaluated at the pupil's points expressed in the DM's frame (computed here by hand)."""
    env = gym.make("NCPA-StaticSI-v0", dm_shift=shift, dm_rotation=rotation, dm_magnification=magnification)
    screen, command, _, info = step_known(env)
    core = env.unwrapped.core
    grid, aperture, prop = hcipy_optics(core)
    x = grid.x - shift[0] * TELESCOPE_DIAMETER
    y = grid.y - shift[1] * TELESCOPE_DIAMETER
    angle = np.radians(rotation)
    xq = (np.cos(angle) * x + np.sin(angle) * y) / (1 + magnification)
    yq = (-np.sin(angle) * x + np.cos(angle) * y) / (1 + magnification)
    dm_grid = hcipy.CartesianGrid(hcipy.UnstructuredCoords([xq, yq]))
    phase = screen - zernike_surface(dm_grid, core.config, command)
    reference = prop(hcipy.Wavefront(aperture * np.exp(1j * phase), WAVELENGTH)).power / nominal_peak(core)
    np.testing.assert_allclose(info["psf"].ravel(), reference, atol=1e-6)
    # the residual metrics are those of the true residual phase
    w = np.asarray(aperture) / np.sum(aperture)
    residual_nm = phase * WAVELENGTH * 1e9 / (2 * np.pi)
    rms = np.sqrt(np.sum(w * (residual_nm - np.sum(w * residual_nm)) ** 2))
    assert info["residual_rms_nm"] == pytest.approx(rms, rel=1e-4)


def test_rotated_dm_turns_tip_into_tilt():
    """Closed form: a 90-degree rotation of the DM maps its x tilt (Noll 2) onto the y tilt (Noll 3)."""
    core = gym.make("NCPA-StaticSI-v0", remove_tip_tilt=False, dm_rotation=90.0).unwrapped.core
    nominal = np.asarray(core.dm_modes_rad)
    np.testing.assert_allclose(core._true_dm_modes[0], nominal[1], atol=1e-5 * np.abs(nominal[1]).max())


# ----------------------------------------------------------------------------- the focal plane
@pytest.mark.parametrize("env_id", ["NCPA-StaticSI-v0", "NCPA-StaticPC-v0"])
def test_plate_scale_error_equals_hcipy_on_the_scaled_focal_grid(env_id):
    error = 0.04
    screen, command, _, info = step_known(gym.make(env_id, plate_scale_error=error))
    core = gym.make(env_id).unwrapped.core
    phase = screen - command @ np.asarray(core.dm_modes_rad, dtype=np.float64)
    grid, aperture, prop = hcipy_optics(core, spatial_resolution=(1 + error) * WAVELENGTH / TELESCOPE_DIAMETER)
    wf = hcipy.Wavefront(aperture * np.exp(1j * phase), WAVELENGTH)
    peak = nominal_peak(core)
    np.testing.assert_allclose(info["psf"].ravel(), prop(wf).power / peak, atol=1e-6)
    if "PC" in env_id:
        reference = prop(hcipy.PerfectCoronagraph(aperture, order=2)(wf)).power / peak
        np.testing.assert_allclose(info["image"].ravel(), reference, atol=2e-7 * max(1, reference.max()))


def hcipy_broadband(core, phase, bandwidth, samples, element=None, **optics):
    """HCIPy's incoherent sum over wavelengths of equal flux (the centres of equal sub-bands), the
    phase an achromatic path difference (``phase`` in rad at 11 um), over the nominal peak."""
    grid, aperture, prop = hcipy_optics(core, **optics)
    wavelengths = WAVELENGTH * (1 + bandwidth * (np.arange(samples) + 0.5 - samples / 2) / samples)
    total = 0
    for wavelength in wavelengths:
        wf = hcipy.Wavefront(aperture * np.exp(1j * phase * WAVELENGTH / wavelength), wavelength)
        if element is not None:
            wf = element(wf)
        total = total + prop(wf).power / samples
    return total / nominal_peak(core)


@pytest.mark.parametrize("env_id, bandwidth, samples", [
    ("NCPA-StaticSI-v0", 0.2, 5), ("NCPA-StaticSI-v0", 0.1, 2), ("NCPA-StaticPC-v0", 0.15, 4)])
def test_broadband_image_equals_hcipy_sum_over_wavelengths(env_id, bandwidth, samples):
    env = gym.make(env_id, bandwidth=bandwidth, bandwidth_samples=samples, plate_scale_error=-0.02)
    screen, command, _, info = step_known(env)
    core = env.unwrapped.core
    phase = screen - command @ np.asarray(core.dm_modes_rad, dtype=np.float64)
    res = 0.98 * WAVELENGTH / TELESCOPE_DIAMETER
    psf = hcipy_broadband(core, phase, bandwidth, samples, spatial_resolution=res)
    np.testing.assert_allclose(info["psf"].ravel(), psf, atol=1e-6)
    if "PC" in env_id:
        _, aperture, _ = hcipy_optics(core)
        image = hcipy_broadband(core, phase, bandwidth, samples, hcipy.PerfectCoronagraph(aperture, order=2),
                                spatial_resolution=res)
        np.testing.assert_allclose(info["image"].ravel(), image, atol=2e-7 * max(1, image.max()))


def test_broadband_unaberrated_psf_conserves_energy_and_smooths_the_rings():
    """Closed form: an unaberrated broadband PSF keeps the monochromatic flux (all of it inside a wide
    field) and its peak falls as the mean of (lambda_0 / lambda)^2."""
    bandwidth, samples = 0.2, 5
    env = gym.make("NCPA-StaticSI-v0", bandwidth=bandwidth, bandwidth_samples=samples, field_of_view=30.0)
    env.reset(seed=0)
    core = env.unwrapped.core
    psf, _ = core._focal_path.images(np.zeros((1, core.config.pupil_pixels ** 2), np.float32))
    mono = core.ideal_image
    ratios = 1 + bandwidth * ((np.arange(samples) + 0.5) / samples - 0.5)
    assert psf[0].max() == pytest.approx(np.mean(ratios ** -2.0), rel=1e-5)
    assert psf[0].sum() == pytest.approx(mono.sum(), rel=2e-3)


@pytest.mark.parametrize("vortex_offset, lyot_offset, bandwidth", [
    ((0.1, -0.05), (0.0, 0.0), 0.0), ((0.0, 0.0), (0.015, -0.01), 0.0), ((0.05, 0.0), (0.0, 0.01), 0.1)])
def test_vvc_offsets_and_bandwidth_equal_hcipy_vector_vortex(vortex_offset, lyot_offset, bandwidth):
    """HCIPy's Jones-matrix vector vortex (unpolarised light), centred, seeing the star at -d,
    imaged on the focal grid moved by -d: the vortex moved by d. The Lyot stop moved by s: HCIPy's
    ``Apodizer`` of the stop evaluated at p - s."""
    samples = 3
    env = gym.make("NCPA-StaticVVC-v0", noise=False, vortex_offset=vortex_offset, lyot_offset=lyot_offset,
                   bandwidth=bandwidth, bandwidth_samples=samples)
    screen, command, _, info = step_known(env, scale=0.2)
    core = env.unwrapped.core
    grid, aperture, _ = hcipy_optics(core)
    lyot = hcipy.Field(np.asarray(make_lyot_stop(grid.shifted(-TELESCOPE_DIAMETER * np.asarray(lyot_offset)))), grid)
    vvc = hcipy.VectorVortexCoronagraph(2, lyot_stop=hcipy.Apodizer(lyot), q=VORTEX_Q)
    phase = screen - command @ np.asarray(core.dm_modes_rad, dtype=np.float64)
    tilt = -2 * np.pi * (vortex_offset[0] * grid.x + vortex_offset[1] * grid.y) / TELESCOPE_DIAMETER

    def element(wf):
        wf = hcipy.Wavefront(wf.electric_field * np.exp(1j * tilt * WAVELENGTH / wf.wavelength), wf.wavelength,
                             input_stokes_vector=[1, 0, 0, 0])
        return vvc(wf)

    shift = -np.asarray(vortex_offset)
    if bandwidth:
        reference = hcipy_broadband(core, phase, bandwidth, samples, element, shift=shift)
    else:
        _, _, prop = hcipy_optics(core, shift=shift)
        wf = hcipy.Wavefront(aperture * np.exp(1j * phase), WAVELENGTH)
        reference = prop(element(wf)).power / nominal_peak(core)
    np.testing.assert_allclose(info["image"].ravel(), reference, atol=2e-7 * max(1, reference.max()) + 1e-8)
    assert np.abs(info["image"] - core.ideal_image).max() > 1e-5  # the offsets leak light


@pytest.mark.parametrize("env_id, keywords, differs", [
    ("NCPA-StaticSI-v0", {"bandwidth": 0.2, "plate_scale_error": 0.03}, True),
    ("NCPA-StaticPC-v0", {"bandwidth": 0.1, "plate_scale_error": -0.02}, False),
    ("NCPA-StaticVVC-v0", {"vortex_offset": (0.2, 0.1), "lyot_offset": (0.01, 0.0), "plate_scale_error": 0.02},
     True)])
def test_metrics_are_the_bench_own_and_the_observation_the_design(env_id, keywords, differs):
    """A flat wavefront: a Strehl of 1 and no coronagraphic light on any bench, while the observation
    (the frame minus the design's PSF_ideal) shows what differs from the design (nothing for the
    perfect coronagraph, perfect at every wavelength and plate scale)."""
    env = gym.make(env_id, noise=False, **keywords)
    env.reset(seed=0)
    env.unwrapped.core._next_phase[:] = 0.0
    obs, reward, _, _, info = env.step(np.zeros(55, np.float32))
    assert info["strehl"] == pytest.approx(1.0, abs=1e-6)
    assert info.get("coronagraphic_light", 0.0) == pytest.approx(0.0, abs=1e-9)
    assert (reward < -1e-3) if differs else (reward > -1e-6)


# -------------------------------------------------------------------------------- the detector
def frames(env, steps):
    """Measured frames (o^3 + PSF_ideal) and noiseless images of a static env under zero actions."""
    env.reset(seed=0)
    ideal = env.unwrapped.ideal_image
    measured, noiseless = [], []
    for _ in range(steps):
        obs, _, _, _, info = env.step(np.zeros(env.action_space.shape, np.float32))
        measured.append(obs["images"][0].astype(np.float64) ** 3 + ideal)
        noiseless.append(info["image"])
    return np.array(measured), np.array(noiseless)


def test_flat_field_error_is_a_fixed_pixel_gain_map():
    rms = 0.03
    measured, noiseless = frames(gym.make("NCPA-StaticSI-v0", flat_field_rms=rms), 3)
    gain = measured / noiseless
    np.testing.assert_allclose(gain, gain[:1].repeat(3, axis=0), rtol=1e-4)  # the same map every frame
    bright = noiseless[0] > 1e-3  # where float32 cube roots keep the ratio exact
    assert gain[0][bright].std() == pytest.approx(rms, rel=0.3)
    assert np.abs(gain[0][bright] - 1).max() <= 4 * rms + 1e-4


def test_read_noise_on_top_of_photon_and_background_noise():
    """Closed forms: the peak pixel of a circular pupil's PSF holds pi / (4 q^2) of the star's photons;
    a frame's variance is (image * peak_photons + background + read_noise^2) / peak_photons^2."""
    read = 3e4  # photo-electrons, so that read_noise^2 (9e8) dwarfs the background (1e8)
    env = gym.make("NCPA-StaticSI-v0", r0=1e4, noise=True, read_noise=read)
    core = env.unwrapped.core
    peak_photons = 3.67e9 * np.pi / (4 * 3.0 ** 2)  # (a binary pupil; the grey rim pixels add 1.3 %)
    assert core.peak_photons == pytest.approx(peak_photons, rel=0.02)
    peak_photons = core.peak_photons
    measured, noiseless = frames(env, 300)
    variance = (noiseless[0] * peak_photons + 1e8 + read ** 2) / peak_photons ** 2
    ratio = (measured - noiseless).var(axis=0) / variance
    assert np.median(ratio) == pytest.approx(1.0, abs=0.05)
    assert (measured - noiseless).mean() == pytest.approx(0.0, abs=3 * float(np.sqrt(variance.mean() / measured.size)))
    # without photon noise: read noise only, no background
    measured, noiseless = frames(gym.make("NCPA-StaticSI-v0", r0=1e4, read_noise=read), 100)
    assert np.median((measured - noiseless).var(axis=0)) * peak_photons ** 2 == pytest.approx(read ** 2, rel=0.1)


# ------------------------------------------------------------------------------------ the delay
@pytest.mark.parametrize("delay", [1, 2])
def test_extra_delay_shows_each_command_frames_later(delay):
    """Same screen and actions: the delayed env's frame t + delay is the exact env's frame t."""
    exact, late = gym.make("NCPA-StaticPC-v0"), gym.make("NCPA-StaticPC-v0", extra_delay=delay)
    exact.reset(seed=2)
    late.reset(seed=2)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, (6, 55)).astype(np.float32)
    seen_exact, seen_late = [], []
    for action in actions:
        seen_exact.append(exact.step(action)[0]["images"][0])
        obs, _, _, _, info = late.step(action)
        seen_late.append(obs["images"][0])
    for t in range(len(actions) - delay):
        np.testing.assert_array_equal(seen_late[t + delay], seen_exact[t])
    np.testing.assert_array_equal(late.unwrapped.core.dm, exact.unwrapped.core.dm)  # the commands themselves


# ---------------------------------------------------------------------------- refusals and API
@pytest.mark.parametrize("env_id, keywords, names", [
    ("NCPA-StaticSI-v0", {"bandwidth": -0.1}, "bandwidth"),
    ("NCPA-StaticSI-v0", {"bandwidth": 0.8}, "bandwidth"),
    ("NCPA-StaticSI-v0", {"dm_shift": (0.6, 0.0)}, "|dm_shift|"),
    ("NCPA-StaticSI-v0", {"dm_shift": (0.4, 0.4)}, "|dm_shift|"),
    ("NCPA-StaticSI-v0", {"dm_shift": (0.1,)}, "dm_shift"),
    ("NCPA-StaticSI-v0", {"dm_shift": "xy"}, "dm_shift"),
    ("NCPA-StaticSI-v0", {"dm_gain_error": -1.0}, "dm_gain_error"),
    ("NCPA-StaticSI-v0", {"dm_gain_error": float("nan")}, "dm_gain_error"),
    ("NCPA-StaticSI-v0", {"dm_mode_gain_rms": -0.01}, "dm_mode_gain_rms"),
    ("NCPA-StaticSI-v0", {"dm_rotation": 270.0}, "dm_rotation"),
    ("NCPA-StaticSI-v0", {"dm_magnification": -0.5}, "dm_magnification"),
    ("NCPA-StaticSI-v0", {"plate_scale_error": 0.7}, "plate_scale_error"),
    ("NCPA-StaticSI-v0", {"read_noise": -5.0}, "read_noise"),
    ("NCPA-StaticSI-v0", {"flat_field_rms": 0.5}, "flat_field_rms"),
    ("NCPA-StaticSI-v0", {"bandwidth_samples": 1}, "bandwidth_samples"),
    ("NCPA-StaticSI-v0", {"extra_delay": 1.5}, "extra_delay"),
    ("NCPA-StaticSI-v0", {"extra_delay": -1}, "extra_delay"),
    ("NCPA-StaticSI-v0", {"bench_seed": True}, "bench_seed"),
    ("NCPA-StaticSI-v0", {"vortex_offset": (0.1, 0.0)}, "vortex_offset"),
    ("NCPA-StaticPC-v0", {"lyot_offset": (0.01, 0.0)}, "lyot_offset"),
    ("NCPA-StaticVVC-v0", {"vortex_offset": (1.5, 0.0)}, "|vortex_offset|"),
    ("NCPA-StaticVVC-v0", {"lyot_offset": (LYOT_OFFSET_LIMIT + 1e-3, 0.0)}, "|lyot_offset|"),
])
def test_bad_magnitudes_are_refused_with_one_clear_error(env_id, keywords, names):
    for make in (gym.make, lambda i, **kw: gym.make_vec(i, num_envs=2, **kw)):
        with pytest.raises(ValueError) as error:
            make(env_id, **keywords)
        assert str(error.value).startswith(names + " ")


def test_unknown_keyword_lists_the_bench_errors_among_the_valid_ones():
    with pytest.raises(TypeError, match="unexpected keyword argument 'dm_gain'") as error:
        gym.make("NCPA-StaticSI-v0", dm_gain=0.1)
    for name in BenchErrors.field_names():
        assert name in str(error.value)


def test_errors_reach_the_vector_env_pickle_and_json_spec():
    keywords = {"dm_gain_error": 0.1, "dm_shift": [0.02, 0.0], "plate_scale_error": 0.02, "bandwidth": 0.1,
                "read_noise": 50.0, "extra_delay": 1}
    single = [gym.make("NCPA-StaticPC-v0", noise=True, **keywords) for _ in range(2)]
    envs = gym.make_vec("NCPA-StaticPC-v0", num_envs=2, noise=True, **keywords)
    obs, _ = envs.reset(seed=4)
    actions = np.full((2, 55), 0.2, np.float32)
    obs, reward, *_ = envs.step(actions)
    for i, env in enumerate(single):
        env.reset(seed=4 + i)
        one, r, *_ = env.step(actions[i])
        np.testing.assert_allclose(obs["images"][i], one["images"], atol=1e-5)
        assert reward[i] == pytest.approx(r, rel=1e-5)
    env = single[0]
    assert env.unwrapped.bench_errors.dm_shift == (0.02, 0.0)
    clone = pickle.loads(pickle.dumps(env))
    a = env.step(actions[0])
    b = clone.step(actions[0])
    np.testing.assert_array_equal(a[0]["images"], b[0]["images"])
    assert gym.envs.registration.EnvSpec.from_json(env.spec.to_json()).kwargs["dm_shift"] == [0.02, 0.0]


@pytest.mark.slow
def test_errors_reach_the_worker_processes_and_pass_the_env_checker():
    from gymnasium.utils.env_checker import check_env

    keywords = {"dm_gain_error": 0.1, "dm_rotation": 3.0, "plate_scale_error": 0.02, "read_noise": 50.0,
                "flat_field_rms": 0.02, "extra_delay": 1}
    results = []
    for workers in (0, 2):
        envs = gym.make_vec("NCPA-DynamicSI-v0", num_envs=4, num_workers=workers, **keywords)
        envs.reset(seed=1)
        results.append(envs.step(np.full((4, 55), 0.1, np.float32)))
        envs.close()
    np.testing.assert_allclose(results[0][0]["images"], results[1][0]["images"], atol=1e-5)
    check_env(gym.make("NCPA-StaticVVC-v0", vortex_offset=(0.05, 0.0), lyot_offset=(0.0, 0.01),
                       **keywords).unwrapped, skip_render_check=True)


# ------------------------------------------------------------------- nominal calibration only
PERTURBED = {"dm_gain_error": 0.1, "dm_mode_gain_rms": 0.05, "dm_shift": (0.02, 0.01), "dm_rotation": 2.0,
             "dm_magnification": 0.02, "plate_scale_error": 0.03, "bandwidth": 0.1}


@pytest.mark.parametrize("env_id", ["NCPA-StaticSI-v0", "NCPA-StaticPC-v0"])
def test_controllers_calibrate_from_the_nominal_design_not_the_truth(env_id):
    """``BenchCalibration.from_env`` (Fast & Furious, EFC) and ``OpticsDynamics.from_env`` (the
    optics-model agents) of a perturbed bench are those of the error-free one, and that model
    predicts the error-free bench's frames, not the perturbed bench's: were they to read the truth,
    the first assertions fail."""
    from po4ncpa_agent.optics_model import OpticsDynamics

    nominal, perturbed = gym.make(env_id), gym.make(env_id, **PERTURBED)
    cal, cal_nominal = BenchCalibration.from_env(perturbed), BenchCalibration.from_env(nominal)
    for name in ("aperture", "mode_maps", "z_max", "m1", "m2", "ideal_field", "ideal_image"):
        np.testing.assert_array_equal(getattr(cal, name), getattr(cal_nominal, name))
    model, model_nominal = OpticsDynamics.from_env(perturbed), OpticsDynamics.from_env(nominal)
    for (name, a), (_, b) in zip(model.state_dict().items(), model_nominal.state_dict().items()):
        np.testing.assert_array_equal(a.numpy(), b.numpy(), err_msg=name)
    truth = perturbed.unwrapped.core
    assert not np.allclose(cal.mode_maps, truth._true_dm_modes, atol=1e-6)  # the truth differs ...

    # ... and the model's frames are the nominal bench's: a flat screen, one action
    action = np.random.default_rng(1).uniform(-0.5, 0.5, 55).astype(np.float32)
    images = []
    for env in (nominal, perturbed):
        env.reset(seed=0)
        env.unwrapped.core._next_phase[:] = 0.0
        images.append(env.step(action)[4]["image"])
    command = np.clip(action * cal.z_max, -cal.z_max, cal.z_max)
    predicted = (np.abs(cal.fields(-command @ cal.mode_maps)) ** 2).sum(axis=0)
    error_nominal, error_truth = (np.abs(predicted - image).max() for image in images)
    assert error_nominal < 2e-6
    assert error_truth > 100 * error_nominal
