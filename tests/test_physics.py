"""Physics checked against numbers computed independently of the env's code: plain HCIPy
propagations, HCIPy phase screens, the Marechal approximation and the paper's table."""

import gymnasium as gym
import hcipy
import numpy as np
import pytest

import ncpa_gym  # noqa: F401  (registers the envs)
from ncpa_gym.optics import TELESCOPE_DIAMETER, VORTEX_Q, make_lyot_stop

WAVELENGTH = 11e-6


def hcipy_setup(core):
    """Plain HCIPy pupil grid, aperture, focal grid (lambda = 1 so lambda/D = 1/D) and propagator."""
    n = core.config.pupil_pixels
    grid = hcipy.make_pupil_grid(n, TELESCOPE_DIAMETER)
    aperture = hcipy.Field(core.optics.aperture, grid)
    focal = hcipy.make_focal_grid(3, 5.5, spatial_resolution=1 / TELESCOPE_DIAMETER)
    prop = hcipy.FraunhoferPropagator(grid, focal)
    peak = prop(hcipy.Wavefront(aperture + 0j, 1.0)).power.max()
    return grid, aperture, prop, peak


def core_images(core, phase):
    field = (core.optics.aperture * np.exp(1j * phase)).astype(np.complex64)
    n = core.config.pupil_pixels
    psf, image = core._images_from_field(field.reshape(1, n, n))
    return psf[0], image[0]


@pytest.mark.parametrize("env_id", ["NCPA-StaticSI-v0", "NCPA-StaticPC-v0", "NCPA-StaticVVC-v0"])
def test_fast_path_matches_plain_hcipy_propagation(env_id):
    core = gym.make(env_id).unwrapped.core
    grid, aperture, prop, peak = hcipy_setup(core)
    phase = np.random.default_rng(0).standard_normal(grid.size) * 0.5
    wf = hcipy.Wavefront(aperture * np.exp(1j * phase), 1.0)
    kind = core.config.focal_plane
    if kind == "SI":
        reference = prop(wf).power
    elif kind == "PC":
        reference = prop(hcipy.PerfectCoronagraph(aperture, order=2)(wf)).power
    else:  # HCIPy's Jones-matrix vector vortex, unpolarised light
        vvc = hcipy.VectorVortexCoronagraph(2, lyot_stop=hcipy.Apodizer(make_lyot_stop(grid)), q=VORTEX_Q)
        wf = hcipy.Wavefront(wf.electric_field, 1.0, input_stokes_vector=[1, 0, 0, 0])
        reference = prop(vvc(wf)).power
    psf, image = core_images(core, phase)
    # float32 rounding: ~3e-7 near the PSF core (peak 1, BLAS-kernel dependent); the coronagraphic
    # images are 1e3 fainter, so their bound is tighter
    atol = 1e-6 if kind == "SI" else 2e-7 * max(1, reference.max() / peak) + 1e-8
    np.testing.assert_allclose(image.ravel(), reference / peak, atol=atol)
    np.testing.assert_allclose(psf.ravel(), prop(hcipy.Wavefront(aperture * np.exp(1j * phase), 1.0)).power / peak,
                               atol=1e-6)


def hcipy_screen_rms_nm(n_screens, pupil_pixels=64):
    """Median piston/tip/tilt-removed RMS (nm) of HCIPy's own von Karman screens."""
    grid = hcipy.make_pupil_grid(pupil_pixels, TELESCOPE_DIAMETER)
    aperture = hcipy.evaluate_supersampled(hcipy.make_circular_aperture(TELESCOPE_DIAMETER), grid, 8)
    cn2 = hcipy.Cn_squared_from_fried_parameter(95.0, WAVELENGTH)
    ptt = hcipy.make_zernike_basis(3, TELESCOPE_DIAMETER, grid).transformation_matrix
    rms = []
    for k in range(n_screens):
        layer = hcipy.FiniteAtmosphericLayer(grid, cn2, 500.0, oversampling=8, seed=k)
        opd = np.asarray(layer.phase_for(WAVELENGTH)) * WAVELENGTH / (2 * np.pi) * 1e9
        w = np.asarray(aperture)
        coeffs = np.linalg.lstsq(ptt * w[:, None] ** 0.5, opd * w**0.5, rcond=None)[0]
        residual = opd - ptt @ coeffs
        rms.append(np.sqrt(np.sum(w * residual**2) / w.sum()))
    return np.median(rms)


def test_screen_rms_matches_hcipy_and_paper():
    envs = gym.make_vec("NCPA-StaticSI-v0", num_envs=200)
    _, infos = envs.reset(seed=0)
    ours = np.median(infos["residual_rms_nm"])
    theirs = hcipy_screen_rms_nm(80)
    assert ours == pytest.approx(theirs, rel=0.08)
    assert ours == pytest.approx(286.0, rel=0.08)  # the paper: median about 286 nm


def hcipy_pc_light(core, phase):
    grid, aperture, prop, peak = hcipy_setup(core)
    ideal_sum = prop(hcipy.Wavefront(aperture + 0j, 1.0)).power.sum()
    wf = hcipy.Wavefront(aperture * np.exp(1j * phase), 1.0)
    return prop(hcipy.PerfectCoronagraph(aperture, order=2)(wf)).power.sum() / ideal_sum


def test_perfect_coronagraph_open_loop_and_fitting_light():
    """Paper: 2.75 % open loop and 0.104 % fitting error; fitting recomputed here with HCIPy modes."""
    envs = gym.make_vec("NCPA-StaticPC-v0", num_envs=120)
    _, infos = envs.reset(seed=1)
    open_loop = infos["coronagraphic_light"].mean()
    core = envs.unwrapped.core
    grid, aperture, _, _ = hcipy_setup(core)
    modes = np.asarray(hcipy.make_zernike_basis(58, TELESCOPE_DIAMETER, grid).transformation_matrix)
    w = np.asarray(aperture) ** 0.5
    fitted, independent = [], []
    actions = (envs.unwrapped.peek_next_ncpa_coeffs() - core.dm) / core.z_max
    for i in range(0, 120, 10):  # the HCIPy recomputation is slower: a subset
        phase = core._next_phase[i].astype(np.float64)
        coeffs = np.linalg.lstsq(modes * w[:, None], phase * w, rcond=None)[0]
        independent.append(hcipy_pc_light(core, phase - modes[:, 3:] @ coeffs[3:]))
    _, _, _, _, infos = envs.step(np.clip(actions, -1, 1).astype(np.float32))
    unclipped = np.all(np.abs(actions) <= 1, axis=1)
    fitted = infos["coronagraphic_light"]
    assert open_loop == pytest.approx(0.0275, rel=0.15)
    assert fitted[unclipped].mean() == pytest.approx(0.00104, rel=0.15)
    subset = np.arange(0, 120, 10)
    keep = unclipped[subset]
    np.testing.assert_allclose(fitted[subset][keep], np.array(independent)[keep], rtol=2e-3)


def test_marechal_approximation_for_small_aberrations():
    env = gym.make("NCPA-StaticSI-v0", r0=1500.0)
    for seed in range(5):
        _, info = env.reset(seed=seed)
        sigma = info["residual_rms_nm"] * 2 * np.pi / (WAVELENGTH * 1e9)
        assert sigma < 0.05
        assert info["strehl"] == pytest.approx(np.exp(-sigma**2), abs=3e-4)


@pytest.mark.parametrize("env_id", ["NCPA-StaticSI-v0", "NCPA-StaticPC-v0", "NCPA-StaticVVC-v0"])
def test_unaberrated_frame_gives_zero_observation_and_reward(env_id):
    env = gym.make(env_id, noise=False)
    env.reset(seed=0)
    core = env.unwrapped.core
    core._next_phase[:] = 0.0  # a flat wavefront for the coming frame
    core.dm[:] = 0.0
    obs, reward, *_ = env.step(np.zeros(55, np.float32))
    assert np.abs(obs["images"][0]).max() < 1e-3
    assert reward > -1e-5


def test_even_modes_are_sign_ambiguous_in_standard_imaging():
    core = gym.make("NCPA-StaticSI-v0").unwrapped.core
    grid = hcipy.make_pupil_grid(core.config.pupil_pixels, TELESCOPE_DIAMETER)
    zernike = hcipy.make_zernike_basis(10, TELESCOPE_DIAMETER, grid).transformation_matrix
    for noll, even in [(4, True), (5, True), (6, True), (7, False), (8, False)]:
        mode = 0.3 * np.asarray(zernike[:, noll - 1])
        plus, _ = core_images(core, mode)
        minus, _ = core_images(core, -mode)
        difference = np.abs(plus - minus).max()
        if even:
            assert difference < 1e-5
        else:
            assert difference > 1e-2


def test_vvc_unaberrated_residual_on_elt_pupil():
    """The ELT pupil (central obstruction, spiders) leaks light through a charge-2 vortex; the env's
    PSF_ideal is that residual, computed here independently with HCIPy's vector vortex."""
    core = gym.make("NCPA-StaticVVC-v0").unwrapped.core
    grid, aperture, prop, peak = hcipy_setup(core)
    vvc = hcipy.VectorVortexCoronagraph(2, lyot_stop=hcipy.Apodizer(make_lyot_stop(grid)), q=VORTEX_Q)
    wf = hcipy.Wavefront(aperture + 0j, 1.0, input_stokes_vector=[1, 0, 0, 0])
    residual = prop(vvc(wf)).power / peak
    np.testing.assert_allclose(core.ideal_image.ravel(), residual, atol=1e-7)
    light = residual.sum() / (prop(hcipy.Wavefront(aperture + 0j, 1.0)).power.sum() / peak)
    assert 1e-3 < light < 0.1  # imperfect rejection, well below the unocculted PSF
    # The thicker crane spider breaks the up-down symmetry of the pupil.
    pupil = core.optics.aperture.reshape(grid.shape)
    assert np.abs(pupil - pupil[::-1]).max() > 0.1


@pytest.mark.parametrize("r0, paper_rms_nm", [(95.0, 520.0), (20.0, 1902.0), (10.0, 3377.0)])
def test_screen_rms_with_tip_tilt_kept_matches_paper_r0_sweep(r0, paper_rms_nm):
    """The paper's numbers (docs/env_contract.md): median piston-removed RMS of the r0 sweep (tip/tilt kept)."""
    envs = gym.make_vec("NCPA-StaticSI-v0", num_envs=300, remove_tip_tilt=False, r0=r0)
    _, infos = envs.reset(seed=0)
    assert np.median(infos["residual_rms_nm"]) == pytest.approx(paper_rms_nm, rel=0.08)


def test_vvc_factored_operator_matches_plain_hcipy_scalar_vortices():
    """The env's VVC image (the SVD-truncated operators, ``optics.vortex_left/right/basis``) against
    plain HCIPy: scalar vortices of charge +2 and -2 (the two circular polarisations), the Lyot
    stop and the focal propagation, in float64, for a batch of random aberrated ELT-pupil fields.
    Both the factored path and the dense complex64 operator stay within float32 rounding: a few
    1e-9 of the PSF peak, 2e-8 for the bright tilted field (the bounds here are 1.4e-8 and 5.7e-8,
    tighter than the 2e-7 above)."""
    core = gym.make("NCPA-StaticVVC-v0").unwrapped.core
    optics = core.optics
    grid, aperture, prop, peak = hcipy_setup(core)
    lyot = hcipy.Apodizer(make_lyot_stop(grid))
    vortices = [hcipy.VortexCoronagraph(grid, charge, lyot_stop=lyot, q=VORTEX_Q) for charge in (2, -2)]
    rng = np.random.default_rng(3)
    phases = [rng.standard_normal(grid.size) * rms for rms in (0.0, 0.05, 0.5, 2.0)]
    # and a bright one: 0.5 lambda/D of tilt and 0.3 rad (the image peaks at 4.7e-2 of the PSF's)
    phases.append(2 * np.pi * 0.5 * grid.x / TELESCOPE_DIAMETER + rng.standard_normal(grid.size) * 0.3)
    phases = np.array(phases)
    references = []
    for phase in phases:
        wf = hcipy.Wavefront(aperture * np.exp(1j * phase), 1.0)
        references.append(np.mean([prop(vortex(wf)).power for vortex in vortices], axis=0) / peak)
    references = np.array(references)
    n = core.config.pupil_pixels
    fields = (optics.aperture * np.exp(1j * phases)).astype(np.complex64)
    _, images = core._images_from_field(fields.reshape(-1, n, n))  # one batch of 5
    assert images.dtype == np.float32
    assert references.max() > 2e-2
    # float32 rounding: 1e-8 of the PSF peak plus 1e-6 of the brightest pixel (2e-8 at 4.7e-2)
    atol = 1e-8 + 1e-6 * references.max(axis=1, keepdims=True)
    assert np.all(np.abs(images.reshape(len(phases), -1) - references) <= atol)
    for i, phase in enumerate(phases):  # one at a time (the single-env shapes) gives the same
        assert np.all(np.abs(core_images(core, phase)[1].ravel() - images[i].ravel()) <= atol[i])
    # The dense operators (the calibration's Jacobian and the exact-model policy use them), loaded
    # on first use, agree with HCIPy to the same bound.
    dense = optics.vortex_operator
    assert dense.shape == (2, 33 * 33, optics.vortex_pixels.size)
    pupil = fields[:, optics.vortex_pixels]
    dense_images = np.mean([np.abs(pupil @ op.T) ** 2 for op in dense], axis=0) / optics.ideal_peak
    assert np.all(np.abs(dense_images - references) <= atol)


def test_vvc_dense_operator_is_loaded_only_on_first_use():
    from ncpa_gym.optics import build_optics
    optics = build_optics.__wrapped__(48, "VVC")  # a fresh instance (build_optics is lru-cached)
    assert "vortex_operator" not in optics.__dict__
    assert optics.vortex_left.shape[1] == 2 * optics.vortex_right.shape[1]
    assert optics.vortex_operator is optics.vortex_operator  # loaded once, then kept
    assert build_optics.__wrapped__(48, "SI").vortex_operator is None
