"""The imitation route (beyond the paper): the probe on the paper's policy, DAgger's student
against its teacher, the checkpoint, the config and CLI checks."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import ncpa_gym
from po4ncpa_agent import PO4NCPA, PRESETS
from po4ncpa_agent.cli import main as po4ncpa_main
from po4ncpa_agent.config import ImitationConfig
from po4ncpa_agent.imitation import probe_vector, teacher_command, train_imitation
from po4ncpa_agent.models import Policy

torch.set_num_threads(1)
N = 55


def _obs(batch: int = 4, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return 0.2 * torch.randn(batch, 2, 33, 33, generator=g), torch.rand(batch, N, generator=g) * 2 - 1


def test_the_paper_policy_has_no_probe():
    agent = PO4NCPA(image_shape=(33, 33), action_dim=N, config=PRESETS["paper"], verbose=0)
    assert not agent.policy.probe.any()
    images, prev = _obs()
    torch.testing.assert_close(agent.policy(images, prev), agent.policy.command(images, prev),
                               rtol=0, atol=0)


def test_probe_alternates_with_the_previous_command():
    torch.manual_seed(0)
    policy = Policy(33, N)
    probe = torch.from_numpy(probe_vector(np.arange(2, 2 + N), 0.05, "even", 3))
    policy.probe.copy_(probe)
    images, _ = _obs(3)
    flat = torch.zeros(3, N)
    net = policy.command(images, flat)
    torch.testing.assert_close(policy(images, flat) - net, probe.expand(3, N))  # a flat start: +probe
    after_plus = probe.expand(3, N) + 0.001
    torch.testing.assert_close(policy(images, after_plus) - policy.command(images, after_plus),
                               -probe.expand(3, N))
    after_minus = -probe.expand(3, N)
    torch.testing.assert_close(policy(images, after_minus) - policy.command(images, after_minus),
                               probe.expand(3, N))


def test_probe_vector_modes_and_amplitude():
    import hcipy

    noll = np.arange(2, 2 + N)
    order = np.array([hcipy.noll_to_zernike(int(j))[0] for j in noll])
    even = probe_vector(noll, 0.04, "even", 0)
    assert np.all(even[order % 2 == 1] == 0)
    np.testing.assert_allclose(np.abs(even[order % 2 == 0]), 0.04)
    every = probe_vector(noll, 0.04, "all", 0)
    np.testing.assert_allclose(np.abs(every), 0.04)
    assert np.all(np.sign(every[order % 2 == 0]) == np.sign(even[order % 2 == 0]))  # same draw


def test_a_checkpoint_from_before_the_probe_loads_with_none(tmp_path):
    agent = PO4NCPA(image_shape=(33, 33), action_dim=N, config=PRESETS["paper"], verbose=0)
    path = agent.save(tmp_path / "a.pt", include_replay=False, include_optimizers=False)
    data = torch.load(path, weights_only=True)
    del data["policy"]["probe"]  # what an older checkpoint holds
    data.pop("imitation")
    torch.save(data, path)
    loaded = PO4NCPA.load(path, verbose=0)
    assert not loaded.policy.probe.any() and loaded.imitation is None
    images, prev = _obs()
    obs = {"images": images.numpy(), "prev_action": prev.numpy()}
    np.testing.assert_array_equal(loaded.predict(obs)[0], agent.predict(obs)[0])


@pytest.mark.parametrize("change, message", [
    ({"teacher": "oracle"}, "teacher must be one of"),
    ({"probe_modes": "odd"}, "probe_modes must be one of"),
    ({"probe_amplitude": -0.1}, "probe_amplitude must be in"),
    ({"rounds": 0}, "rounds must be >= 1"),
    ({"lr_final": 1.0}, "need 0 < lr_final <= lr"),
])
def test_bad_imitation_configs_are_refused(change, message):
    with pytest.raises(ValueError, match=message):
        ImitationConfig(**change)


def test_the_cli_refuses_a_bad_teacher_in_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        po4ncpa_main(["imitate", "--env", "NCPA-StaticSI-v0", "--checkpoint", "x.pt",
                      "--teacher", "oracle"])
    assert str(exc.value).startswith("po4ncpa imitate: teacher must be one of")
    assert "\n" not in str(exc.value)


def _teacher_states(env_id: str, count: int, seed: int):
    """States the teacher visits (it acts, with the probe), with its labels."""
    vec = ncpa_gym.make_vec(env_id, num_envs=count, max_episode_steps=20)
    z_max = np.asarray(vec.unwrapped.core.z_max)
    obs, info = vec.reset(seed=[seed + i for i in range(count)])
    images, prev, labels = [], [], []
    rng = np.random.default_rng(seed)
    for t in range(6):
        label = teacher_command(vec, info, "fitting", z_max)
        images.append(obs["images"]), prev.append(obs["prev_action"]), labels.append(label)
        step = np.clip(label + 0.05 * rng.standard_normal(label.shape), -1, 1).astype(np.float32)
        obs, _, _, _, info = vec.step(step)
    vec.close()
    return (torch.from_numpy(np.concatenate(images)), torch.from_numpy(np.concatenate(prev)),
            np.concatenate(labels))


@pytest.mark.training
def test_the_student_learns_its_teachers_commands(tmp_path, capsys):
    """A short DAgger run from the CLI: on states it never saw, the student's command of the odd
    modes (those one frame determines) is far closer to the teacher's than no command is; its
    checkpoint records the run and loads and predicts as a PO4NCPA agent."""
    import hcipy

    path = tmp_path / "dagger.pt"
    assert po4ncpa_main(["imitate", "--env", "NCPA-StaticSI-v0", "--checkpoint", str(path),
                         "--intensity-head", "--rounds", "3", "--num-envs", "32",
                         "--episodes-per-round", "64", "--updates-per-round", "400",
                         "--no-progress"]) == 0
    assert "DAgger: 3 rounds" in capsys.readouterr().out
    agent = PO4NCPA.load(path, verbose=0)
    assert agent.config.policy_intensity_head
    assert agent.imitation["config"]["rounds"] == 3 and len(agent.imitation["rounds"]) == 3
    assert agent.policy.probe.abs().max() == pytest.approx(0.05)
    images, prev, labels = _teacher_states("NCPA-StaticSI-v0", 16, 5_000_000)
    with torch.inference_mode():
        student = agent.policy.command(images, prev).numpy()
    env = ncpa_gym.make_vec("NCPA-StaticSI-v0", num_envs=1).unwrapped
    z_max, noll = np.asarray(env.core.z_max), env.core.mode_indices
    odd = np.array([hcipy.noll_to_zernike(int(j))[0] % 2 == 1 for j in noll])
    error = np.sum(((student - labels) * z_max)[:, odd] ** 2)
    assert error < 0.3 * np.sum((labels * z_max)[:, odd] ** 2)
    info = json.loads(_run_info(path, capsys))
    assert info["imitation"]["rounds"] == 3


def _run_info(path, capsys) -> str:
    assert po4ncpa_main(["info", "--checkpoint", str(path)]) == 0
    return capsys.readouterr().out


@pytest.mark.slow
def test_train_imitation_needs_a_registered_env():
    agent = PO4NCPA(image_shape=(33, 33), action_dim=N, config=PRESETS["paper"], verbose=0)
    with pytest.raises(ValueError, match="needs an agent bound to a registered env"):
        train_imitation(agent, ImitationConfig(rounds=1))


def test_the_intensity_head_starts_at_zero_and_is_off_for_the_paper():
    torch.manual_seed(0)
    paper = Policy(33, N)
    torch.manual_seed(0)
    headed = Policy(33, N, intensity_head=True)
    assert paper.intensity is None and not PRESETS["paper"].policy_intensity_head
    images, prev = _obs()
    torch.testing.assert_close(headed(images, prev), paper(images, prev), rtol=0, atol=0)
    with torch.no_grad():
        headed.intensity.bias.fill_(0.01)
    torch.testing.assert_close(headed(images, prev) - paper(images, prev),
                               torch.full((4, N), 0.01))


def test_the_loop_gain_scales_the_executed_command_not_the_probe():
    torch.manual_seed(0)
    policy = Policy(33, N)
    with torch.no_grad():
        policy.out.bias.copy_(torch.linspace(-0.8, 0.8, N))  # a command far from zero
    probe = torch.from_numpy(probe_vector(np.arange(2, 2 + N), 0.05, "even", 3))
    policy.probe.copy_(probe)
    images, prev = _obs()
    whole = policy(images, prev)
    policy.gain.fill_(0.4)
    torch.testing.assert_close(policy(images, prev) - policy.probe_term(images, prev),
                               0.4 * (whole - policy.probe_term(images, prev)))
    assert policy.command(images, prev).abs().max() > 0.1


def test_the_loop_gain_travels_with_the_checkpoint_and_old_ones_load_with_one(tmp_path):
    agent = PO4NCPA(image_shape=(33, 33), action_dim=N, config=PRESETS["paper"], verbose=0)
    assert float(agent.policy.gain) == 1.0
    agent.policy.gain.fill_(0.5)
    path = agent.save(tmp_path / "a.pt", include_replay=False, include_optimizers=False)
    assert float(PO4NCPA.load(path, verbose=0).policy.gain) == 0.5
    data = torch.load(path, weights_only=True)
    del data["policy"]["gain"]  # what an older checkpoint holds
    torch.save(data, path)
    assert float(PO4NCPA.load(path, verbose=0).policy.gain) == 1.0


@pytest.mark.parametrize("change, message", [
    ({"loop_gain": 0.0}, "loop_gain must be in"),
    ({"loop_gain": 1.5}, "loop_gain must be in"),
    ({"teacher_defer_steps": -1}, "teacher_defer_steps must be in"),
    ({"teacher_defer_steps": 20}, "teacher_defer_steps must be in"),
    ({"teacher_defer_steps": 1, "probe_amplitude": 0.0}, "teacher_defer_steps needs a probe"),
])
def test_bad_gain_and_defer_configs_are_refused(change, message):
    with pytest.raises(ValueError, match=message):
        ImitationConfig(**change)


def test_the_cli_refuses_a_bad_loop_gain_in_one_line():
    with pytest.raises(SystemExit) as exc:
        po4ncpa_main(["imitate", "--env", "NCPA-StaticSI-v0", "--checkpoint", "x.pt",
                      "--loop-gain", "2"])
    assert str(exc.value) == "po4ncpa imitate: loop_gain must be in (0, 1], got 2.0"


@pytest.mark.slow
def test_dagger_executes_the_gain_and_defers_the_probe_modes(monkeypatch):
    """Two rounds (the teacher, then the student alone) with no learning to speak of: the
    student's executed command is the gain times its network's plus the probe, and the deferring
    teacher's labels at t = 0 are zero on the probe's modes, whole at t = 1."""
    import po4ncpa_agent.imitation as imitation

    added = []

    class Recording(imitation._Labelled):
        def add(self, images, prev, label):
            added.append((images.copy(), prev.copy(), label.copy()))
            super().add(images, prev, label)

    monkeypatch.setattr(imitation, "_Labelled", Recording)
    torch.manual_seed(0)
    agent = PO4NCPA("NCPA-StaticSI-v0", PRESETS["paper"], verbose=0)
    with torch.no_grad():
        agent.policy.out.bias.copy_(torch.linspace(-0.8, 0.8, N))  # a student that commands something
    cfg = ImitationConfig(rounds=2, num_envs=4, episodes_per_round=4, episode_steps=3,
                          updates_per_round=1, batch_size=4, lr=1e-12, lr_final=1e-12,
                          beta_decay=0.0, loop_gain=0.3, teacher_defer_steps=1)
    train_imitation(agent, cfg, progress=False)
    policy, steps = agent.policy, cfg.episode_steps
    assert float(policy.gain) == pytest.approx(0.3)
    probe_modes = policy.probe.numpy() != 0
    teacher_t0, teacher_t1 = added[0][2], added[1][2]
    assert np.all(teacher_t0[:, probe_modes] == 0) and np.abs(teacher_t1[:, probe_modes]).max() > 0
    assert np.abs(teacher_t0[:, ~probe_modes]).max() > 0
    images, prev, _ = added[steps]  # the student's round, t = 0
    with torch.inference_mode():
        net = policy.command(torch.from_numpy(images), torch.from_numpy(prev)).numpy()
        probe_now = policy.probe_term(torch.from_numpy(images), torch.from_numpy(prev)).numpy()
    np.testing.assert_allclose(added[steps + 1][1], np.clip(0.3 * net + probe_now, -1, 1),
                               atol=1e-5)
    assert np.abs(0.3 * net).max() > 0.05


def test_the_light_scaled_probe_follows_the_frame_light():
    """With ``probe_light`` set the probe is whole at and above that frame light and scaled by
    sqrt(light / probe_light) below it; its sign alternates as the constant probe's does."""
    policy = Policy(33, N)
    probe = torch.from_numpy(probe_vector(np.arange(2, 2 + N), 0.15, "all", 3))
    policy.probe.copy_(probe)
    images = _obs(3)[0].abs() * torch.tensor([0.5, 1.0, 2.0])[:, None, None, None]
    light = images[:, 0].pow(3).flatten(1).sum(-1)
    flat = torch.zeros(3, N)
    torch.testing.assert_close(policy.probe_term(images, flat), probe.expand(3, N))  # constant
    policy.probe_light.fill_(float(light[1]))
    scale = (light / light[1]).sqrt().clamp(max=1.0)
    torch.testing.assert_close(policy.probe_term(images, flat), scale[:, None] * probe)
    assert 0 < float(scale.min()) < 1 and float(scale[1]) == 1.0
    after_plus = probe.expand(3, N).clone()
    torch.testing.assert_close(policy.probe_term(images, after_plus), -scale[:, None] * probe)
    dark = images.clone()
    dark[:, 0] *= 0.5  # an eighth of the light: a probe of sqrt(1/8) of the one before
    torch.testing.assert_close(policy.probe_term(dark, flat)[0],
                               min(1.0, float(light[0] / 8 / light[1]) ** 0.5) * probe)


def test_the_probe_light_travels_with_the_checkpoint_and_old_ones_load_constant(tmp_path):
    agent = PO4NCPA(image_shape=(33, 33), action_dim=N, config=PRESETS["paper"], verbose=0)
    agent.policy.probe_light.fill_(0.3)
    path = agent.save(tmp_path / "a.pt", include_replay=False, include_optimizers=False)
    assert float(PO4NCPA.load(path, verbose=0).policy.probe_light) == pytest.approx(0.3)
    data = torch.load(path, weights_only=True)
    del data["policy"]["probe_light"]  # what an older checkpoint holds
    torch.save(data, path)
    assert float(PO4NCPA.load(path, verbose=0).policy.probe_light) == 0.0


def test_an_unknown_probe_scaling_is_refused():
    with pytest.raises(ValueError, match="probe_scaling must be one of"):
        ImitationConfig(probe_scaling="decay")


@pytest.mark.slow
def test_the_light_scaled_probe_is_refused_on_standard_imaging():
    agent = PO4NCPA("NCPA-StaticSI-v0", PRESETS["paper"], verbose=0)
    with pytest.raises(ValueError, match="needs a coronagraphic env"):
        train_imitation(agent, ImitationConfig(rounds=1, num_envs=2, episodes_per_round=2,
                                               probe_scaling="light"), progress=False)
    assert float(agent.policy.probe_light) == 0.0


@pytest.mark.slow
def test_the_light_scaled_probe_is_set_from_the_open_loop_frames():
    """Behind the perfect coronagraph the reference light is the median light of round 0's first
    frames (a flat DM), and the recorded run's probe scales with it."""
    agent = PO4NCPA("NCPA-StaticPC-v0", PRESETS["paper"], verbose=0)
    cfg = ImitationConfig(rounds=1, num_envs=4, episodes_per_round=4, episode_steps=2,
                          updates_per_round=1, batch_size=4, probe_modes="all",
                          probe_amplitude=0.15, probe_scaling="light")
    train_imitation(agent, cfg, progress=False)
    vec = ncpa_gym.make_vec("NCPA-StaticPC-v0", num_envs=4)
    obs, _ = vec.reset(seed=[10_000_000 + i for i in range(4)])
    vec.close()
    first = (obs["images"][:, 0].astype(np.float64) ** 3).sum((1, 2))
    assert float(agent.policy.probe_light) == pytest.approx(float(np.median(first)), rel=1e-6)


def test_fit_heads_solves_the_least_squares_problem_of_the_linear_heads():
    """Labels that are the CNN's command plus a linear map of the heads' inputs (at the scale of
    the frames behind a coronagraph) are fitted to the last digits by one ridge solve, where the
    heads start at zero."""
    from po4ncpa_agent.imitation import _Labelled, fit_heads

    torch.manual_seed(0)
    size, n_act = 9, 5
    policy = Policy(size, n_act, intensity_head=True, demodulated_head=True)
    policy.probe.copy_(torch.from_numpy(probe_vector(np.arange(2, 2 + n_act), 0.15, "all", 1)))
    data = _Labelled(600, (size, size), n_act)
    g = torch.Generator().manual_seed(1)
    images = 0.03 * torch.rand(600, 2, size, size, generator=g)  # intensities ~1e-5
    prev = torch.rand(600, n_act, generator=g) * 2 - 1
    true = torch.nn.Linear(2 * size * size + n_act + size * size, n_act)
    with torch.no_grad():
        x = torch.cat(policy.head_inputs(images, prev), -1)
        x_scale = x.std(0).clamp_min(1e-12)
        label = policy.cnn(images, prev) + true(x / x_scale)
    data.add(images.numpy(), prev.numpy(), label.numpy())
    with torch.no_grad():
        before = (policy.command(images, prev) - label).square().mean()
        fit_heads(policy, data, ridge=1e-10, light_floor=None)
        after = (policy.command(images, prev) - label).square().mean()
    assert float(after) < 1e-6 * float(before)


def test_heads_ridge_needs_a_plain_policy_with_a_head():
    with pytest.raises(ValueError, match="heads_ridge must be >= 0"):
        ImitationConfig(heads_ridge=-1.0)
    agent = PO4NCPA(image_shape=(33, 33), action_dim=N, config=PRESETS["paper"], verbose=0)
    agent.env, agent.env_id = object(), "NCPA-StaticPC-v0"  # bound, but never stepped
    with pytest.raises(ValueError, match="heads_ridge needs a linear head"):
        train_imitation(agent, ImitationConfig(heads_ridge=1e-4))
    twin = PO4NCPA(image_shape=(33, 33), action_dim=N,
                   config=PRESETS["paper"].replace(policy_intensity_head=True, policy_twin_odd=True),
                   verbose=0)
    twin.env, twin.env_id = object(), "NCPA-StaticPC-v0"
    with pytest.raises(ValueError, match="not a twin-odd one"):
        train_imitation(twin, ImitationConfig(heads_ridge=1e-4))


def test_the_demodulated_head_starts_at_zero_and_reads_the_probe_sign():
    torch.manual_seed(0)
    policy = Policy(33, N, demodulated_head=True)
    images, prev = _obs()
    torch.testing.assert_close(policy.demodulated_difference(images, prev), torch.zeros(4, 33 * 33))
    probe = torch.from_numpy(probe_vector(np.arange(2, 2 + N), 0.15, "all", 3))
    policy.probe.copy_(probe)
    difference = (images[:, 0].pow(3) - images[:, 1].pow(3)).flatten(1)
    after_plus, after_minus = probe.expand(4, N), -probe.expand(4, N)
    torch.testing.assert_close(policy.demodulated_difference(images, after_plus), difference)
    torch.testing.assert_close(policy.demodulated_difference(images, after_minus), -difference)
    torch.testing.assert_close(policy(images, prev), policy.cnn(images, prev) + policy.probe_term(images, prev))


@pytest.mark.slow
@pytest.mark.parametrize("file, env_id, n_steps, metric, bound", [
    ("po4ncpa_imitation_static_si.pt", "NCPA-StaticSI-v0", None, "strehl", 0.992),
    ("po4ncpa_imitation_static_pc.pt", "NCPA-StaticPC-v0", None, "coronagraphic_light", 0.0020),
    ("po4ncpa_imitation_dynamic_si.pt", "NCPA-DynamicSI-v0", 400, "strehl", 0.990),
    ("po4ncpa_imitation_dynamic_pc.pt", "NCPA-DynamicPC-v0", 400, "coronagraphic_light", 0.0045),
    ("po4ncpa_imitation_metis_vvc.pt", "NCPA-DynamicVVC-v0", 400, "coronagraphic_light", 0.0025),
])
def test_the_shipped_imitation_policies_hold_the_loop_on_held_out_screens(file, env_id, n_steps,
                                                                          metric, bound):
    """A few held-out episodes of each shipped imitation policy (500 episodes / 5000 steps give
    99.40 %, 0.142 %, 99.30 %, 0.279 %, 0.153 % light; the open loop 96.8 %, 2.9 %, about 97 %,
    2.8 %, 1.04 %)."""
    from benchmarks.agents import DATA_DIR
    from ncpa_gym.evaluation import evaluate, make_eval_env

    agent = PO4NCPA.load(DATA_DIR / file, verbose=0)
    env = make_eval_env(env_id, n_steps=n_steps)
    static = n_steps is None
    result = evaluate(agent, env, n_episodes=16 if static else 1, n_steps=n_steps,
                      seed=1_000_000 if static else 100, progress=False)
    env.close()
    value = getattr(result, f"{metric}_mean")
    assert value > bound if metric == "strehl" else value < bound
