"""The optics-structured dynamics model: its images against the env's, the even-mode sign from
sequential diversity, and the agent training with it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401  (registers the envs)
from po4ncpa_agent import PO4NCPA, PRESETS
from po4ncpa_agent.optics_model import (OpticsDynamics, episode_offsets, fit_episode,
                                        track_episode)

torch.set_num_threads(1)


def _true_latent(model: OpticsDynamics, env, zonal: bool) -> torch.Tensor:
    """The state of the env's last frame: DM position on the modes (phase = screen - dm @ modes,
    a unit action adds -z_max * mode) and the whole screen as the zonal map."""
    core = env.unwrapped.core
    z = torch.zeros(model.n_latent)
    z[: model.n_commands] = torch.as_tensor(core.dm[0] / core.z_max, dtype=torch.float32)
    if zonal:
        z[model.n_modal:] = torch.as_tensor(np.array(core.screen_rad[0]))
    return z


@pytest.mark.parametrize("env_id", ["NCPA-StaticSI-v0", "NCPA-StaticPC-v0", "NCPA-StaticVVC-v0"])
def test_images_match_the_env(env_id):
    env = gym.make(env_id, noise=False)
    model = OpticsDynamics.from_env(env, zonal_iterations=1)
    obs, _ = env.reset(seed=4)
    action = np.random.default_rng(0).normal(0, 0.1, env.action_space.shape).astype(np.float32)
    obs, *_ = env.step(action)
    with torch.no_grad():
        rendered = model.render(_true_latent(model, env, zonal=True)[None])[0].numpy()
    np.testing.assert_allclose(rendered, obs["images"][0], atol=2e-3)
    # without the high-order part the core is still right, the faint halo is not
    with torch.no_grad():
        modal = model.render(_true_latent(model, env, zonal=False)[None])[0].numpy()
    assert np.abs(modal - obs["images"][0]).max() > 10 * np.abs(rendered - obs["images"][0]).max()


def _defocus_episode(env, amplitude: float, diversity: np.ndarray):
    """Frames of a pure defocus aberration of known sign: (o_0, o_1) after one command."""
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    core = u.core
    modes = np.array(core.dm_modes_rad)
    core._next_phase[0] = amplitude * core.z_max[0] * modes[0]  # Noll 4 (defocus), no screen
    core.dm[0] = 0.0
    first = core._observe(slice(None), [np.random.default_rng(0)])[0]
    core.images[0, :] = first
    obs, *_ = env.step(diversity)
    return first, obs["images"][0]


@pytest.mark.slow
def test_the_sign_of_an_even_mode_comes_from_one_diversity_step():
    env = gym.make("NCPA-StaticSI-v0")
    model = OpticsDynamics.from_env(env, extra_modes=0)
    diversity = np.zeros(env.action_space.shape, np.float32)
    diversity[[1, 2]] = 0.3  # astigmatisms: an even diversity, orthogonal to the defocus
    diversity[3] = 0.2  # and a coma
    for sign in (+1.0, -1.0):
        o0, o1 = _defocus_episode(env, 0.4 * sign, diversity)
        # the state of o_1 is z_1 = z_0 + a_0; the defocus itself is -0.4 * sign in z units
        frames = torch.as_tensor(np.stack([o1, o0]))[None]
        offsets = torch.stack([torch.zeros(55), -torch.as_tensor(diversity)])[None]
        z = model.infer(frames, offsets)[0]
        assert z[0].item() == pytest.approx(-0.4 * sign, abs=0.05)
        # a single frame cannot tell the defocus from its twin: both fit it equally
        single = model.infer(frames[:, :1], offsets[:, :1])[0]
        twin = single @ model.twin_matrix().T
        with torch.no_grad():
            np.testing.assert_allclose(model.render(single[None]).numpy(),
                                       model.render(twin[None]).numpy(), atol=2e-3)


def test_odd_modes_come_from_a_single_frame():
    env = gym.make("NCPA-StaticSI-v0")
    model = OpticsDynamics.from_env(env, extra_modes=0)
    u = env.unwrapped
    env.reset(seed=0)
    core = u.core
    coma = int(np.flatnonzero(u.mode_indices == 7)[0])
    core._next_phase[0] = 0.3 * core.z_max[coma] * np.array(core.dm_modes_rad)[coma]
    o0 = core._observe(slice(None), [np.random.default_rng(0)])[0]
    z = model.infer(torch.as_tensor(o0)[None, None], torch.zeros(1, 1, 55))[0]
    assert z[coma].item() == pytest.approx(-0.3, abs=0.03)


def test_bad_envs_and_inputs_are_refused():
    with pytest.raises(ValueError, match="only by, coronagraph='vortex'"):
        OpticsDynamics.from_state_dict(OpticsDynamics.from_env(gym.make("NCPA-StaticSI-v0"))
                                       .state_dict(), "vortex")
    with pytest.raises(ValueError, match="optics_fit_window"):  # one state per episode
        PO4NCPA("NCPA-DynamicSI-v0", PRESETS["optics-si-2h"], verbose=0)
    for bad in ({"optics_fit_window": 0}, {"optics_zonal_iterations": 5}):  # tracking needs both
        with pytest.raises(ValueError, match="optics_track_weight"):
            PRESETS["optics-dynamic-tracked"].replace(**bad)
    model = OpticsDynamics.from_env(gym.make("NCPA-StaticSI-v0"), extra_modes=0)
    with pytest.raises(ValueError, match="offsets"):
        model.infer(torch.zeros(1, 2, 33, 33), torch.zeros(1, 3, 55))


def test_episode_offsets_clip_like_the_dm():
    actions = torch.tensor([[0.7], [0.7], [-0.2]])
    np.testing.assert_allclose(episode_offsets(actions)[:, 0].numpy(), [0.0, 0.7, 1.0, 0.8],
                               atol=1e-6)


def test_episode_offsets_start_where_the_dm_is():
    actions = torch.tensor([[0.3], [-0.5]])
    np.testing.assert_allclose(episode_offsets(actions, start=torch.tensor([0.9]))[:, 0].numpy(),
                               [0.9, 1.0, 0.5], atol=1e-6)


@pytest.mark.slow
def test_windowed_fit_gives_each_window_its_own_state():
    """Frames of two different aberrations, one after the other: one fit per episode must
    compromise, a fit per window recovers each (the moving screen of a dynamic env)."""
    model = OpticsDynamics.from_env(gym.make("NCPA-StaticSI-v0"), extra_modes=0, iterations=10)
    gen = torch.Generator().manual_seed(0)
    truth = 0.15 * torch.randn(2, model.n_latent, generator=gen)
    actions = 0.2 * torch.randn(7, model.n_commands, generator=gen)
    start = torch.full((model.n_commands,), 0.1)
    position = episode_offsets(actions, start=start)
    owner = torch.tensor([0] * 4 + [1] * 4)  # frames o_0..o_3 of one screen, o_4..o_7 of another
    states = truth[owner] + model.pad(position - position[0])
    with torch.no_grad():
        frames = model.render(states)
    latent, d = fit_episode(model, frames, actions, max_frames=8, start=start, window=4)
    np.testing.assert_allclose(d.numpy(), position[:-1].numpy(), atol=1e-6)
    err = (latent - states[:-1]).norm(dim=1) / states[:-1].norm(dim=1)
    assert err.max() < 0.05, err  # the ridge and 10 iterations
    single, _ = fit_episode(model, frames, actions, max_frames=8, start=start)
    assert ((single - states[:-1]).norm(dim=1) / states[:-1].norm(dim=1)).min() > 0.2
    with pytest.raises(ValueError, match="window"):
        fit_episode(model, frames, actions, max_frames=8, window=1)


def test_recursive_fit_carries_the_even_sign_that_one_frame_pair_cannot_tell():
    """Two frames with no diversity leave an even mode's sign open; the same fit pulled towards a
    prior near the truth (the previous state, as a recursive fit carries it) lands on the right
    side, and an overwhelming prior weight returns the prior itself."""
    model = OpticsDynamics.from_env(gym.make("NCPA-StaticSI-v0"), extra_modes=0, iterations=10)
    truth = torch.zeros(1, model.n_latent)
    truth[0, 0] = 0.15  # focus (Noll 4): even, its image the same for +-0.15 without diversity
    offsets = torch.zeros(1, 2, model.n_commands)
    with torch.no_grad():
        frames = model.render(truth[:, None] + model.pad(offsets))
    twins = torch.zeros_like(truth)
    twins[0, 0] = -0.15
    for start, expected in ((truth * 0.6, truth), (twins * 0.6, twins)):
        z = model.infer(frames, offsets, twin_restart=False, prior=start, prior_weight=1e-3)
        assert torch.allclose(z, expected, atol=0.01), (z[0, :3], expected[0, :3])
    prior = truth * 0.6
    z = model.infer(frames, offsets, twin_restart=False, prior=prior, prior_weight=1e6)
    assert torch.allclose(z, prior, atol=1e-4)
    for kwargs in ({"prior_weight": 0.0, "twin_restart": False}, {"prior_weight": 1.0},
                   {"prior_weight": 1.0, "twin_restart": False, "z0": prior}):
        with pytest.raises(ValueError, match="prior"):
            model.infer(frames, offsets, prior=prior, **kwargs)
    with pytest.raises(ValueError, match="prior must be"):
        model.infer(frames, offsets, prior=prior[:, :3], prior_weight=1.0, twin_restart=False)


@pytest.mark.slow
def test_tracked_state_follows_a_drifting_even_aberration_with_the_sign_of_its_past():
    """Frames of a growing focus and astigmatism with no diversity at all: each frame pair leaves
    the sign open (the twin renders the same frames), so the tracked state takes it from the
    carried state, and follows the drift rather than holding the prior."""
    model = OpticsDynamics.from_env(gym.make("NCPA-StaticSI-v0"), extra_modes=0, iterations=10)
    steps = 8
    truth = torch.zeros(steps + 1, model.n_latent)
    truth[:, 0] = 0.15 + 0.01 * torch.arange(steps + 1)  # focus (Noll 4), growing
    truth[:, 1] = 0.08  # astigmatism (Noll 5)
    actions = torch.zeros(steps, model.n_commands)
    with torch.no_grad():
        frames = model.render(truth)
    for carry, expected in ((truth[0], truth), (-truth[0], -truth)):  # the twin: z -> -z
        latent, position, last = track_episode(model, frames, actions, 0.003, carry=carry)
        assert torch.equal(latent[0], carry) and torch.equal(position, torch.zeros(steps, model.n_commands))
        assert torch.allclose(latent, expected[:-1], atol=0.01), (latent[:, :2], expected[:, :2])
        assert torch.allclose(last, expected[-1], atol=0.01)  # moved by 0.08 from the carry
    # a fresh episode starts from a fit of its first frames; without diversity that fit cannot
    # leave zero (the image is even in the even modes, so their gradient vanishes there), with
    # two known probes it finds the sign (taking the first frames as one state blurs the drift)
    # and tracking goes on from it: states as frames, DM positions included
    probes = actions.clone()
    probes[0, 0], probes[1, 1] = 0.05, -0.05
    moved = truth + model.pad(episode_offsets(probes))
    with torch.no_grad():
        probed = model.render(moved)
    latent, _, last = track_episode(model, probed, probes, 0.003, first_window=3)
    assert (latent - moved[:-1]).abs().max() < 0.02 and (last - moved[-1]).abs().max() < 0.01
    with pytest.raises(ValueError, match="carry"):
        track_episode(model, frames, actions, 0.003, carry=truth[0, :3])
    with pytest.raises(ValueError, match="frames_per_fit"):
        track_episode(model, frames, actions, 0.003, frames_per_fit=0)


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["optics-dynamic", "optics-dynamic-tracked"])
def test_dynamic_env_states_follow_the_dm_across_continuing_episodes(preset):
    """On a dynamic env, a continuing episode starts where the DM was: its stored positions go
    on from the previous episode's last one, and the windowed or tracked states explain the
    env's frames; a tracked continuing episode starts from the previous one's last state."""
    cfg = PRESETS[preset].replace(warmup_episodes=3, flatten_dm_fraction=0.3,
                                  optics_extra_modes=5, optics_fit_iterations=4,
                                  optics_fit_window=3, device="cpu", seed=2)
    agent = PO4NCPA("NCPA-DynamicSI-v0", cfg, verbose=0, env_kwargs={"max_episode_steps": 6})
    carried = []
    agent.learn(3, callback=lambda a, _: carried.append(a._track_carry))
    assert [h["flatten_dm"] for h in agent.history] == [1.0, 0.0, 0.0]
    if cfg.optics_track_weight:
        first, _ = agent.buffer.model_states(np.array([6, 12]))
        assert torch.equal(first, torch.stack(carried[:2]))
    else:
        assert carried == [None] * 3
    _, position = agent.buffer.model_states(np.arange(18))
    actions = torch.from_numpy(agent.buffer.action.data[:18])
    np.testing.assert_allclose(position.numpy(), episode_offsets(actions)[:-1].numpy(), atol=1e-5)
    z, d = agent.buffer.model_states(np.arange(18))
    step = torch.clamp(d + actions, -1, 1) - d
    with torch.no_grad():
        pred = agent.dynamics.render(z + agent.dynamics.pad(step))
    frames = torch.from_numpy(agent.buffer.transitions(np.arange(18))["next_image"].numpy())
    explained = 1 - ((pred - frames) ** 2).sum() / (frames ** 2).sum()
    assert explained > 0.5, explained


@pytest.mark.training
def test_agent_trains_with_the_optics_model_and_reloads(tmp_path):
    env = gym.make("NCPA-StaticSI-v0", max_episode_steps=5)
    cfg = PRESETS["optics"].replace(warmup_episodes=1, policy_iterations=2, batch_size=8,
                                    horizon_max=3, optics_fit_iterations=3,
                                    optics_zonal_iterations=5, optics_extra_modes=10,
                                    device="cpu", seed=1)
    calls = []
    true_reward = env.unwrapped.reward_fn
    env.unwrapped.reward_fn = lambda images: (calls.append(1), true_reward(images))[1]
    agent = PO4NCPA(env, cfg, verbose=0)
    agent.learn(3)
    assert calls, "the imagined roll-outs must be scored by env.unwrapped.reward_fn"
    latent, position = agent.buffer.model_states(np.arange(len(agent.buffer)))
    assert latent.shape == (15, agent.dynamics.n_latent) and latent.abs().sum() > 0
    # positions are the cumulative clipped commands of each episode
    np.testing.assert_allclose(position[1].numpy(), np.clip(agent.buffer.action.data[0], -1, 1),
                               atol=1e-6)
    path = agent.save(tmp_path / "small.pt", include_replay=False, include_optimizers=False,
                      half_precision=True)
    again = PO4NCPA.load(path, verbose=0)
    obs, _ = env.reset(seed=9)
    np.testing.assert_allclose(again.predict(obs)[0], agent.predict(obs)[0], atol=1e-3)
    assert isinstance(again.dynamics, OpticsDynamics)


@pytest.mark.training
@pytest.mark.parametrize("preset", ["cpu-30min", "optics"])
def test_pretraining_on_recorded_vector_env_episodes(preset):
    cfg = PRESETS[preset].replace(pretrain_episodes=3, dynamics_pretrain_iterations=2,
                                  warmup_episodes=0, policy_iterations=1, batch_size=8,
                                  horizon_max=2, optics_fit_iterations=2, optics_extra_modes=5,
                                  optics_zonal_iterations=0, ensemble_size=1, device="cpu")
    agent = PO4NCPA("NCPA-StaticSI-v0", cfg, verbose=0, env_kwargs={"max_episode_steps": 4})
    agent.learn(1)
    # three pre-training episodes of 4 steps, then the one training episode
    assert len(agent.buffer) == 16 and agent.num_episodes == 1
    assert agent.timings["pretrain"] > 0
    if agent.optics:
        assert agent.buffer.latent.view()[:12].any(axis=1).all()


def test_clip_leak_passes_gradient_through_a_saturated_mode_only():
    env = gym.make("NCPA-StaticSI-v0", max_episode_steps=3)
    grads = {}
    for leak in (0.0, 0.5):
        cfg = PRESETS["optics"].replace(warmup_episodes=1, optics_extra_modes=0,
                                        optics_zonal_iterations=0, optics_fit_iterations=2,
                                        optics_clip_leak=leak, device="cpu")
        agent = PO4NCPA(env, cfg, verbose=0)
        agent.learn(1)
        images, prev = agent.buffer.states(np.arange(2))
        z, _ = agent.buffer.model_states(np.arange(2))
        with torch.no_grad():  # mode 0 saturated on the side the policy pushes it to
            push = torch.sign(agent.policy(images, prev)[:, 0])
        position = torch.zeros(2, 55)
        position[:, 0] = push
        with torch.no_grad():
            base = agent._imagine_optics(images, prev, z, position, 1)
        action_grad = []

        def hook(module, inputs, output):
            output.retain_grad()
            action_grad.append(output)

        handle = agent.policy.register_forward_hook(hook)
        ret = agent._imagine_optics(images, prev, z, position, 1)
        handle.remove()
        ret.sum().backward()
        grads[leak] = action_grad[0].grad
        torch.testing.assert_close(ret.detach(), base)  # the leak changes no value
    assert (grads[0.0][:, 0] == 0).all()
    assert (grads[0.5][:, 0] != 0).all()
    torch.testing.assert_close(grads[0.0][:, 1:], grads[0.5][:, 1:])


def test_the_vortex_model_is_saved_without_its_operators_and_rebuilt_from_its_sampling():
    """Behind the vector vortex the model uses the env's factored operators (12 MB at 48 pixels):
    they are buffers left out of ``state_dict``; ``meta`` names the sampling that rebuilds them,
    and the rebuilt model renders the same images. The ideal image is the vortex's leak."""
    env = gym.make("NCPA-StaticVVC-v0", noise=False)
    model = OpticsDynamics.from_env(env, extra_modes=5)
    state = model.state_dict()
    assert not any(k.startswith("vortex") for k in state)
    assert sum(v.numel() * v.element_size() for v in state.values()) < 3e6
    assert model.meta == {"coronagraph": "vortex", "vortex_optics": {
        "pupil_pixels": 48, "pixels_per_lambda_d": 3.0, "field_of_view": 5.5}, "first_noll": 4}
    rebuilt = OpticsDynamics.from_state_dict(state, **model.meta)
    rebuilt.load_state_dict(state)
    z = 0.1 * torch.randn(3, model.n_latent, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        assert torch.equal(rebuilt.render(z), model.render(z))
        ideal = model._ideal()[2].numpy()
    np.testing.assert_allclose(ideal, env.unwrapped.core.ideal_image, rtol=1e-4, atol=1e-9)
    with pytest.raises(ValueError, match="keys"):
        OpticsDynamics.from_state_dict(state, "vortex", vortex_optics={"pupil_pixels": 48})
    with pytest.raises(ValueError, match="do not match"):
        OpticsDynamics.from_state_dict(state, "vortex", vortex_optics={
            "pupil_pixels": 32, "pixels_per_lambda_d": 3.0, "field_of_view": 5.5})


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["NCPA-StaticSI-v0", "NCPA-StaticVVC-v0"])
def test_the_chord_fit_reaches_the_same_state(env_id):
    """``infer(chord=True)`` keeps the first Jacobian: started from a prior near the truth (a
    tracked fit), it lands within a few 1e-3 of where the full Gauss-Newton does, both near the
    truth (what is left is the prior's pull and the highest modes, whose light falls partly
    beyond the field)."""
    model = OpticsDynamics.from_env(gym.make(env_id, noise=False), extra_modes=0, iterations=10)
    gen = torch.Generator().manual_seed(1)
    truth = 0.1 * torch.randn(1, model.n_latent, generator=gen)
    offsets = 0.05 * torch.randn(1, 2, model.n_commands, generator=gen)
    offsets[:, 0] = 0.0
    with torch.no_grad():
        frames = model.render(truth[:, None] + model.pad(offsets))
    prior = truth + 0.02 * torch.randn(truth.shape, generator=gen)
    fits = [model.infer(frames, offsets, twin_restart=False, prior=prior, prior_weight=1e-4,
                        chord=chord) for chord in (False, True)]
    assert (fits[1] - fits[0]).abs().max() < 6e-3
    for z in fits:
        assert (z - truth).norm() < 0.25 * (prior - truth).norm()
