"""po4ncpa_agent.tracking: the linearised tracked fit, against the model's own images and its
exact Gauss-Newton fit, and in closed loop on the real env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401
from po4ncpa_agent.controller import STAGES, optics_feedback, optics_feedback_acquired
from po4ncpa_agent.tracked_config import DIVERSITY, ESTIMATORS, default_estimator
from po4ncpa_agent.optics_model import OpticsDynamics
from po4ncpa_agent.tracking import DiversityFit, LinearisedFit

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def model():
    """Standard imaging, the focal plane whose controllers use the linearised fit."""
    model = OpticsDynamics.from_env(gym.make("NCPA-DynamicSI-v0"), extra_modes=20).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def _case(model, seed=0):
    """Two frames of a known state z (the older one at a known DM offset), and a prior near z."""
    g = torch.Generator().manual_seed(seed)
    p, k = model.n_modal, model.n_commands
    z = 0.05 * torch.randn(p, generator=g)
    offsets = torch.zeros(2, p)
    offsets[0, :k] = 0.08 * torch.randn(k, generator=g)
    with torch.no_grad():
        frames = model.render(z[None] + offsets)
    prior = z + 0.02 * torch.randn(p, generator=g)
    return z, frames, offsets, prior


def test_the_images_are_the_models_own(model):
    z, frames, offsets, _ = _case(model)
    fit = LinearisedFit(model, 3)
    rendered = fit.render(z[None] + offsets).reshape(frames.shape)
    assert torch.allclose(rendered, frames, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["NCPA-DynamicSI-v0", "NCPA-DynamicPC-v0"])
def test_the_jacobians_error_is_first_order_in_the_phase(env_id):
    """The image Jacobian from the field derivative at zero phase against the model's exact one
    (``OpticsDynamics._jacobian``): equal at zero phase, and a relative error that doubles with
    the phase (behind the perfect coronagraph the Jacobian itself is first order in it)."""
    model = OpticsDynamics.from_env(gym.make(env_id), extra_modes=20).eval()
    fit = LinearisedFit(model, 3)
    direction = torch.randn(1, 1, model.n_modal, generator=torch.Generator().manual_seed(1))
    errors = []
    for amplitude in (0.0, 0.002, 0.004):
        x = amplitude * direction
        _, exact = model._jacobian(x, model._ideal())
        focal, _ = fit.fields(x[0])
        focal = focal.unflatten(-1, (fit.channels, -1))
        approx = ((focal.real[..., None] * fit.d_real + focal.imag[..., None] * fit.d_imag)
                  .sum(1) * fit.scale)
        error = (approx - exact[0]).abs().max() / exact.abs().max().clamp_min(1e-12)
        errors.append(float(error.detach()))
    assert errors[0] < 1e-4
    assert 1.6 < errors[2] / errors[1] < 2.4, errors


@pytest.mark.parametrize("env_id", ["NCPA-DynamicSI-v0", "NCPA-DynamicVVC-v0"])
def test_moved_fields_are_exact_to_first_order_in_the_move(env_id):
    """A focal field moved by the fixed derivative (``F + D d``, no transform) against the focal
    transform of the moved state, at a state off zero: the error falls as the move squared at
    zero phase, and stays a small fraction of the field's change at the state."""
    model = OpticsDynamics.from_env(gym.make(env_id), extra_modes=10).eval()
    fit = DiversityFit(model, passes=1, absolute_weight=1.0, one_transform=True)
    g = torch.Generator().manual_seed(2)
    direction = torch.randn(model.n_modal, generator=g)
    direction = direction / direction.norm()

    def error(x, size):
        focal, _ = fit.fields(x[None])
        focal = focal.unflatten(-1, (fit.channels, -1))
        moved, _ = fit.moved(focal, size * direction[None])
        exact, _ = fit.fields(x[None] + size * direction)
        exact = exact.unflatten(-1, (fit.channels, -1))
        return float((moved - exact).abs().max() / (exact - focal).abs().max())

    zero = torch.zeros(model.n_modal)
    small, twice = error(zero, 0.04), error(zero, 0.08)  # above float32 rounding
    assert 1.6 < twice / small < 2.4, (small, twice)  # relative to a change linear in the move
    state = 0.05 * torch.randn(model.n_modal, generator=g)
    assert error(state, 0.02) < 0.15


def test_the_fit_lowers_the_cost_towards_the_exact_fit(model):
    """From a prior off the truth, the fit's images match the frames better than the prior's, and
    the state lands nearer the exact Gauss-Newton fit than the prior is."""
    z, frames, offsets, prior = _case(model)
    fit = LinearisedFit(model, 6)
    eye = torch.eye(model.n_modal)[None]
    state = fit.fit(frames, offsets, prior[None], 0.003, eye)[0]
    exact = model.infer(frames[None], offsets[None], iterations=6, twin_restart=False,
                        prior=prior[None], prior_weight=0.003)[0]

    def cost(x):
        return float(((model.render(x[None] + offsets) - frames) ** 2).sum())

    assert cost(state) < 0.5 * cost(prior)
    assert (state - exact).norm() < 0.75 * (prior - exact).norm()


def test_sign_candidates_share_the_curvature(model):
    """The twin's sign map takes the one-factor path, a general map the congruence of the first
    candidate's curvature, with the same result; the twin candidate fits the frames worse. The
    fit keeps its states' observations of the frames (the twin check's)."""
    z, frames, offsets, prior = _case(model)
    fit = LinearisedFit(model, 3)
    twin = model.twin_matrix()
    starts = torch.stack([torch.eye(model.n_modal), twin])
    priors = torch.stack([prior, prior @ twin.T])
    both = fit.fit(frames, offsets, priors, 0.003, starts)
    seen = fit.render(both[:, None] + offsets)
    assert torch.allclose(fit.observations, seen, atol=1e-5)  # what the twin check reuses
    cost = ((seen - frames.flatten(1)) ** 2).sum(dim=(1, 2))
    assert cost[0] < cost[1]
    general = starts.clone()
    general[1, 0, 1] = 1e-3  # no longer a sign map
    other = fit.fit(frames, offsets, priors, 0.003, general)
    assert torch.allclose(other[0], both[0], atol=1e-4)


def test_the_curvature_is_kept_for_its_fits_and_forgotten_at_reset(model):
    """With ``curvature_every`` K the curvature of the first fit serves the next K - 1: a later
    frame's fit from it still lowers the cost as a rebuilt one does, the K-th fit rebuilds it,
    and a reset forgets it."""
    z, frames, offsets, prior = _case(model)
    eye = torch.eye(model.n_modal)[None]
    kept, fresh = LinearisedFit(model, 3, curvature_every=3), LinearisedFit(model, 3)
    kept.fit(frames, offsets, prior[None], 0.003, eye)
    first = kept._kept[0]
    z2, frames2, offsets2, prior2 = _case(model, seed=5)
    state = kept.fit(frames2, offsets2, prior2[None], 0.003, eye)[0]
    assert kept._kept[0] is first
    rebuilt = fresh.fit(frames2, offsets2, prior2[None], 0.003, eye)[0]

    def cost(x):
        return float(((model.render(x[None] + offsets2) - frames2) ** 2).sum())

    assert cost(state) < 0.5 * cost(prior2) and cost(state) < 1.5 * cost(rebuilt)
    kept.fit(frames2, offsets2, prior2[None], 0.003, eye)
    assert kept._kept[0] is first
    kept.fit(frames2, offsets2, prior2[None], 0.003, eye)
    assert kept._kept[0] is not first
    kept.reset()
    assert kept._kept is None


def test_bad_input_is_refused():
    model = OpticsDynamics.from_env(gym.make("NCPA-DynamicSI-v0"), extra_modes=0)
    with pytest.raises(ValueError, match="iterations"):
        LinearisedFit(model, 0)
    with pytest.raises(ValueError, match="curvature_every"):
        LinearisedFit(model, 3, curvature_every=0)
    with pytest.raises(ValueError, match="damping"):
        LinearisedFit(model, 3, damping=-1.0)
    env = gym.make("NCPA-DynamicSI-v0")
    with pytest.raises(ValueError, match="fit must be None or one of"):
        optics_feedback(env, fit="newton")


@pytest.mark.slow
def test_each_focal_plane_gets_the_estimator_measured_best_there():
    """The diversity fit behind the coronagraphs and with an acquisition; the linearised fit on
    standard imaging with the forecast; Gauss-Newton on standard imaging without it."""
    assert set(ESTIMATORS) == {"gauss-newton", "linearised", "diversity"}
    assert default_estimator("none", forecast=True, acquisition=False) == "linearised"
    assert default_estimator("none", forecast=False, acquisition=False) == "gauss-newton"
    for args in (("none", True, True), ("perfect", True, False), ("perfect", False, False),
                 ("vortex", True, False), ("vortex", False, False)):
        assert default_estimator(*args) == "diversity", args
    with pytest.raises(ValueError, match="focal plane must be one of"):
        default_estimator("lyot", True, False)

    def fit(controller):
        return controller.config.estimator.fit, controller.config.estimator.iterations

    si = gym.make("NCPA-DynamicSI-v0")
    assert fit(optics_feedback(si, extra_modes=0, forecast=False))[0] == "gauss-newton"
    assert fit(optics_feedback(si)) == ("linearised", 3)
    assert fit(optics_feedback_acquired(si, extra_modes=0)) == ("diversity", DIVERSITY["none"]["passes"])
    assert fit(optics_feedback(gym.make("NCPA-DynamicPC-v0"), extra_modes=0, forecast=False)) == (
        "diversity", DIVERSITY["perfect"]["passes"])


@pytest.mark.slow
def test_closes_the_loop_in_real_time_steps_on_dynamic_si():
    """The state feedback with the forecast and the linearised fit keeps dynamic SI's Strehl up,
    and books its time in the stages."""
    steps = 80
    env = gym.make("NCPA-DynamicSI-v0", max_episode_steps=steps)
    controller = optics_feedback(env)
    obs, info = env.reset(seed=3)
    strehl = []
    for _ in range(steps):
        action, _ = controller.predict(obs)
        obs, _, _, _, info = env.step(action)
        strehl.append(info["strehl"])
    strehl = np.array(strehl)
    assert np.median(strehl[20:]) > 0.99 and strehl[20:].mean() > 0.985
    assert set(controller.stage_seconds) == set(STAGES)
    assert controller.stage_seconds["fit"] > 0 and controller.stage_seconds["twin check"] > 0


@pytest.mark.parametrize("env_id, absolute_weight, one_transform",
                         [("NCPA-DynamicPC-v0", 0.0, False), ("NCPA-DynamicVVC-v0", 1.0, False),
                          ("NCPA-DynamicVVC-v0", 1.0, True), ("NCPA-DynamicSI-v0", 1.0, False)])
def test_the_diversity_fit_finds_the_state_and_its_sign_from_the_frames_difference(
        env_id, absolute_weight, one_transform):
    """Two frames of a known state, the older one at a known DM offset, fitted from the wrong
    sign candidate (behind the coronagraphs the negated state, whose single image is the state's
    to first order; on SI its twin): the relinearised solves land near the state, within a quarter
    of the candidate's distance, and their images are the frames. Started at the state the fit
    stays within 15 % of it (25 % with one focal transform per fit): the ridge shrinks what two
    frames barely see."""
    model = OpticsDynamics.from_env(gym.make(env_id), extra_modes=0).eval()
    z, frames, offsets, _ = _case(model, seed=1)
    fit = DiversityFit(model, passes=8, absolute_weight=absolute_weight, one_transform=one_transform)
    start = -z if model.coronagraph != "none" else z @ model.twin_matrix().T
    found = fit.fit(frames, offsets, start[None], prior_weight=1e-4)[0]
    assert (found - z).norm() < (start - z).norm() / 4, float((found - z).norm() / z.norm())
    rendered = fit.render(found[None] + offsets).reshape(frames.shape)
    assert (rendered - frames).norm() < 0.1 * frames.norm()
    again = fit.fit(frames, offsets, z[None], prior_weight=1e-4)[0]
    # one transform: the older frame's field is moved by its DM offset (0.08 rad a mode here),
    # exact to first order only
    assert (again - z).norm() < (0.25 if one_transform else 0.15) * z.norm()


def test_the_chords_passes_land_where_the_relinearised_curvatures_do(model):
    """``chord``: the first pass is the exact one's, bit for bit; the later passes, on its curvature with the
    residuals relinearised, land within 2 % of the prior's distance of where passes that rebuild
    the curvature land (near the state: the tracking's case)."""
    for seed in range(3):
        z, frames, offsets, prior = _case(model, seed)
        exact, chord = (DiversityFit(model, passes, 1.0, chord=c).fit(frames, offsets, prior[None], 0.003)[0]
                        for passes, c in ((1, False), (1, True)))
        assert torch.equal(chord, exact)
        exact, chord = (DiversityFit(model, 2, 1.0, chord=c).fit(frames, offsets, prior[None], 0.003)[0]
                        for c in (False, True))
        assert (exact - z).norm() < 0.7 * (prior - z).norm()
        assert (chord - exact).norm() < 0.02 * (prior - z).norm()


@pytest.mark.slow
def test_the_sign_candidates_come_every_twin_every_fits():
    """With the acquisition on SI the diversity fit tracks: the state and its twin are fitted on
    one tracked fit in ``DIVERSITY["none"]["twin_every"]``, the state alone on the others."""
    env = gym.make("NCPA-DynamicSI-v0", remove_tip_tilt=False, max_episode_steps=40)
    controller = optics_feedback_acquired(env, extra_modes=0)
    estimator = controller.estimator
    fit, candidates = estimator._fit.fit, []

    def counted(frames, offsets, priors, prior_weight):
        candidates.append(len(priors))
        return fit(frames, offsets, priors, prior_weight)

    estimator._fit.fit = counted
    obs, _ = env.reset(seed=0)
    for _ in range(40):
        obs, *_ = env.step(controller.predict(obs)[0])
    every = DIVERSITY["none"]["twin_every"]
    assert every > 1 and len(candidates) > 3 * every  # tracked from a zero state after the acquisition
    assert candidates == [2 if i % every == 0 else 1 for i in range(len(candidates))], candidates


def test_the_diversity_fits_bad_input_is_refused(model):
    with pytest.raises(ValueError, match="passes"):
        DiversityFit(model, passes=0, absolute_weight=1.0)
    with pytest.raises(ValueError, match="absolute_weight"):
        DiversityFit(model, passes=1, absolute_weight=-1.0)
    z, frames, offsets, prior = _case(model)
    with pytest.raises(ValueError, match="at least two frames"):
        DiversityFit(model, 1, 1.0).fit(frames[:1], offsets[:1], prior[None], 0.003)
    with pytest.raises(ValueError, match="frames_per_fit >= 2"):
        optics_feedback(gym.make("NCPA-DynamicPC-v0"), extra_modes=0, frames_per_fit=1)
