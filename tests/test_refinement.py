"""po4ncpa_agent.refinement: the tracked controller's online refinement of its optics model's
command maps (beyond the paper), on the real static SI env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401
from benchmarks.agents import parse_agent_specs
from benchmarks.registry import make_agent
from po4ncpa_agent.controller import TrackedController, optics_feedback
from po4ncpa_agent.tracked_config import TrackedConfig
from po4ncpa_agent.optics_model import OpticsDynamics, episode_offsets
from po4ncpa_agent.refinement import OnlineRefinement, OnlineRefiner

torch.set_num_threads(1)


def play(controller, env, seeds, steps):
    """Run ``controller`` on one static episode per seed; returns per episode the frames
    o_0..o_T (T + 1, m, m) and the commands (T, K) as sent."""
    out = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        frames, actions = [obs["images"][0]], []
        for t in range(steps):
            action, _ = controller.predict(obs, episode_start=np.array([t == 0]))
            obs, *_ = env.step(action)
            frames.append(obs["images"][0])
            actions.append(action)
        out.append((torch.from_numpy(np.array(frames)), torch.from_numpy(np.array(actions))))
    return out


def test_bad_settings_are_refused_with_one_line():
    for kwargs, text in (({"every": 0}, "every must be an integer >= 1"),
                         ({"steps": 1.5}, "steps must be an integer >= 1"),
                         ({"lr": 0.0}, "lr must be in (0, 1)"),
                         ({"lr": float("nan")}, "lr must be in (0, 1)"),
                         ({"batch": 50, "capacity": 40}, "must not exceed its capacity"),
                         ({"frames": True}, "frames must be an integer >= 1"),
                         ({"warmup": -1}, "warmup must be an integer >= 0")):
        with pytest.raises(ValueError, match=text.replace("(", r"\(").replace(")", r"\)")) as exc:
            OnlineRefinement(**kwargs)
        assert "\n" not in str(exc.value)
    env = gym.make("NCPA-StaticSI-v0")
    with pytest.raises(ValueError, match="refinement must be an OnlineRefinement, got dict"):
        optics_feedback(env, extra_modes=0, refinement={"every": 5})


def test_a_refinement_never_due_commands_as_none_and_keeps_frames_across_episodes():
    """Storing the frames changes nothing: with no refinement due the actions are bit for bit
    those of the controller without one; the frames outlive the episode."""
    env = gym.make("NCPA-StaticSI-v0", dm_shift=(0.02, 0.0))
    plain = optics_feedback(env, extra_modes=0)
    kept = optics_feedback(env, extra_modes=0,
                            refinement=OnlineRefinement(warmup=0, every=1000, capacity=100, frames=2))
    a = play(plain, env, [3, 4], 8)
    b = play(kept, env, [3, 4], 8)
    for (_, first), (_, second) in zip(a, b):
        assert torch.equal(first, second)
    # 8 steps, the first fit at the 7th: 2 fitted frames per episode, 2 frames stored each
    assert len(kept.estimator.refiner) == 8 and kept.estimator.refiner.refinements == 0
    assert "refinement" in kept.stage_seconds and "refinement" not in plain.stage_seconds


def test_the_spec_builds_the_refined_controller():
    env = gym.make("NCPA-StaticSI-v0")
    assert parse_agent_specs("optics-feedback-refined") == ["optics-feedback-refined"]
    agent = make_agent("optics-feedback-refined", env)
    assert isinstance(agent, TrackedController) and agent.estimator.refiner is not None
    assert agent.estimator.refiner.settings == OnlineRefinement(reregister=True)
    assert not agent.config.estimator.forecast
    assert make_agent("optics-feedback", env).estimator.refiner is None


def test_a_due_refinement_learns_the_coupling_and_leaves_the_model():
    env = gym.make("NCPA-StaticSI-v0", dm_gain_error=0.2)
    controller = optics_feedback(env, extra_modes=0,
                                  refinement=OnlineRefinement(warmup=0, every=2, steps=3, batch=4,
                                                              frames=2))
    model = {k: v.clone() for k, v in controller.model.state_dict().items()}
    assert controller.estimator.refiner.coupling is None
    play(controller, env, [0], 9)  # fitted frames at steps 6, 7, 8: one refinement after 7
    assert controller.estimator.refiner.refinements == 1 and np.isfinite(controller.estimator.refiner.last_loss)
    k = controller.action_dim
    coupling = controller.estimator.refiner.coupling
    assert coupling.shape == (k, controller.model.n_modal)
    assert 0 < float((coupling - torch.eye(k)).abs().max()) < 0.1  # 3 steps from [I, 0]
    # the command cancels the state's coupled part: d @ G = -gain z for z in the DM's span
    z = torch.randn(k) @ coupling
    assert torch.allclose(controller.law(z, None) @ coupling, -z, atol=1e-4)
    for key, value in controller.model.state_dict().items():
        assert torch.equal(value, model[key]), key


def shifted_frames(model, shift, n=32, seed=0):
    """States, frames and DM offsets of ``n`` synthetic frames of a DM registered at a shift of
    ``shift`` (affine_grid units: twice the fraction of the pupil) along x: the frame of state z
    at offset d is the model's image of ``z + d @ G_true``."""
    truth = OnlineRefiner(model, OnlineRefinement())
    with torch.no_grad():
        truth.affine[0, 2] = shift
        coupling = truth._coupling()
    gen = torch.Generator().manual_seed(seed)
    k = model.n_commands
    states = model.pad(0.05 * torch.randn(n, k, generator=gen), model.n_modal)
    offsets = 0.05 * torch.randn(n, k, generator=gen)
    with torch.no_grad():
        frames = model.render(states + offsets @ coupling)
    return states, frames, offsets


def test_the_warmup_refines_after_each_of_the_first_tracked_frames_then_every_few():
    env = gym.make("NCPA-StaticSI-v0")
    model = optics_feedback(env, extra_modes=0).model
    refiner = OnlineRefiner(model, OnlineRefinement(warmup=3, every=4, batch=2, steps=1, frames=1))
    states, frames, offsets = shifted_frames(model, -0.04, n=9)
    due = []
    for z, f, d in zip(states, frames, offsets):
        due.append(refiner.add(z, f[None], d[None]))
        if due[-1]:
            refiner.refine()
    # the first frame alone is below the batch; then frames 2 and 3 (warm-up), then every 4th
    assert due == [False, True, True, False, False, False, True, False, False], due
    assert refiner.refinements == 3


def test_the_learnt_registration_moves_towards_a_known_dm_shift():
    """Frames of a DM shifted by 2 % of the pupil (0.04 in the registration's units): six
    refinements move the registration's x translation most of the way there, the rest of the
    affine map much less, and the fit's loss falls."""
    env = gym.make("NCPA-StaticSI-v0")
    model = optics_feedback(env, extra_modes=0).model
    refiner = OnlineRefiner(model, OnlineRefinement(warmup=0, every=1, batch=16, frames=1))
    for z, f, d in zip(*shifted_frames(model, -0.04)):
        refiner.add(z, f[None], d[None])
    losses = [refiner.refine() for _ in range(6)]
    affine = refiner.affine.detach()
    assert -0.05 < float(affine[0, 2]) < -0.025, affine  # from 0, towards -0.04
    rest = (affine - torch.eye(2, 3)).abs()
    rest[0, 2] = 0
    assert float(rest.max()) < 0.3 * abs(float(affine[0, 2])), affine
    # Adam moves every gain by up to its rate a step (120 steps: 0.06); they stay small
    assert float(refiner.gains.detach().abs().mean()) < 0.04
    assert losses[-1] < 0.5 * losses[0], losses


def test_refinement_with_the_forecast_or_a_policy_is_refused():
    env = gym.make("NCPA-DynamicSI-v0")
    with pytest.raises(ValueError, match="refinement needs the tracking without the forecast"):
        optics_feedback(env, extra_modes=0, wind=(0.1, 0.0), refinement=OnlineRefinement())
    with pytest.raises(ValueError, match="refinement needs the integrator"):
        from po4ncpa_agent.control_law import LatentActor

        model = optics_feedback(env, extra_modes=0, forecast=False).model
        TrackedController.from_env(env, TrackedConfig.from_options(refinement=OnlineRefinement()),
                                   model=model, actor=LatentActor(model.n_modal, model.n_commands, 4))


@pytest.mark.slow
def test_on_a_shifted_dm_the_refined_coupling_predicts_held_out_frames_better():
    """On a DM shifted by 5 % of the pupil, after 8 episodes of refinement the learnt coupling
    predicts frames it never saw better than the nominal one: in each held-out episode the state
    of frame 6 is fitted to the first 7 frames, and the last 14 are predicted from the commands."""
    env = gym.make("NCPA-StaticSI-v0", dm_shift=(0.05, 0.0))
    refined = optics_feedback(env, refinement=OnlineRefinement())
    play(refined, env, range(8), 20)
    assert refined.estimator.refiner.refinements >= 5
    model = refined.model
    held_out = play(optics_feedback(env), env, range(500, 504), 20)
    errors = {}
    for name, coupling in (("nominal", model.pad(torch.eye(model.n_commands), model.n_modal)),
                           ("refined", refined.estimator.refiner.coupling)):
        total = 0.0
        for frames, actions in held_out:
            rel = episode_offsets(actions)
            rel = rel - rel[6]
            with torch.no_grad():
                z = model.infer(frames[None, :7], (rel[:7] @ coupling)[None])[0]
                pred = model.render(z + rel[7:] @ coupling)
            total += float(((pred - frames[7:]) ** 2).sum())
        errors[name] = total
    assert errors["refined"] < 0.8 * errors["nominal"], errors


# ---------------------------------------------------------------------------- re-registration
def true_affine(shift=(0.0, 0.0), rotation=0.0, magnification=0.0):
    """The registration (affine_grid units) of a bench's DM footprint error: pupil point u sees
    the DM's point R(-angle) (u - 2 shift) / (1 + m) (``ncpa_gym.bench.moved_dm_grid``)."""
    c, s = np.cos(np.radians(rotation)), np.sin(np.radians(rotation))
    a = np.array([[c, s], [-s, c]]) / (1.0 + magnification)
    return np.hstack([a, -(a @ (2 * np.asarray(shift)))[:, None]])


def test_the_registered_maps_at_a_bench_s_registration_are_its_true_maps():
    """The design's modes evaluated on the registered footprint are the bench's maps as built
    (read here from the env to check them; the controller never reads them)."""
    from po4ncpa_agent.refinement import registered_command_maps

    errors = {"dm_shift": (0.02, -0.01), "dm_rotation": 2.0, "dm_magnification": 0.01}
    env = gym.make("NCPA-StaticSI-v0", **errors)
    core = env.unwrapped.core
    model = optics_feedback(gym.make("NCPA-StaticSI-v0"), extra_modes=0).model  # the nominal bench's
    truth = -np.array(core.z_max)[:, None] * np.asarray(core._true_dm_modes, dtype=np.float64)
    maps = registered_command_maps(model, true_affine(**{"shift": errors["dm_shift"], "rotation": 2.0,
                                                          "magnification": 0.01})).flatten(1).numpy()
    assert np.linalg.norm(maps - truth) < 1e-5 * np.linalg.norm(truth)
    nominal = model.command_maps.detach().flatten(1).numpy()
    assert np.linalg.norm(nominal - truth) > 0.3 * np.linalg.norm(truth)  # far from the nominal maps
    assert np.allclose(registered_command_maps(model, np.eye(2, 3)).flatten(1).numpy(), nominal, atol=1e-5)


def test_the_reregistered_model_makes_the_dm_s_frames_where_the_nominal_one_cannot():
    """On a DM shifted by 2 % of the pupil a quarter of the moved maps lies outside the nominal
    latent basis; the re-registered model holds it, and its frames of DM commands are those of
    the moved maps, the nominal model's far from them."""
    from po4ncpa_agent.refinement import registered_command_maps, reregistered_model

    env = gym.make("NCPA-StaticSI-v0", dm_shift=(0.02, 0.0))
    model = optics_feedback(env).model
    maps = registered_command_maps(model, true_affine((0.02, 0.0)))
    new, coupling, command_matrix, info = reregistered_model(model, maps)
    assert 0.2 < info["residual"] < 0.35 and info["coupling_error"] < 1e-3, info
    assert new.n_modal == model.n_modal + info["added"] and 0 < info["added"] <= model.n_commands
    assert torch.equal(new.command_maps, model.command_maps)  # the nominal basis stays
    # the frames of the bench: a model whose command maps are the moved maps
    bench = OpticsDynamics(model.amplitude, maps, torch.zeros(0, *maps.shape[1:]), model.m1, model.m2)
    gen = torch.Generator().manual_seed(0)
    commands = 0.1 * torch.randn(16, model.n_commands, generator=gen)
    with torch.no_grad():
        target = bench.render(commands)
        err_new = float(((new.render(commands @ coupling) - target) ** 2).sum())
        err_nominal = float(((model.render(model.pad(commands)) - target) ** 2).sum())
    assert err_new < 1e-4 * err_nominal, (err_new, err_nominal)
    # the command cancels a DM move exactly
    z = commands @ coupling
    assert torch.allclose(z @ command_matrix, commands, atol=1e-3)


def test_design_strokes_refuse_maps_that_are_not_the_design_s_modes():
    from po4ncpa_agent.refinement import design_strokes

    model = optics_feedback(gym.make("NCPA-StaticSI-v0"), extra_modes=0).model
    strokes = design_strokes(model)
    core = gym.make("NCPA-StaticSI-v0").unwrapped.core
    assert np.allclose(strokes, -np.array(core.z_max) * core.rad_per_nm, rtol=1e-5)
    with torch.no_grad():
        model.command_maps[3] += 0.01 * torch.randn_like(model.command_maps[3])
    with pytest.raises(ValueError, match="the design's DM modes times a stroke"):
        design_strokes(model)


def test_reregister_rebuilds_the_model_once_at_the_episode_start_after_the_warmup():
    """Built on the error-free bench's calibration (it cannot read the shifted bench's maps), run
    on a shifted DM: the warm-up refines, the next episode starts on the re-registered model (the
    nominal basis plus maps, the refiner frozen, the registration moved towards the shift), and
    the loop runs on it."""
    with pytest.raises(ValueError, match="reregister must be True or False"):
        OnlineRefinement(reregister=1)
    env = gym.make("NCPA-StaticSI-v0", dm_shift=(0.03, 0.0))
    settings = OnlineRefinement(warmup=6, steps=10, lr=2e-3, batch=4, reregister=True)
    controller = optics_feedback(gym.make("NCPA-StaticSI-v0"), extra_modes=20, refinement=settings)
    nominal = controller.model
    play(controller, env, [0], 13)
    refiner = controller.estimator.refiner
    assert refiner.refinements >= 5 and not refiner.frozen and controller.model is nominal
    out = play(controller, env, [1], 10)
    refiner = controller.estimator.refiner
    assert refiner.frozen and controller.model is not nominal
    # taken because it predicts the kept frames better than the nominal model
    assert refiner.registration["error_reregistered"] < refiner.registration["error_nominal"]
    assert controller.model.n_modal > nominal.n_modal
    assert controller.config.estimator.extra_modes == controller.model.n_modal - controller.model.n_commands
    assert float(refiner.registration["affine"][0, 2]) < -0.01  # towards the truth, -0.06
    assert refiner.coupling.shape == (nominal.n_commands, controller.model.n_modal)
    assert len(refiner) == 0  # frozen: no frames kept
    assert not refiner.reregistration_due and refiner.refinements == 0
    assert torch.isfinite(out[0][1]).all() and controller.state is not None
